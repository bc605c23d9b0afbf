"""The scripted stage machine: the push that slows down before its end."""

import numpy as np
from pytest import approx

from planning.scripted import SCRIPTS, SLOW_MIN_STEP, PlannerObservation, ScriptState, scripted_step

D_S = 0.037


def _push_step(distance: float) -> float:
    """How far the cube_push script moves the TCP in one step of its push, ``distance`` from the push's end."""
    push = next(i for i, p in enumerate(SCRIPTS["cube_push"]) if p.name == "push")
    goal = np.array([0.30, 0.0, 0.018])
    tcp = np.eye(4)
    tcp[:3, 3] = goal + [distance, 0.0, 0.0]
    state = ScriptState(phase=push, anchor=tcp.copy())
    _, nxt, _, phase = scripted_step("cube_push", state, PlannerObservation(tcp, tcp, goal), D_S)
    assert phase == "push"
    return float(np.linalg.norm(nxt[:3, 3] - tcp[:3, 3]))


def test_the_push_slows_down_before_its_end_so_the_cube_stops_with_the_fingers():
    slow = next(p for p in SCRIPTS["cube_push"] if p.name == "push").slow_within
    assert slow > D_S
    assert _push_step(0.11) == approx(D_S)                # full steps far from the end
    assert _push_step(slow / 2) == approx(D_S / 2)           # shrinking with what is left
    assert _push_step(0.004) == approx(0.004)                # the last step lands on it
    assert _push_step(0.008) == approx(SLOW_MIN_STEP)        # never slower than this
    # no other phase of any task slows down
    assert [p.name for s in SCRIPTS.values() for p in s if p.slow_within] == ["push"]
