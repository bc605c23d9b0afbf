"""The numerics profile: one set of CPU code paths for every twincell process, so that a log re-runs to
the same bits on any x86-64 machine, not only on the one that recorded it.

The last bits of a float result depend on which code path a library picks for the CPU it runs on
(docs/determinism.md has the experiments). The profile pins each such choice to a path that every
supported CPU has:

- glibc's libm: no FMA variants of sin, cos, exp, log, atan, pow (``GLIBC_TUNABLES``);
- numpy: its ufunc loops and reductions at the wheel's baseline, x86-64-v2 (``NPY_DISABLE_CPU_FEATURES``;
  numpy 2.4 names dispatch *groups* and ignores the feature names older numpys took, so both are listed: with
  the groups alone numpy 2.0 kept its AVX-512 loops, and a golden diverged in its last bit on an AVX-512 CPU);
- OpenBLAS (numpy's and scipy's): the Nehalem kernels, one thread;
- torch: ATen's default (non-vectorised) kernels, MKL's conditional numerical reproducibility in its
  SSE2-compatible mode, oneDNN at SSE4.1, one thread;
- OpenCV: no dispatched SIMD paths (``setUseOptimized(False)``), one thread; Open3D: one TBB thread;
- Mesa's lavapipe (CPU rendering): its shaders JIT-compiled for SSE4.1, not AVX2 or FMA
  (``GALLIUM_OVERRIDE_CPU_CAPS``); the plant's camera frames then have the same bits everywhere.

Most of these are read once, when a library loads (glibc's tunables when the program itself loads), so
they must be in the environment the process *starts* with. ``ensure()`` at an entry point re-executes
the interpreter with the profile when they are not; children inherit it. ``status()`` reads the
environment the process was started with (``/proc/self/environ``), so a process that set the variables
after it began is not mistaken for one that runs under the profile.

The oldest CPU twincell supports is one with AVX (Intel Sandy Bridge, AMD Bulldozer; 2011): numpy's
wheel needs x86-64-v2 and Open3D's wheel executes AVX instructions when it loads. Without AVX the
twin, the planner and the plant still run (x86-64-v2: Intel Nehalem) and give the same bits; perception
refuses there with a clear error instead of dying of SIGILL.
"""

from __future__ import annotations

import os
import platform
import sys
import warnings
from collections.abc import Mapping

from twincell.errors import TwincellError

__all__ = ["PROFILE", "PROFILE_ENV", "REQUIRED_FLAGS", "PERCEPTION_FLAGS", "ProfileWarning", "UnsupportedCPU",
           "ensure", "status", "machine", "compare", "check_cpu", "profile_env", "plain_env", "warn_if_inactive",
           "pin_opencv", "pin_torch"]

PROFILE = "twincell-numerics/1"

#: Variables read at start-up by glibc, numpy, OpenBLAS, MKL, oneDNN, ATen and Mesa.
PROFILE_ENV: Mapping[str, str] = {
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4",
    # numpy >= 2.4's dispatch groups, then the feature names of the numpys before (2.0, the declared floor): each
    # ignores the other's names (with an ImportWarning, hidden by default).
    "NPY_DISABLE_CPU_FEATURES": "X86_V3,X86_V4,AVX512_ICL,AVX512_SPR,FMA3,AVX2,AVX512F,AVX512CD,AVX512_KNL,"
                                "AVX512_KNM,AVX512_SKX,AVX512_CLX,AVX512_CNL",
    "OPENBLAS_CORETYPE": "Nehalem",
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MKL_CBWR": "COMPATIBLE",
    "ATEN_CPU_CAPABILITY": "default",
    "ONEDNN_MAX_CPU_ISA": "SSE41",
    "GALLIUM_OVERRIDE_CPU_CAPS": "sse4.1",
    "TWINCELL_NUMERICS": PROFILE,
}

_REEXEC = "_TWINCELL_NUMERICS_REEXEC"  # set on the re-executed process, so that it never loops

