"""Tuning on recorded worlds: each BO trial re-runs every selected logged episode in its logged world with the
shipped (or a given) policy under the trial's D_T, D_F and D_S, and is scored by Y_BO on their outcomes. No
training: the worlds are what a lab's cell actually met (``replay.world``), the plant is the SAPIEN twin
(``replay.loop``), and the twin is fed by the re-simulated plant's true poses (perception would need the re-run's
images rendered: slower by the camera, and tuned already by perception's own tests).

The switch is each log's own (its task zone), unless the study names one (``TuneConfig.task_zone`` > 0).

The episodes are named ``LOG#EPISODE``. ``select_worlds`` takes them from a folder of logs (or one log),
filtered like ``datasets list`` (``--where task=pick_place``); ``split_held_out`` keeps a fixed share of them
out of the study (by a hash of the name, so the split does not depend on the order or the machine) for
``compare_on_worlds`` to score parameter sets on episodes the study never saw.

The episodes of one trial run in parallel (``replay.fleet.run_over_logs``): forked local processes that
inherit the worlds and cells ``prepare`` built once, or a Ray cluster (``ray_address``), whose workers build
their own.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Sequence
from functools import partial
from pathlib import Path

from twincell.errors import ConfigError
from twincell.paper import PARAMS

__all__ = ["select_worlds", "split_held_out", "prepare", "evaluate_world", "evaluate_on_worlds", "compare_on_worlds",
           "PAPER_PARAMS", "METRIC_OF"]

PAPER_PARAMS = PARAMS  # §4.2.1 (twincell.paper)
METRIC_OF = {"success": "success_rate", "overtime": "overtime_rate", "collision": "collision_rate"}

# Per process: the logged worlds and one loop per log's settings, built once (the parent's are inherited by the
# forked workers); a trial changes only the planner.
_WORLDS: dict[str, tuple] = {}
_LOOPS: dict[str, object] = {}


def _split_ref(ref: str) -> tuple[str, int]:
    path, sep, episode = ref.rpartition("#")
    if not sep or not episode.isdigit():
        raise ConfigError(f"a recorded world is named LOG#EPISODE (a log file and an episode number), got {ref!r}")
    return path, int(episode)


def select_worlds(target: str | Path, where: Sequence[str] = ()) -> list[str]:
    """``LOG#EPISODE`` for every finished episode of the logs ``target`` names (a folder or one log) that matches
    every ``FIELD=VALUE`` of ``where`` (``datasets list``'s fields: task, motion, outcome, ...)."""
    from replay.datasets import catalog, filter_rows

    target = Path(target)
    if not target.exists():
        raise ConfigError(f"--worlds {target}: no such folder or log")
    folder = target if target.is_dir() else target.parent
    rows = filter_rows(catalog(folder), list(where))
    if target.is_file():
        rows = [r for r in rows if Path(r["file"]).name == target.name]
    refs = [f"{r['file']}#{r['episode']}" for r in rows
            if r.get("episode") is not None and r.get("outcome") not in (None, "unfinished")]
    if not refs:
        raise ConfigError(f"--worlds {target}{' --where ' + ' '.join(where) if where else ''}: no finished episode "
                          f"matches; `twincell datasets list {folder}` shows what is there")
    return sorted(refs)


def split_held_out(refs: Sequence[str], fraction: float) -> tuple[list[str], list[str]]:
    """(study, held out): an episode is held out when the hash of its name's file name and episode falls in the
    first ``fraction`` of the hash space: the same split on every machine and for any order of the list."""
    if not 0.0 <= fraction < 1.0:
        raise ConfigError(f"--held-out must be a fraction in [0, 1), got {fraction}")

    def held(ref: str) -> bool:
        path, episode = _split_ref(ref)
        digest = hashlib.sha256(f"{Path(path).name}#{episode}".encode()).digest()
        return int.from_bytes(digest[:8], "big") / 2**64 < fraction

    study = [r for r in refs if not held(r)]
    return study, [r for r in refs if held(r)]


def _world(ref: str):
    """(world, settings) of one recorded episode, cached in this process (and its log's other episodes with it:
    a log is read once)."""
    if ref not in _WORLDS:
        import dataclasses

        from replay.logged import LoggedSession
        from replay.loop import simulated
        from replay.world import WorldNotRebuilt, world_of

        path, episode = _split_ref(ref)
        log = LoggedSession(path, images=False)
        settings = dataclasses.replace(simulated(log.settings), source="truth")
        for other in sorted(log.starts):
            try:
                _WORLDS[f"{path}#{other}"] = (world_of(log, other), settings)
            except WorldNotRebuilt:
                if other == episode:
                    raise
    return _WORLDS[ref]


def _loop(settings, policy: str | None = None):
    """(the loop of a log's settings, the policy its planner runs: the shipped one, or the file ``policy``)."""
    import json

    key = json.dumps([settings.to_dict(), policy], sort_keys=True)
    if key not in _LOOPS:
        from replay.loop import Loop

        loop = Loop(settings, {"policy": policy} if policy else None)
        _LOOPS[key] = (loop, loop.planner.policy)
    return _LOOPS[key]


def prepare(refs: Sequence[str], policy: str | None = None) -> tuple[list[str], list[str]]:
    """Build every world and loop once, in this process (before the workers fork): (the refs whose world was
    rebuilt, a line for each that was not, naming it and why; the study goes on without those)."""
    from replay.world import WorldNotRebuilt

    kept, problems = [], []
    for ref in refs:
        try:
            _loop(_world(ref)[1], policy)
            kept.append(ref)
        except WorldNotRebuilt as error:
            problems.append(str(error))
    return kept, problems


def evaluate_world(ref: str, params: dict[str, float], task_zone: float | None = None,
                   policy: str | None = None) -> dict:
    """One recorded episode re-run in its logged world under ``params`` (D_T, D_F, D_S, and ``task_zone`` where the
    study tunes it; else ``task_zone``, and None: the log's own switch): its outcome."""
    from capture.cores.planner import PlannerCore
    from capture.messages import OUTCOME_NAMES
    from capture.nodes.configs import planner_config

    world, settings = _world(ref)
    loop, loaded = _loop(settings, policy)
    # D_F is the zone's floor too, as it was before the two were told apart: a logged world's policy is fixed, so the
    # reward's D_F alone would change nothing the study measures.
    changes = {"d_t": params["D_T"], "d_f": params["D_F"], "zone_floor": params["D_F"], "d_s": params["D_S"]}
    task_zone = params.get("task_zone", task_zone)  # a study that tunes the zone's radius names it per trial
    if task_zone is not None:
        changes["task_zone"] = task_zone
    if policy is not None:
        changes["policy"] = policy
    loop.planner = PlannerCore(planner_config(settings, **changes), policy=loaded)
    run = loop.run(world.episode, world.layout_seed, last=False, world=world)
    return {"task": world.task, "motion": settings.motion, "outcome": OUTCOME_NAMES.get(run.outcome, "unknown"),
            "steps": run.steps, "min_d_ro": run.min_d_ro}


def _metrics(rows: list[dict]) -> dict[str, dict]:
    per_task: dict[str, dict] = {}
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        count = Counter(r["outcome"] for r in mine)
        n = len(mine)
        ok = [r["steps"] for r in mine if r["outcome"] == "success"]
        per_task[task] = {"episodes": n, **{METRIC_OF[k]: count[k] / n for k in METRIC_OF},
                          "mean_steps": sum(ok) / len(ok) if ok else None}
    return per_task


def _run(refs: Sequence[str], params: dict, task_zone, policy, jobs, ray_address, progress) -> tuple[list, list]:
    from replay.fleet import run_over_logs

    job = partial(evaluate_world, params=dict(params), task_zone=task_zone, policy=policy)
    results = run_over_logs(list(refs), job, jobs=jobs, ray_address=ray_address, progress=progress, desc="worlds")
    return [r.value for r in results if r.ok], [f"{r.path}: {r.error}" for r in results if not r.ok]


def evaluate_on_worlds(spec, *, jobs: int | None = None, ray_address: str | None = None) -> dict:
    """The tuner's trial function (``learn.tune.TrialFn``) for a study with ``worlds``: every world re-run under
    the trial's parameters. Returns the per-task metrics, as ``train_and_evaluate`` does, without training."""
    began = time.perf_counter()
    rows, failed = _run(spec.worlds, spec.params, spec.task_zone or None, spec.policy, jobs, ray_address,
                        spec.progress)
    if failed and not rows:
        raise ConfigError(f"no recorded world could be re-run: {failed[0]}")
    return {"tasks": _metrics(rows), "train_steps": 0, "eval_steps": sum(r["steps"] for r in rows),
            "wall_s": round(time.perf_counter() - began, 1), "failed": failed}


def compare_on_worlds(refs: Sequence[str], candidates: dict[str, dict], task_zone: float | None = None,
                      policy: str | None = None, jobs: int | None = None, ray_address: str | None = None,
                      progress: bool = False) -> dict[str, dict]:
    """Each named parameter set re-run on the same recorded worlds (held-out ones): its per-task metrics and
    their mean, side by side."""
    from learn.tune import mean_metrics

    out = {}
    for name, params in candidates.items():
        rows, failed = _run(refs, params, task_zone, policy, jobs, ray_address, progress)
        per_task = _metrics(rows)
        out[name] = {"params": dict(params), "tasks": per_task, **mean_metrics(per_task), "episodes": len(rows),
                     "failed": failed}
    return out
