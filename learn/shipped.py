"""The shipped policies: one adaptive-PPO policy per task in ``learn/policies/``, with a manifest that
says how each was trained (the exact command), how long it took, and its 200-episode evaluation."""

from __future__ import annotations

import json
from pathlib import Path

from learn.policy import PolicyError, file_sha256

__all__ = ["POLICY_DIR", "MANIFEST", "METHODS", "BASELINES", "SCENARIOS", "scenario_name", "method_dir", "shipped_policy",
           "read_manifest"]

POLICY_DIR = Path(__file__).resolve().parent / "policies"
MANIFEST = POLICY_DIR / "manifest.json"
# The methods of the paper's Table 2 this project trains: the paper's own (adaptive PPO, shipped in POLICY_DIR) and
# its baselines (each in POLICY_DIR/baselines/METHOD), as ``twincell train`` flags.
METHODS = {"adaptive_ppo": [], "ppo": ["--mode", "pure"], "adaptive_sac": ["--algo", "sac"],
           "sac": ["--algo", "sac", "--mode", "pure"], "improved_sac": ["--algo", "sac-per", "--mode", "pure"],
           "improved_ppo": ["--mode", "pure", "--action", "waypoint"]}
BASELINES = POLICY_DIR / "baselines"
# The paper's Table 3 cells: adaptive PPO trained and evaluated on another obstacle or motion than the 1D plate,
# shipped in POLICY_DIR/scenarios/OBSTACLE_MOTION.
SCENARIOS = {"plate-large_1d": ("plate-large", "1d"), "bar_1d": ("bar", "1d"), "plate_2d": ("plate", "2d"),
             "plate_3d": ("plate", "3d")}


def scenario_name(obstacle: str = "plate", motion: str = "1d") -> str | None:
    """The Table 3 scenario of a cell (None: the 1D plate of Table 2)."""
    return None if (obstacle, motion) == ("plate", "1d") else f"{obstacle}_{motion}"


def method_dir(method: str = "adaptive_ppo", scenario: str | None = None) -> Path:
    """Where a method's shipped policies and their manifest live (``scenario``: a Table 3 cell's, adaptive PPO)."""
    from twincell.errors import ConfigError, UnknownNameError

    if method not in METHODS:
        raise UnknownNameError("method", method, tuple(METHODS))
    if scenario is not None:
        if scenario not in SCENARIOS:
            raise UnknownNameError("scenario", scenario, tuple(SCENARIOS))
        if method != "adaptive_ppo":
            raise ConfigError(f"Table 3's scenarios train adaptive PPO only, not {method}")
        return POLICY_DIR / "scenarios" / scenario
    return POLICY_DIR if method == "adaptive_ppo" else BASELINES / method


def read_manifest(method: str = "adaptive_ppo", scenario: str | None = None) -> dict:
    path = (MANIFEST if method == "adaptive_ppo" and scenario is None
            else method_dir(method, scenario) / "manifest.json")
    if not path.is_file():
        return {"policies": {}}
    return json.loads(path.read_text())


def shipped_policy(task: str) -> Path:
    """The shipped policy file of a task, checked against the manifest's checksum."""
    entry = read_manifest()["policies"].get(task)
    if entry is None:
        raise PolicyError(f"no shipped policy for task {task!r}; train one with `twincell train --task {task} "
                          f"-o runs/{task}` and pass --policy runs/{task}/policy.policy")
    path = POLICY_DIR / entry["file"]
    if not path.is_file() or file_sha256(path) != entry["sha256"]:
        raise PolicyError(f"shipped policy {path} is missing or does not match the manifest's sha256; "
                          f"re-create it with: {entry['command']}")
    return path
