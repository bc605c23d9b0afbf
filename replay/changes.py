"""``--set NAME=VALUE``: the planner parameters a replay may change (what-if, a deliberate divergence)."""

from __future__ import annotations

__all__ = ["PLANNER_FIELDS", "parse_changes"]

# name on the command line (the paper's symbols, case-insensitive) -> PlannerConfig field
PLANNER_FIELDS = {"d_t": "d_t", "d_f": "d_f", "d_s": "d_s", "task_zone": "task_zone", "zone_floor": "zone_floor",
                  "mode": "mode", "policy": "policy", "stochastic": "stochastic"}


def parse_changes(items: list[str]) -> dict:
    """PlannerConfig field -> value from ``NAME=VALUE`` strings; a bad one is a ConfigError that says
    what the names and values may be."""
    from twincell.errors import ConfigError

    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        key = PLANNER_FIELDS.get(name.strip().lower())
        if not sep or key is None:
            raise ConfigError(f"--set {item!r}: expected NAME=VALUE with NAME one of D_T, D_F, D_S, task_zone, "
                              "zone_floor, mode, policy, stochastic")
        value = value.strip()
        if key in ("d_t", "d_f", "d_s", "task_zone", "zone_floor"):
            try:
                out[key] = float(value)
            except ValueError:
                raise ConfigError(f"--set {item!r}: {name} must be a number of metres (D_T, D_F, task_zone, "
                                  "zone_floor) or a step size (D_S)") from None
        elif key == "stochastic":
            if value.lower() not in ("true", "false", "1", "0"):
                raise ConfigError(f"--set {item!r}: stochastic is true or false")
            out[key] = value.lower() in ("true", "1")
        else:
            out[key] = value
    return out