#: CPU features every twincell process needs (Linux /proc/cpuinfo names), with the reason.
REQUIRED_FLAGS: Mapping[str, str] = {
    "sse4_2": "numpy's wheel is built for x86-64-v2",
    "popcnt": "numpy's wheel is built for x86-64-v2",
}
#: What perception needs on top: open3d's wheel executes AVX instructions when it loads.
PERCEPTION_FLAGS: Mapping[str, str] = {"avx": "open3d's wheel executes AVX instructions when it loads"}


class ProfileWarning(UserWarning):
    """This process runs without the numerics profile: its results may differ from another machine's."""


class UnsupportedCPU(TwincellError):
    """The CPU lacks an instruction set twincell's wheels need; raised before they die of SIGILL."""


def profile_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with the profile's variables set. Other glibc
    tunables are replaced, not kept: glibc 2.36 cuts ``GLIBC_TUNABLES`` after its first tunable in the
    environment the program sees, so a second one would not reach the session's nodes."""
    env = dict(os.environ if base is None else base)
    env.update(PROFILE_ENV)
    return env


def plain_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) without the profile's variables: what a process
    started outside twincell would have (to measure or test the difference)."""
    return {k: v for k, v in (os.environ if base is None else base).items()
            if k not in PROFILE_ENV and k != _REEXEC}


def _start_environ() -> dict[str, str]:
    """The environment this process was started with (not what it set since)."""
    try:
        with open("/proc/self/environ", "rb") as f:
            raw = f.read()
    except OSError:  # not Linux: fall back to the current environment
        return dict(os.environ)
    out = {}
    for item in raw.split(b"\0"):
        key, sep, value = item.partition(b"=")
        if sep:
            out[key.decode(errors="replace")] = value.decode(errors="replace")
    return out


def status() -> dict:
    """Whether this process started under the profile, and which variables were missing or other."""
    start = _start_environ()
    off = {k: start.get(k) for k, v in PROFILE_ENV.items() if start.get(k) != v}
    return {"profile": PROFILE if not off else "none", "active": not off,
            "differs": {k: ("unset" if v is None else v) for k, v in off.items()}}


def _cpu_flags() -> tuple[str, set[str]]:
    model, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model in ("unknown", "", "x86_64"):
                    model = value.strip()
                elif key == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return model, flags


def _emulated_features() -> list[str]:
    """The CPU features CPUID reports to this process (under qemu-user, the emulated CPU's), from numpy."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # pragma: no cover - older numpy
        return []
    return sorted(k for k, v in __cpu_features__.items() if v)


def machine() -> dict[str, str]:
    """What a log records of the machine: CPU model and flags, the features CPUID reports (they differ
    from /proc/cpuinfo under an emulator), and the numerics profile it ran under."""
    model, flags = _cpu_flags()
    st = status()
    out = {"cpu_model": model, "cpu_flags": " ".join(sorted(flags)),
           "cpuid_features": " ".join(_emulated_features()), "machine": platform.machine(),
           "numerics_profile": st["profile"]}
    if st["differs"]:
        out["numerics_differs"] = ", ".join(f"{k}={v}" for k, v in sorted(st["differs"].items()))
    return out


def compare(recorded: Mapping[str, str] | None) -> list[str]:
    """What a re-run should say about the numerics it runs under against the log's ``machine`` record:
    nothing where both ran under this profile, else one line each."""
    here = status()
    out = []
    if not here["active"]:
        out.append(f"this re-run did not start under the numerics profile {PROFILE} "
                   f"({', '.join(sorted(here['differs']))} differ): a divergence may be this machine's CPU")
    if not recorded:
        out.append("the log does not record its machine (recorded before the numerics profile): a divergence may "
                   "be the recording machine's CPU")
    elif recorded.get("numerics_profile") != PROFILE:
        out.append(f"the log was recorded under numerics profile {recorded.get('numerics_profile', 'none')!r} on "
                   f"{recorded.get('cpu_model', 'an unknown CPU')}, this re-run runs under {PROFILE!r}: a divergence "
                   f"may be the CPU, not the code")
    return out


def check_cpu(flags: set[str] | None = None, need: Mapping[str, str] = REQUIRED_FLAGS) -> None:
    """Refuse, with the reason, a CPU that lacks what the wheels need (rather than die of SIGILL later).
    Under qemu-user /proc/cpuinfo is the host's: the CPUID features numpy reports decide there."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return
    if flags is None:
        cpuid = {f.lower() for f in _emulated_features()}
        flags = {"sse4_2" if f == "sse42" else f for f in cpuid} if cpuid else _cpu_flags()[1]
    missing = [f for f in need if f not in flags]
    if missing:
        why = "; ".join(f"{f}: {need[f]}" for f in missing)
        raise UnsupportedCPU(f"this CPU lacks {', '.join(missing)} ({why}). twincell needs an x86-64 CPU with AVX "
                             f"(Intel Sandy Bridge or AMD Bulldozer, 2011, or newer); without AVX only the twin, "
                             f"the planner and the plant run (x86-64-v2: Intel Nehalem, 2008)")


def ensure(argv: list[str] | None = None) -> None:
    """Re-execute this interpreter under the profile unless it started under it. Call it first thing
    at an entry point, before numpy, torch or OpenCV load. ``TWINCELL_NUMERICS=off`` opts out (a
    warning says so once the cores run)."""
    if os.environ.get("TWINCELL_NUMERICS") == "off":
        return
    st = status()
    if st["active"]:
        return
    if os.environ.get(_REEXEC) == PROFILE:  # exec'd once already: do not loop
        warnings.warn(f"could not start under the numerics profile ({st['differs']})", ProfileWarning, 2)
        return
    env = profile_env()
    env[_REEXEC] = PROFILE
    args = list(sys.orig_argv if argv is None else argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *args[1:]], env)


_WARNED = False


def warn_if_inactive() -> None:
    """One warning per process that did not start under the profile (opted out with
    ``TWINCELL_NUMERICS=off`` too). The cores call it when built."""
    global _WARNED
    if _WARNED:
        return
    st = status()
    if st["active"]:
        return
    _WARNED = True
    warnings.warn("this process did not start under twincell's numerics profile "
                  f"({', '.join(sorted(st['differs']))} differ): its results may differ in the last bits "
                  "from another machine's. Run it through `twincell`, `bash scripts/test.sh`, or "
                  "`python -m twincell.numerics exec -- CMD`", ProfileWarning, stacklevel=2)


def pin_opencv(cv2) -> None:
    """OpenCV's baseline (SSE3) code paths and one thread: its dispatch reaches AVX-512 on the CPUs that
    have it, which no emulator here can check."""
    cv2.setUseOptimized(False)
    cv2.setNumThreads(1)


def pin_torch(torch) -> None:
    """One torch thread: a reduction split over threads sums in another order."""
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _main(argv: list[str]) -> int:
    """``python -m twincell.numerics [show|env|exec -- CMD ...]``"""
    import json

    if not argv or argv[0] == "show":
        print(json.dumps({**machine(), **status()}, indent=2))
        return 0
    if argv[0] == "env":  # for a shell: eval "$(python -m twincell.numerics env)"
        for k, v in PROFILE_ENV.items():
            print(f"export {k}={v}")
        return 0
    if argv[0] == "exec":
        cmd = argv[2:] if len(argv) > 1 and argv[1] == "--" else argv[1:]
        if not cmd:
            print("usage: python -m twincell.numerics exec -- CMD [ARGS ...]", file=sys.stderr)
            return 2
        os.execvpe(cmd[0], cmd, profile_env())
    print(f"unknown command {argv[0]!r}; use show, env or exec -- CMD", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
