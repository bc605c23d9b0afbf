"""The planner core: the adaptive planner of the paper on the twin's view of the cell, exactly as
``learn.envs.TwinCellEnv`` runs it in training and evaluation. While D_ro > D_T (less within the task
zone of ``planning.adaptive``) the geometry planner takes a straight Cartesian step toward the stage's
goal; otherwise the policy acts (Eq. 5 in, Eq. 6 out, through the same safety envelope). Either goal
goes through the closed-form IK with the joint speed limit. A safety halt, or a target not yet seen,
holds the arm where it is.

One decision per robot state: the planner answers step k only after the robot has reported executing
the command for step k-1 (that report is the robot state).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from capture.cores.convert import Output, Sequencer, from_matrix, header, matrix
from capture.messages import EpisodeEvent, PlannerDecision, PlannerMode, RobotCommand, RobotState, TwinState, topic_key
from learn.control import GeometryController, JointMotion, observation, rl_goal
from learn.reward import RewardConfig, StepEvents, reward_terms
from planning.adaptive import TASK_ZONE, DroHistory, Mode, choose_mode, switch_distance
from twin.tasks import TASKS
from twincell import numerics
from twincell.errors import ConfigError, UnknownNameError

__all__ = ["PlannerConfig", "PlannerCore", "PLANNER_MODES"]

PLANNER_MODES = ("adaptive", "pure", "geometry")


@dataclass(frozen=True)
class PlannerConfig:
    """``mode``: adaptive (the paper's method), pure (the policy always) or geometry (never the policy).
    ``policy``: a policy file; None takes the shipped policy of the task (not needed in geometry mode).
    ``task_zone``: the radius about the stage's manipulation point within which the switch distance is
    D_F, more for an obstacle closing in (``planning.adaptive``; 0: the paper's switch on D_T alone)."""

    cell: str = "cell0"
    task: str = "pick_place"
    mode: str = "adaptive"
    d_t: float = 0.29
    d_s: float = 0.037
    task_zone: float = TASK_ZONE
    policy: str | None = None
    stochastic: bool = True
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise UnknownNameError("task", self.task, TASKS)
        if self.mode not in PLANNER_MODES:
            raise UnknownNameError("planner mode", self.mode, PLANNER_MODES)
        if not 0 < self.d_t < 2:
            raise ConfigError(f"D_T must be a switch distance in metres in (0, 2), got {self.d_t!r}")
        if not 0 < self.d_s <= 0.1:
            raise ConfigError(f"D_S must be a step size in (0, 0.1], got {self.d_s!r}")
        if not 0 <= self.task_zone < 2:
            raise ConfigError(f"task_zone must be a radius in metres in [0, 2) (0: the paper's switch), "
                              f"got {self.task_zone!r}")


@dataclass(frozen=True)
class _View:
    """The twin state in the shape ``learn.control`` reads (a ``CellState``'s fields)."""

    tcp_pose: np.ndarray
    grasp_pose: np.ndarray
    obstacle_pose: np.ndarray | None
    goal_position: np.ndarray
    d_ro: float
    d_gt: float
    d_gp: float
    stage: int


def _view(t: TwinState) -> _View:
    d_ro = t.d_ro if np.isfinite(t.d_ro) else 10.0
    return _View(from_matrix(t.tcp_pose), from_matrix(t.grasp_pose),
                 from_matrix(t.obstacle_pose) if t.has_obstacle else None, np.asarray(t.goal_position, float),
                 float(d_ro), float(t.d_gt), float(t.d_gp), int(t.stage))


class PlannerCore:
    def __init__(self, config: PlannerConfig = PlannerConfig(), policy=None) -> None:
        numerics.warn_if_inactive()
        self.config = config
        self.grasp_task = TASKS[config.task].grasp
        if policy is None and config.mode != "geometry":
            from learn.policy import load_policy
            from learn.shipped import shipped_policy

            policy = load_policy(config.policy or shipped_policy(config.task), config.task)
        self.policy = policy
        self.seq = Sequencer()
        self.episode = -1

    def key(self, suffix: str) -> str:
        return topic_key(self.config.cell, suffix)

    def start_episode(self, event: EpisodeEvent, episode: int) -> None:
        world = json.loads(event.world_json or "{}")
        if world.get("task", self.config.task) != self.config.task:
            raise ConfigError(f"episode is for task {world.get('task')!r}, this planner plans {self.config.task!r}")
        self.episode = episode
        self.geometry = GeometryController(self.config.task, self.config.d_s)
        self.joints = JointMotion()
        # The policy's action noise: a generator seeded by the episode, as in evaluation.
        self.rng = np.random.default_rng(int(event.seed)) if self.config.stochastic else None
        self._previous: TwinState | None = None
        self.d_ro = DroHistory()  # this episode's D_ro, for the closing speed

    def decide(self, twin: tuple[TwinState, int], robot: tuple[RobotState, int]) -> list[Output]:
        """The decision and the command for the robot state the twin state was computed for. A halt
        comes with the twin state (the safety state of the detections it rests on), so that a halt
        applies to exactly the steps it applied to live, whatever the order the bus delivered in."""
        (t, t_seq), (r, r_seq) = twin, robot
        if t.step != r.step:
            raise ConfigError(f"twin state is for step {t.step}, robot state for step {r.step}")
        inputs = [(self.key("twin/state"), t_seq), (self.key("robot/state"), r_seq)]
        view = _view(t)
        q_now = np.asarray(r.joint_positions, float)
        reward = self._reward(t)
        c = self.config
        self.d_ro.push(view.d_ro)
        d_switch = switch_distance(c.d_t, view.stage, view.d_gt, view.d_gp, c.reward.d_f, c.task_zone,
                                   float(self.d_ro.closing()[0]))
        decision = PlannerDecision(step=r.step, stage=view.stage, d_ro=view.d_ro, d_t=d_switch, reward=reward,
                                   reachable=True, task_zone=d_switch < c.d_t)
        hold_reason = (t.halt_reason or "safety halt") if t.halt else \
            None if t.target_seen else "waiting for perception to see the target"
        gripper_open = r.gripper_open
        if hold_reason is not None:
            decision.mode, decision.halt_reason = PlannerMode.PLANNER_MODE_HALT, hold_reason
            q, goal = q_now, view.tcp_pose
            self.joints = JointMotion()  # a halted move is not carried on afterwards
        else:
            mode = Mode.RL if self.config.mode == "pure" else Mode.GEOMETRY if self.config.mode == "geometry" \
                else choose_mode(view.d_ro, d_switch)
            if mode is Mode.GEOMETRY:
                goal, gripper_open, phase = self.geometry.command_from(view.tcp_pose, view.grasp_pose,
                                                                       view.goal_position, view.stage)
                decision.mode, decision.phase = PlannerMode.PLANNER_MODE_GEOMETRY, phase
            else:
                obs = observation(view)
                action = np.asarray(self.policy.act(obs, self.rng), dtype=np.float32)
                goal, gripper_open = rl_goal(view, action, self.config.d_s, self.grasp_task)
                decision.mode = PlannerMode.PLANNER_MODE_RL
                decision.observation.extend(obs.tolist())
                decision.action.extend(action.tolist())
            q = self.joints.command(goal, q_now, float(view.tcp_pose[2, 3]))
            if q is None:
                q, decision.reachable = q_now, False
        decision.tcp_goal.CopyFrom(matrix(goal))
        n = self.seq.next("planner/decision")
        decision.header.CopyFrom(header(n, r.header.stamp, self.episode, inputs))
        m = self.seq.next("robot/command")
        command = RobotCommand(header=header(m, r.header.stamp, self.episode,
                                             [*inputs, (self.key("planner/decision"), n)]),
                               for_step=r.step, joint_targets=np.asarray(q, float).tolist(),
                               gripper_open=bool(gripper_open), hold=hold_reason is not None)
        return [Output("planner/decision", decision, n), Output("robot/command", command, m)]

    def _reward(self, t: TwinState) -> float:
        """Eqs. 9-16 for the step that led to this twin state, from the twin's stage changes (the planner
        does not see collisions; the plant judges those)."""
        before, self._previous = self._previous, t
        if before is None:
            return 0.0
        events = StepEvents(collided=False, arrived=t.stage >= 2 and before.stage == 1,
                            manipulated=t.stage == 3 and before.stage < 3, finished=t.task_done)
        d_ro = t.d_ro if np.isfinite(t.d_ro) else 10.0
        return float(reward_terms(t.stage, t.d_gt, t.d_gp, d_ro, events, self.config.reward).total)
