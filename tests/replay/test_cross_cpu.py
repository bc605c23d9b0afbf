"""The golden episodes re-run to the same bits on CPUs with other instruction sets, emulated by qemu-user
on this one: Sandy Bridge (AVX, no FMA or AVX2) and Haswell (AVX2 and FMA); and without AVX (Nehalem)
the cores that need no open3d still do, while perception refuses with a clear error.

Each verify runs its cores in one process (``--workers 1``): a process that qemu-user runs forks or
execs natively, and it can deadlock on a fork from a threaded parent. A time limit bounds each run.
``bench/bench_numerics.py`` runs the whole matrix (every golden, more CPU models, a closed-loop what-if).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from twincell import numerics

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
QEMU = shutil.which("qemu-x86_64")
LIMIT_S = 900  # about 40 s each here; a hung emulator fails the test instead of the suite

pytestmark = [pytest.mark.slow, pytest.mark.emulated]


def _emulated(cpu: str, *args: str) -> subprocess.CompletedProcess:
    if QEMU is None:
        pytest.fail("qemu-x86_64 is missing: scripts/setup.sh installs it (apt-get install -t bookworm-backports "
                    "qemu-user)")
    return subprocess.run([QEMU, "-cpu", cpu, sys.executable, "-m", "twincell.cli", *args],
                          capture_output=True, text=True, timeout=LIMIT_S, env=numerics.profile_env())


@pytest.mark.parametrize("cpu", ["SandyBridge", "Haswell"])
@pytest.mark.parametrize("golden", ["halt_foreign", "light_switch"])
def test_a_golden_episode_verifies_identically_on_an_emulated_cpu(golden, cpu):
    out = _emulated(cpu, "verify", str(DATASETS / f"{golden}.mcap"), "--workers", "1", "--json")
    report = json.loads(out.stdout.strip().splitlines()[-1]) if out.stdout.strip() else {}
    assert out.returncode == 0 and report.get("identical"), (golden, cpu, report.get("first_divergence"),
                                                             out.stderr[-2000:])
    for core in ("twin", "planner", "plant"):
        assert report["cores"][core]["checked"] > 0, (golden, core)
    if golden == "halt_foreign":  # logged with images: perception re-run too
        assert report["cores"]["perception"]["checked"] > 0


def test_without_avx_the_twin_planner_and_plant_give_the_same_bits():
    out = _emulated("Nehalem", "verify", str(DATASETS / "light_switch.mcap"), "--cores", "twin,planner,plant",
                    "--workers", "1", "--json")
    report = json.loads(out.stdout.strip().splitlines()[-1]) if out.stdout.strip() else {}
    assert out.returncode == 0 and report.get("identical"), (report.get("first_divergence"), out.stderr[-2000:])


def test_without_avx_perception_refuses_with_a_clear_error_not_a_signal():
    out = _emulated("Nehalem", "verify", str(DATASETS / "halt_foreign.mcap"), "--cores", "perception", "--workers", "1")
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "lacks avx" in out.stderr and "open3d" in out.stderr
