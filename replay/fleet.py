"""Run one function over many logs: in this process, in a pool of local processes, or on a Ray cluster.

A lab records a hundred sessions a day; ``verify DIR`` (and ``whatif DIR``) do the same thing to each
log of a folder or of a catalog query. This module is the part they share::

    from functools import partial
    from replay.fleet import run_over_logs, select_logs

    paths = select_logs("runs/", where=["task=pick_place"])        # a folder, filtered like `datasets list`
    results = run_over_logs(paths, partial(my_job, setting=1))      # the local cores, a progress bar
    results = run_over_logs(paths, my_job, ray_address="10.0.0.5:6379")  # a Ray cluster
    for r in results:                                               # in the order of ``paths``
        print(r.path, r.value if r.ok else f"failed: {r.error}")

The contract:
- ``job(path: str)`` is called once per log and returns a picklable value. It must be picklable itself
  (a module-level function, or ``functools.partial`` of one) and must not rely on state of the calling
  process: it runs in another process (forked locally; a Ray worker, maybe on another machine).
- An exception in one log's job does not stop the batch: that log's ``LogResult`` carries the error as
  one line (a ``TwincellError``'s or ``OSError``'s message as it is, anything else with its type's
  name, ``unexpected`` set), and the other logs go on.
- The results come back in input order, whatever order they finish in; ``on_result`` sees each as soon as
  it and every one before it are done, so a caller can print one line per log as the batch goes.
- ``jobs``: local processes (default: the CPUs this process may use; 1: in this process, no pool).
  ``ray_address``: the cluster's address (``ray start --head`` prints it); each log is a task of one
  CPU, so the cluster's CPUs set the parallelism, and ``jobs`` does not apply. The Ray workers get this
  process's numerics profile and ``TWINCELL_*`` variables through the runtime environment, so they run
  the code paths the logs were recorded under (``twincell/numerics.py``); the project must be
  importable on every node (installed, or the same checkout).

``local_ray_head`` starts a throw-away Ray head on loopback for benchmarks and tests; a lab's cluster is
its own.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twincell.errors import ConfigError, DependencyNotInstalled, TwincellError

__all__ = ["LogResult", "run_over_logs", "select_logs", "default_jobs", "local_ray_head"]


@dataclass(frozen=True)
class LogResult:
    """What a job made of one log: its value, or why it failed (one line); ``seconds`` it took there."""

    path: str
    value: Any = None
    error: str | None = None
    unexpected: bool = False  # the error was not a TwincellError or OSError: a bug, not a bad log
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def default_jobs() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def select_logs(target: str | Path, where: Sequence[str] = ()) -> list[Path]:
    """The logs ``target`` names: a file itself, or a folder's logs (``replay.datasets.log_files``); with
    ``where`` (``FIELD=VALUE`` clauses of ``datasets list``), those with an episode that matches them all."""
    from replay.datasets import catalog, filter_rows, log_files

    target = Path(target)
    if target.is_file():
        paths = [target]
        if where:
            raise ConfigError(f"--where selects logs of a folder; {target} is one log")
        return paths
    paths = log_files(target)
    if not where:
        return paths
    chosen = {Path(r["file"]) for r in filter_rows(catalog(target), list(where))}
    return [p for p in paths if p in chosen]


def _call(job: Callable[[str], Any], path: str) -> LogResult:
    """``job(path)`` as a LogResult: never raises, so one log cannot stop the batch."""
    began = time.perf_counter()
    try:
        value = job(path)
    except (TwincellError, OSError) as exc:
        return LogResult(path, error=_one_line(str(exc) or type(exc).__name__), seconds=time.perf_counter() - began)
    except Exception as exc:  # a bug: still one line, and the batch goes on
        return LogResult(path, error=_one_line(f"{type(exc).__name__}: {exc}"), unexpected=True,
                         seconds=time.perf_counter() - began)
    return LogResult(path, value=value, seconds=time.perf_counter() - began)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def run_over_logs(paths: Sequence[str | Path], job: Callable[[str], Any], *, jobs: int | None = None,
                  ray_address: str | None = None, progress: bool = True, desc: str = "logs",
                  on_result: Callable[[int, LogResult], None] | None = None) -> list[LogResult]:
    """``job(path)`` for every path, in parallel; a ``LogResult`` per path, in input order. ``progress``
    shows a bar over the logs (on stderr); ``on_result(i, result)`` is called in input order as results
    become available (print with ``tqdm.write`` to keep the bar below the lines). See the module's
    docstring for the contract."""
    paths = [str(p) for p in paths]
    if jobs is not None and jobs < 1:
        raise ConfigError(f"jobs must be at least 1, got {jobs}")
    emit = _InOrder(len(paths), on_result)
    bar = _Bar(len(paths), desc, progress)
    try:
        def done(i: int, result: LogResult) -> None:
            bar.update()
            emit.put(i, result)

        if ray_address is not None:
            _run_ray(paths, job, ray_address, done, bar)
        elif (jobs or default_jobs()) <= 1 or len(paths) <= 1:
            bar.start()
            for i, path in enumerate(paths):
                done(i, _call(job, path))
        else:
            _run_local(paths, job, min(jobs or default_jobs(), len(paths)), done, bar)
    finally:
        bar.close()
    return emit.results


class _Bar:
    """A tqdm bar over the logs, started only once the worker processes are forked: a fork must not copy
    the bar's monitor thread (or a lock it holds) into a child."""

    def __init__(self, total: int, desc: str, show: bool) -> None:
        self.total, self.desc, self.show, self.bar = total, desc, show, None

    def start(self) -> None:
        if self.show and self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.desc, unit="log", leave=False)

    def update(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _InOrder:
    """Collects results by index and hands them on in input order."""

    def __init__(self, n: int, on_result: Callable[[int, LogResult], None] | None) -> None:
        self.slots: list[LogResult | None] = [None] * n
        self.next = 0
        self.on_result = on_result

    def put(self, i: int, result: LogResult) -> None:
        self.slots[i] = result
        while self.next < len(self.slots) and self.slots[self.next] is not None:
            if self.on_result is not None:
                self.on_result(self.next, self.slots[self.next])
            self.next += 1

    @property
    def results(self) -> list[LogResult]:
        return [r for r in self.slots if r is not None]


def _run_local(paths: list[str], job, workers: int, done: Callable[[int, LogResult], None], bar: _Bar) -> None:
    """A pool of forked processes (as ``replay.verify`` forks its cores): the children start with the
    parent's modules and its numerics profile, which a fork keeps."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as pool:
        futures = {pool.submit(_call, job, path): i for i, path in enumerate(paths)}  # forks the workers
        bar.start()
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in sorted(finished, key=futures.get):
                i = futures[f]
                try:
                    result = f.result()
                except BrokenProcessPool as exc:  # a worker died (killed, out of memory, a crash in C)
                    result = LogResult(paths[i], error=f"the worker process died before it finished this log ({exc})",
                                       unexpected=True)
                done(i, result)


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise DependencyNotInstalled(f"--ray needs Ray ({e}): pip install 'ray[tune]==2.60.*'") from None
    return ray


def _worker_env() -> dict[str, str]:
    """What a Ray worker must start with: the numerics profile (read when a process starts, so it must be
    in the worker's environment, not set later) and the ``TWINCELL_*`` settings."""
    from twincell.numerics import PROFILE_ENV

    return {k: v for k, v in os.environ.items() if k in PROFILE_ENV or k.startswith("TWINCELL_")}


def _run_ray(paths: list[str], job, address: str, done: Callable[[int, LogResult], None], bar: _Bar) -> None:
    import logging

    ray = _import_ray()
    ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING,
             runtime_env={"env_vars": _worker_env()})
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_call)
        refs = {remote.remote(job, path): i for i, path in enumerate(paths)}
        bar.start()
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in ready:
                i = refs[ref]
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the worker died, or the task could not be sent
                    result = LogResult(paths[i], error=_one_line(f"the Ray task failed: {type(exc).__name__}: {exc}"),
                                       unexpected=True)
                done(i, result)
    finally:
        ray.shutdown()


