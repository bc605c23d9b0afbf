"""The scripted stage machine of each task: the waypoints the geometry planner follows.

A pure step function: ``scripted_step(task, state, obs, D_S)`` returns the new script state, the next
TCP pose and the gripper command. It sees only what a planner sees (TCP, grasp pose, goal position),
whether those come from the twin's ground truth or from perception, so live and replay run the same.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from planning.geometry import cartesian_step, pose_error
from planning.stages import GRASP_TASKS

__all__ = ["PlannerObservation", "ScriptState", "Phase", "SCRIPTS", "EXECUTE_PHASE", "scripted_step", "resync", "push_lost"]

REACH_TOLERANCE = 0.002  # m: a contact waypoint counts as reached within 2 mm...
REACH_ROT_TOLERANCE = 0.02  # ...and 0.02 rad
VIA_TOLERANCE = 0.01  # m: a via point in free space (pre-grasp, lift, carry, retreat) within 1 cm
SLOW_MIN_STEP = 0.005  # m: the shortest step of a slowing approach
# A push task's fingers have lost the target when they are farther than PUSH_OFF_LINE off the line from
# the target's push point to the goal (sideways or in height); they are back on it within PUSH_ON of the
# push point.
PUSH_OFF_LINE = 0.02
PUSH_ON = 0.01


@dataclass(frozen=True)
class PlannerObservation:
    """What the planner knows at one control step."""

    tcp_pose: np.ndarray       # measured TCP pose (4x4)
    grasp_pose: np.ndarray     # where the TCP grabs or touches the target (4x4)
    goal_position: np.ndarray  # where the Executing stage ends (3,)


@dataclass(frozen=True)
class ScriptState:
    """Progress through a task's phases. ``anchor`` is the grasp pose seen when the script started, so
    waypoints relative to the target's start stay fixed while the target moves; ``goal`` is the goal
    position seen then (a push task's goal point moves when the face to push changes)."""

    phase: int = 0
    waited: int = 0
    anchor: np.ndarray | None = None
    goal: np.ndarray | None = None  # the goal position seen with the anchor


@dataclass(frozen=True)
class Phase:
    name: str
    target: Callable[[PlannerObservation, np.ndarray], np.ndarray]  # (obs, anchor) -> TCP pose
    gripper_open: bool
    wait: int = 0  # > 0: hold for this many steps instead of reaching a waypoint
    tolerance: float = REACH_TOLERANCE
    # m: within this of the waypoint the steps shrink with what is left (to SLOW_MIN_STEP at least), so that
    # a part pushed ahead of the fingers stops with them instead of sliding on past the goal
    slow_within: float = 0.0


def _up(pose: np.ndarray, dz: float) -> np.ndarray:
    out = pose.copy()
    out[2, 3] += dz
    return out


def _at(position: np.ndarray, like: np.ndarray) -> np.ndarray:
    out = like.copy()
    out[:3, 3] = position
    return out


def _lift(dz: float) -> Callable[[PlannerObservation, np.ndarray], np.ndarray]:
    """Straight up from wherever the TCP is, to ``dz`` above the anchor: resuming after the policy moved
    the arm away, the planner does not go back to where the lift began."""

    def target(obs: PlannerObservation, anchor: np.ndarray) -> np.ndarray:
        p = obs.tcp_pose[:3, 3].copy()
        p[2] = max(p[2], anchor[2, 3] + dz)
        return _at(p, anchor)

    return target


def _hold(obs: PlannerObservation, anchor: np.ndarray) -> np.ndarray:
    return obs.tcp_pose


def _arc(fraction: float) -> Callable[[PlannerObservation, np.ndarray], np.ndarray]:
    """A point on the way from the grasp point to the goal, bowed up like a lever's arc."""

    def target(obs: PlannerObservation, anchor: np.ndarray) -> np.ndarray:
        a, b = anchor[:3, 3], obs.goal_position
        chord = float(np.linalg.norm(b - a))
        p = a + fraction * (b - a)
        p[2] += 4.0 * fraction * (1.0 - fraction) * 0.11 * chord  # sagitta of a 50° arc: 0.11 chord
        return _at(p, anchor)

    return target


_CLOSE_WAIT, _OPEN_WAIT = 8, 6

SCRIPTS: dict[str, tuple[Phase, ...]] = {
    "pick_place": (
        Phase("pre-grasp", lambda o, a: _up(a, 0.08), True, tolerance=VIA_TOLERANCE),
        Phase("descend", lambda o, a: o.grasp_pose, True),
        Phase("grasp", _hold, False, wait=_CLOSE_WAIT),
        Phase("lift", _lift(0.10), False, tolerance=VIA_TOLERANCE),
        Phase("carry", lambda o, a: _up(_at(o.goal_position, a), 0.10), False, tolerance=VIA_TOLERANCE),
        Phase("lower", lambda o, a: _up(_at(o.goal_position, a), 0.004), False),
        Phase("release", _hold, True, wait=_OPEN_WAIT),
        Phase("retreat", lambda o, a: _up(_at(o.goal_position, a), 0.10), True, tolerance=VIA_TOLERANCE),
    ),
    "drawer_open": (
        Phase("pre-grasp", lambda o, a: _up(a, 0.06), True, tolerance=VIA_TOLERANCE),
        Phase("descend", lambda o, a: o.grasp_pose, True),
        Phase("grasp", _hold, False, wait=_CLOSE_WAIT),
        Phase("pull", lambda o, a: _at(o.goal_position, a), False),
        Phase("release", _hold, True, wait=_OPEN_WAIT),
    ),
    "light_switch": (
        Phase("pre-grasp", lambda o, a: _up(a, 0.06), True, tolerance=VIA_TOLERANCE),
        Phase("descend", lambda o, a: o.grasp_pose, True),
        Phase("grasp", _hold, False, wait=_CLOSE_WAIT),
        Phase("flip-1", _arc(0.33), False),
        Phase("flip-2", _arc(0.67), False),
        Phase("flip-3", _arc(1.0), False),
        Phase("release", _hold, True, wait=_OPEN_WAIT),
    ),
    "button_press": (
        Phase("pre-touch", lambda o, a: _up(a, 0.06), False, tolerance=VIA_TOLERANCE),
        Phase("touch", lambda o, a: o.grasp_pose, False),
        Phase("press", lambda o, a: _at(o.goal_position, a), False),
        Phase("hold", _hold, False, wait=_OPEN_WAIT),
    ),
    "cube_push": (
        Phase("pre-touch", lambda o, a: _up(a, 0.08), False, tolerance=VIA_TOLERANCE),
        Phase("touch", lambda o, a: a, False),
        Phase("push", lambda o, a: _at(o.goal_position, a), False, slow_within=0.08),
        Phase("hold", _hold, False, wait=_OPEN_WAIT),
    ),
}


# Index of each script's first Executing phase (after the grab or the touch), for ``resync``.
EXECUTE_PHASE = {"pick_place": 3, "drawer_open": 3, "light_switch": 3, "button_press": 2, "cube_push": 2}
# Tasks that push a free target ahead of the closed fingers: the policy, avoiding, can leave it behind or
# knock it off its line, and a push resumed from there would miss it or drive it the wrong way.
_PUSH_TASKS = ("cube_push",)


def push_lost(obs: PlannerObservation) -> bool:
    """Whether the fingers are off the target's push line: beside it or above it. Where along the line
    they are does not count: trailing behind the target the push catches up, and ahead of its push point
    is where the fingers are seen while they push a target whose sighting is a frame old."""
    offset = obs.tcp_pose[:3, 3] - obs.grasp_pose[:3, 3]
    heading = obs.goal_position[:2] - obs.grasp_pose[:2, 3]
    length = float(np.linalg.norm(heading))
    if length < 1e-6:
        return bool(np.linalg.norm(offset) > PUSH_OFF_LINE)
    u = np.append(heading / length, 0.0)
    along = float(offset @ u)
    return bool(np.linalg.norm(offset - along * u) > PUSH_OFF_LINE)


def resync(task: str, state: ScriptState, stage: int, obs: PlannerObservation) -> ScriptState:
    """Bring the script in line with the cell's stage after another controller (the RL policy) moved
    the arm: a target grabbed meanwhile skips to the Executing phases; a target let go (or, for a
    grab task, never grabbed) sends the script back to its first phase from where the target is now. A
    script that has run out while the task is still unfinished (the target knocked off course) starts
    again from where the target is now. A pushed target is followed by ``_resync_push``."""
    execute = EXECUTE_PHASE[task]
    if state.phase >= len(SCRIPTS[task]):
        return _start(obs)
    if task in _PUSH_TASKS and stage == 3:
        return _resync_push(state, execute, obs)
    if stage == 3 and state.phase < execute:
        return ScriptState(phase=execute, anchor=state.anchor)
    if stage < 3 and state.phase >= execute and task in GRASP_TASKS:
        return _start(obs)
    return state


def _start(obs: PlannerObservation) -> ScriptState:
    """The script from its first phase, anchored where the target is now."""
    return ScriptState(phase=0, anchor=obs.grasp_pose.copy(), goal=obs.goal_position.copy())


def _moved(a: np.ndarray | None, b: np.ndarray) -> bool:
    return a is None or bool(np.linalg.norm(a - b) > PUSH_ON)


def _resync_push(state: ScriptState, execute: int, obs: PlannerObservation) -> ScriptState:
    """A push task's target, once touched: the push goes on while the fingers are on its line and the face
    to push is the one it began on; otherwise the target is approached afresh from above. An approach
    aimed where the target no longer is starts again, and one that reaches the push point pushes."""
    face_changed = _moved(state.goal, obs.goal_position)
    if state.phase >= execute:
        return _start(obs) if face_changed or push_lost(obs) else state
    if not _moved(obs.tcp_pose[:3, 3], obs.grasp_pose[:3, 3]):
        return ScriptState(phase=execute, anchor=obs.grasp_pose.copy(), goal=obs.goal_position.copy())
    if face_changed or _moved(state.anchor[:3, 3] if state.anchor is not None else None, obs.grasp_pose[:3, 3]):
        return _start(obs)
    return state


def scripted_step(task: str, state: ScriptState, obs: PlannerObservation, step_size: float
                  ) -> tuple[ScriptState, np.ndarray, bool, str]:
    """One control step of the scripted planner: (new state, next TCP pose, gripper open, phase name).

    Advances past every waypoint already reached, then steps at most D_S toward the current one (less
    within a phase's ``slow_within`` of it).
    After the last phase it holds the current pose.
    """
    try:
        phases = SCRIPTS[task]
    except KeyError:
        raise ValueError(f"no script for task {task!r}; scripted tasks: {', '.join(SCRIPTS)}") from None
    if state.anchor is None:
        state = replace(state, anchor=obs.grasp_pose.copy(), goal=obs.goal_position.copy())
    while state.phase < len(phases):
        phase = phases[state.phase]
        if phase.wait:
            if state.waited < phase.wait:
                return replace(state, waited=state.waited + 1), obs.tcp_pose, phase.gripper_open, phase.name
        else:
            goal = phase.target(obs, state.anchor)
            dp, dr = pose_error(obs.tcp_pose, goal)
            if dp > phase.tolerance or dr > REACH_ROT_TOLERANCE:
                step = step_size
                if phase.slow_within and dp < phase.slow_within:
                    step = max(step_size * dp / phase.slow_within, min(SLOW_MIN_STEP, step_size))
                return state, cartesian_step(obs.tcp_pose, goal, step), phase.gripper_open, phase.name
        state = replace(state, phase=state.phase + 1, waited=0)
    return state, obs.tcp_pose, phases[-1].gripper_open, "done"
