"""The numerics profile: every twincell process starts under it, and one that did not says so."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from twincell import numerics

_NO_PROFILE = numerics.plain_env()

_PROBE = """
import json, warnings, numpy as np
from twincell import numerics
numerics.ensure()
add = np.lib.introspect.opt_func_info(func_name="add", signature="float64")["add"]["ddd"]["current"]
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from capture.cores.planner import PlannerCore
    PlannerCore()
warned = [str(w.message) for w in caught if w.category is numerics.ProfileWarning]
print(json.dumps({"status": numerics.status(), "numpy_add": add, "warned": warned}))
"""


def _probe(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_suite_runs_under_the_numerics_profile():
    st = numerics.status()
    assert st["active"], (f"the tests run without the numerics profile ({st['differs']}): run them with "
                          "`bash scripts/test.sh` or `python -m twincell.numerics exec -- python -m pytest`")


def test_numpy_runs_its_baseline_loops_under_the_profile():
    """numpy 2.4 names its dispatch groups (X86_V3, X86_V4, ...): the feature names older numpys took are
    ignored with no more than an ImportWarning, and the AVX2 loops would still run."""
    info = np.lib.introspect.opt_func_info(func_name="add", signature="float64")["add"]["ddd"]
    assert info["current"].startswith("baseline"), info


def test_a_process_started_without_the_profile_re_executes_itself_under_it():
    probe = _probe(_NO_PROFILE)
    assert probe["status"]["active"], probe
    assert probe["numpy_add"].startswith("baseline"), probe
    assert probe["warned"] == []


def test_the_opt_out_runs_without_the_profile_and_the_cores_say_so():
    probe = _probe({**_NO_PROFILE, "TWINCELL_NUMERICS": "off"})
    assert not probe["status"]["active"]
    assert "GLIBC_TUNABLES" in probe["status"]["differs"]
    assert len(probe["warned"]) == 1 and "numerics profile" in probe["warned"][0]


def test_variables_set_after_the_process_started_do_not_count(monkeypatch):
    """glibc reads its tunables when the program loads: a variable set later changes nothing, so the
    status reads the environment the process started with."""
    code = ("import os; from twincell import numerics; os.environ.update(numerics.PROFILE_ENV); "
            "print(numerics.status()['active'])")
    out = subprocess.run([sys.executable, "-c", code], env={**_NO_PROFILE, "TWINCELL_NUMERICS": "off"},
                         capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_a_core_built_without_the_profile_warns_once(monkeypatch):
    monkeypatch.setattr(numerics, "status", lambda: {"profile": "none", "active": False, "differs": {"MKL_CBWR": "unset"}})
    monkeypatch.setattr(numerics, "_WARNED", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        numerics.warn_if_inactive()
        numerics.warn_if_inactive()
    assert [w.category for w in caught] == [numerics.ProfileWarning]
    assert "MKL_CBWR" in str(caught[0].message)


def test_the_machine_record_names_the_cpu_and_the_profile():
    rec = numerics.machine()
    assert rec["numerics_profile"] == numerics.PROFILE
    assert rec["cpu_model"] and "sse2" in rec["cpu_flags"].split()
    assert "SSE2" in rec["cpuid_features"].split()


def test_verify_says_when_a_log_was_recorded_under_another_profile_or_none():
    assert numerics.compare(numerics.machine()) == []
    assert "does not record its machine" in numerics.compare(None)[0]
    other = numerics.compare({"numerics_profile": "none", "cpu_model": "Intel Xeon"})
    assert len(other) == 1 and "'none'" in other[0] and "Intel Xeon" in other[0]


def test_a_cpu_without_what_the_wheels_need_is_refused_with_the_reason():
    with pytest.raises(numerics.UnsupportedCPU, match="lacks avx.*open3d"):
        numerics.check_cpu({"sse4_2", "popcnt"}, need={**numerics.REQUIRED_FLAGS, **numerics.PERCEPTION_FLAGS})
    with pytest.raises(numerics.UnsupportedCPU, match="lacks sse4_2, popcnt.*numpy"):
        numerics.check_cpu({"sse2"})
    numerics.check_cpu({"sse4_2", "popcnt"})  # the twin, the planner and the plant need no more