# -- a throw-away head -------------------------------------------------------------------------------------
@contextlib.contextmanager
def local_ray_head(num_cpus: int = 2, timeout_s: float = 90.0) -> Iterator[str]:
    """A Ray head on loopback with ``num_cpus`` CPUs, for benchmarks and tests: ``ray start --head --block``
    in a session of its own, under this process's environment; yields its address. On exit it is stopped
    (SIGTERM to its process group, SIGKILL after 5 s, then any process whose command line names its
    temporary folder), so nothing outlives it."""
    _import_ray()
    import ray

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    temp = tempfile.mkdtemp(prefix="rayf", dir="/tmp")  # short: Ray's socket paths must fit 107 characters
    log = open(Path(temp) / "head.log", "w")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--num-cpus",
                             str(num_cpus), "--node-ip-address", "127.0.0.1", "--port", str(port),
                             "--include-dashboard", "false", "--temp-dir", temp, "--disable-usage-stats"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                ray.init(address=address, log_to_driver=False)
                ray.shutdown()
                break
            except Exception:
                if head.poll() is not None or time.monotonic() > deadline:
                    raise TwincellError(f"the Ray head did not start: {(Path(temp) / 'head.log').read_text()[-2000:]}")
                time.sleep(0.5)
        yield address
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGKILL)
            head.wait(10)
        log.close()
        for pid in _pids_naming(temp):  # anything of this head's that left its process group
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _pids_naming(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids
