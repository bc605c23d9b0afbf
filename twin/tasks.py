"""The five task fixtures of the paper (Table 1), with real physics, success predicates and the stage.

Each fixture builds its actors, places its target at random in the target region x∈[0.35,0.45],
y∈[-0.20,0.20], and reports from the simulated state: the grasp pose (where the TCP must be to grab or
touch the target), the goal position D_gp is measured to, whether it is manipulated (grabbed or
touched), and whether it is finished.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import sapien

from planning.stages import TASK_NAMES
from planning.transforms import down_pose
from twin.build import Materials, add_box, add_cylinder, matrix_pose, pose_matrix
from twincell.errors import UnknownNameError

__all__ = ["TASKS", "TARGET_REGION", "TaskFixture", "make_task"]

TARGET_REGION = ((0.35, 0.45), (-0.20, 0.20))
FINGERTIP_BELOW_TCP = 0.01  # fingertips reach 1 cm past the TCP


def _yaw_of(pose: np.ndarray) -> float:
    return math.atan2(pose[1, 0], pose[0, 0])


@dataclass
class _Handles:
    """Entities a fixture owns, by role."""

    target: sapien.Entity | None = None
    joint: object | None = None
    extra: dict | None = None


class TaskFixture(ABC):
    """One task's fixture. Subclasses build actors once and re-place them on every reset."""

    name: str = ""
    grasp: bool = True  # grab (True) or touch (False) in stage 2
    target_label: str = ""

    def __init__(self, scene: sapien.Scene, materials: Materials, visual: bool) -> None:
        self.scene, self.materials, self.visual = scene, materials, visual
        self.target_entity: sapien.Entity | None = None
        self.segment_names: dict[str, sapien.Entity] = {}
        self.build()

    # -- construction ---------------------------------------------------------------------------
    @abstractmethod
    def build(self) -> None: ...

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> None:
        """Place the fixture at random from the episode's generator."""

    # -- state ----------------------------------------------------------------------------------
    @abstractmethod
    def grasp_pose(self) -> np.ndarray:
        """TCP pose at which the target is grabbed or touched."""

    @abstractmethod
    def goal_position(self) -> np.ndarray:
        """Where the TCP must go in the Executing stage (the 'placing area' of D_gp)."""

    @abstractmethod
    def progress(self) -> float:
        """The fixture's own state: drawer opening, switch angle, button depression, object distance to goal."""

    @abstractmethod
    def success(self) -> bool: ...

    def target_pose(self) -> np.ndarray:
        return pose_matrix(self.target_entity.pose)

    def pre_step(self) -> None:
        """Called before every physics step (e.g. the switch's detent)."""

    def set_target_pose(self, pose: np.ndarray) -> None:
        """Put the target where ``pose`` (this fixture's ``target_pose`` convention) says it is: how a
        digital twin takes a perceived pose. Free parts are moved; jointed ones take the joint position
        that puts their target there, within the joint's travel."""
        self.target_entity.set_pose(matrix_pose(np.asarray(pose, float)))

    def locate(self, pose: np.ndarray) -> None:
        """Lay the fixture out around its target's first sighting in an episode, the fixture at rest (the
        drawer shut, the switch off, the button up, the cube where the push starts): a real cell's world has
        no seed, so where the job's parts stand is what the camera first shows. The job itself (the place
        area, the push's length) stays. Free parts are only moved."""
        self.set_target_pose(pose)

    def touched_pose(self, tcp: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        """Where the fingers at ``tcp`` prove a touched target to be that the camera cannot see (they hide it):
        a part the fingers press cannot be above them. None when they prove nothing (the default)."""
        return None

    def _dynamic(self, name: str, build_shapes, mass: float | None = None, kinematic=False) -> sapien.Entity:
        b = self.scene.create_actor_builder()
        build_shapes(b)
        if mass is not None:
            b.set_mass_and_inertia(mass, sapien.Pose(), [mass * 1e-4] * 3)
        entity = b.build_kinematic(name=name) if kinematic else b.build(name=name)
        self.segment_names[name] = entity
        return entity

    def _settle(self, *entities: sapien.Entity) -> None:
        """Zero the velocities a previous episode left, so that an episode depends on its seed alone."""
        for entity in entities:
            body = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            body.set_linear_velocity([0.0, 0.0, 0.0])
            body.set_angular_velocity([0.0, 0.0, 0.0])

    def _static(self, name: str, build_shapes) -> sapien.Entity:
        b = self.scene.create_actor_builder()
        build_shapes(b)
        entity = b.build_static(name=name)
        self.segment_names[name] = entity
        return entity

    def _marker(self, name: str, half, color) -> sapien.Entity | None:
        """A visual-only marker (place area, goal zone); absent in physics-only scenes."""
        if not self.visual:
            return None
        b = self.scene.create_actor_builder()
        add_box(b, half, color, True, collision=False)
        entity = b.build_kinematic(name=name)
        self.segment_names[name] = entity
        return entity

    def _place_marker(self, marker, xy) -> None:
        if marker is not None:
            marker.set_pose(sapien.Pose([xy[0], xy[1], 0.0005]))


def _region_xy(rng: np.random.Generator) -> np.ndarray:
    (x0, x1), (y0, y1) = TARGET_REGION
    return np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])


CUBE_HALF = 0.015
BICYL_RADIUS, BICYL_HALF_HEIGHT, BICYL_OFFSET = 0.010, 0.020, 0.006


class PickPlace(TaskFixture):
    """Pick the target (the cube or the bicylinder, by the seed) and put it down in the place area."""

    name = "pick_place"
    PLACE_HALF = 0.04

    def build(self) -> None:
        m, v = self.materials.grip, self.visual
        self.cube = self._dynamic("cube", lambda b: add_box(b, [CUBE_HALF] * 3, (0.85, 0.15, 0.10), v, m), 0.05)

        def bicyl(b):
            for dx in (-BICYL_OFFSET, BICYL_OFFSET):
                # SAPIEN cylinders run along x: rotate to stand upright.
                add_cylinder(b, BICYL_RADIUS, BICYL_HALF_HEIGHT, (0.95, 0.75, 0.10), v, m,
                             sapien.Pose([dx, 0, 0], [0.7071068, 0, 0.7071068, 0]))

        self.bicylinder = self._dynamic("bicylinder", bicyl, 0.05)
        self.place_marker = self._marker("place_area", [self.PLACE_HALF, self.PLACE_HALF, 0.0005], (0.2, 0.7, 0.3))

    def reset(self, rng: np.random.Generator) -> None:
        xy = _region_xy(rng)
        side = 1.0 if xy[1] >= 0 else -1.0
        self.place = np.array([rng.uniform(0.22, 0.28), -side * rng.uniform(0.22, 0.30), 0.0])
        self.target_is_cube = bool(rng.integers(2) == 0)
        yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
        target, other = (self.cube, self.bicylinder) if self.target_is_cube else (self.bicylinder, self.cube)
        self.half_height = CUBE_HALF if self.target_is_cube else BICYL_HALF_HEIGHT
        other_h = BICYL_HALF_HEIGHT if self.target_is_cube else CUBE_HALF
        q = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        target.set_pose(sapien.Pose([xy[0], xy[1], self.half_height], q))
        other.set_pose(sapien.Pose([0.22, side * 0.32, other_h]))
        self._settle(self.cube, self.bicylinder)
        self.target_entity = target
        self.target_label = target.name
        self._place_marker(self.place_marker, self.place)

    def grasp_pose(self) -> np.ndarray:
        pose = self.target_pose()
        yaw = _yaw_of(pose)
        if not self.target_is_cube:
            yaw += math.pi / 2  # close across the bicylinder's narrow side
        yaw = (yaw + math.pi / 2) % (math.pi) - math.pi / 2  # the gripper is symmetric under 180°
        return down_pose(pose[:3, 3], yaw)

    def goal_position(self) -> np.ndarray:
        return np.array([self.place[0], self.place[1], self.half_height])

    def progress(self) -> float:
        return float(np.linalg.norm(self.target_pose()[:2, 3] - self.place[:2]))

    def success(self) -> bool:
        p = self.target_pose()[:3, 3]
        return bool(np.linalg.norm(p[:2] - self.place[:2]) < 0.03 and p[2] < self.half_height + 0.01)


class _JointFixture(TaskFixture):
    """A fixture built as a small articulation with one moving joint (drawer, switch, button)."""

    def _articulation(self, name: str, root_shapes, child_name: str, child_shapes, joint_type: str,
                      limits, joint_pose_in_parent: sapien.Pose, child_mass: float):
        ab = self.scene.create_articulation_builder()
        root = ab.create_link_builder()
        root.set_name(f"{name}_base")
        root_shapes(root)
        child = ab.create_link_builder(root)
        child.set_name(child_name)
        child_shapes(child)
        child.set_mass_and_inertia(child_mass, sapien.Pose(), [child_mass * 1e-4] * 3)
        child.set_joint_name(f"{name}_joint")
        # The child frame coincides with the parent's at zero travel: shapes are written in parent axes.
        child.set_joint_properties(joint_type, [limits], joint_pose_in_parent, sapien.Pose([0, 0, 0], joint_pose_in_parent.q), 0.3, 0.0)
        art = ab.build(fix_root_link=True)
        art.set_name(name)
        links = {link.name: link for link in art.links}
        for link_name, link in links.items():
            self.segment_names[link_name] = link.entity
        return art, links[child_name], art.active_joints[0]


class DrawerOpen(_JointFixture):
    """Grab the handle and pull the drawer out toward the robot by 8 cm or more."""

    name = "drawer_open"
    target_label = "drawer_handle"
    HANDLE_Z, STANDOFF, OPEN_FOR_SUCCESS, TRAVEL = 0.05, 0.045, 0.08, 0.15

    def build(self) -> None:
        v, m = self.visual, self.materials
        body_half = [0.10, 0.10, 0.04]

        def cabinet(b):  # its front face at local x=-0.10
            add_box(b, body_half, (0.55, 0.42, 0.30), v, m.smooth, sapien.Pose([0, 0, 0.04]))

        face = -0.11  # the drawer panel's front face, drawer frame
        bar_x = face - self.STANDOFF

        def drawer(b):
            add_box(b, [0.005, 0.09, 0.03], (0.75, 0.60, 0.40), v, m.smooth, sapien.Pose([face + 0.005, 0, 0.04]))
            post_half = (self.STANDOFF - 0.0075) / 2
            for dy in (-0.04, 0.04):  # posts from the panel to the bar
                add_box(b, [post_half, 0.006, 0.006], (0.3, 0.3, 0.3), v, m.smooth,
                        sapien.Pose([face - post_half, dy, self.HANDLE_Z]))
            add_box(b, [0.0075, 0.05, 0.0075], (0.15, 0.15, 0.15), v, m.grip, sapien.Pose([bar_x, 0, self.HANDLE_Z]))

        # Prismatic joint along x; opening (toward the robot at the origin) is negative joint travel.
        self.art, self.drawer_link, self.joint = self._articulation(
            "drawer", cabinet, "drawer_handle", drawer, "prismatic", [-self.TRAVEL, 0.0], sapien.Pose(), 0.3)
        self.joint.set_drive_properties(0.0, 2.0)
        self.target_entity = self.drawer_link.entity
        self._handle_offset = np.array([bar_x, 0.0, self.HANDLE_Z])

    def reset(self, rng: np.random.Generator) -> None:
        self._lay_out(_region_xy(rng))

    def _lay_out(self, xy: np.ndarray) -> None:
        # Cabinet centre placed so the handle bar's centre lands at xy.
        self.art.set_root_pose(sapien.Pose([xy[0] - self._handle_offset[0], xy[1], 0.0]))
        self.art.set_qpos(np.zeros(1))
        self.art.set_qvel(np.zeros(1))
        self.start = np.array([xy[0], xy[1], self.HANDLE_Z])

    def locate(self, pose: np.ndarray) -> None:
        self._lay_out(np.asarray(pose, float)[:2, 3])

    def _handle_position(self) -> np.ndarray:
        m = pose_matrix(self.drawer_link.entity.pose)
        return m[:3, :3] @ self._handle_offset + m[:3, 3]

    def target_pose(self) -> np.ndarray:
        return down_pose(self._handle_position(), 0.0)

    def grasp_pose(self) -> np.ndarray:
        return down_pose(self._handle_position(), 0.0)

    def goal_position(self) -> np.ndarray:
        return self.start - np.array([self.OPEN_FOR_SUCCESS + 0.02, 0, 0])

    def set_target_pose(self, pose: np.ndarray) -> None:
        opening = float(np.clip(self.start[0] - pose[0, 3], 0.0, self.TRAVEL))
        self.art.set_qpos(np.array([-opening]))
        self.art.set_qvel(np.zeros(1))

    def progress(self) -> float:
        return float(-self.art.qpos[0])

    def success(self) -> bool:
        return self.progress() >= self.OPEN_FOR_SUCCESS


class LightSwitch(_JointFixture):
    """Grab the toggle's knob and flip it from one stable position to the other."""

    name = "light_switch"
    target_label = "switch_lever"
    PIVOT_Z, LEVER_LEN, STABLE = 0.03, 0.05, math.radians(25)

    def build(self) -> None:
        v, m = self.visual, self.materials

        def base(b):
            add_box(b, [0.04, 0.03, 0.01], (0.9, 0.9, 0.85), v, m.smooth, sapien.Pose([0, 0, 0.01]))
            for dy in (-0.018, 0.018):  # cheeks that carry the pivot
                add_box(b, [0.008, 0.004, 0.012], (0.9, 0.9, 0.85), v, m.smooth, sapien.Pose([0, dy, 0.03]))

        def lever(b):
            add_box(b, [0.006, 0.01, self.LEVER_LEN / 2], (0.25, 0.25, 0.25), v, m.grip,
                    sapien.Pose([0, 0, self.LEVER_LEN / 2]))

        # Revolute joint about world y: SAPIEN revolute joints turn about the joint frame's x axis.
        self.art, self.lever_link, self.joint = self._articulation(
            "switch", base, "switch_lever", lever, "revolute", [-0.7, 0.7],
            sapien.Pose([0, 0, self.PIVOT_Z], [0.7071068, 0, 0, 0.7071068]), 0.02)
        # Two stable positions: a spring toward whichever side the lever is on (the detent).
        self.joint.set_drive_properties(0.8, 0.02, 5.0)
        self.target_entity = self.lever_link.entity

    def reset(self, rng: np.random.Generator) -> None:
        self._lay_out(_region_xy(rng))

    def _lay_out(self, xy: np.ndarray) -> None:
        self.art.set_root_pose(sapien.Pose([xy[0], xy[1], 0.0]))
        self.start_sign = -1.0  # off: tilted toward the robot
        self.art.set_qpos(np.array([self.start_sign * self.STABLE]))
        self.art.set_qvel(np.zeros(1))
        self.pivot = np.array([xy[0], xy[1], self.PIVOT_Z])

    def locate(self, pose: np.ndarray) -> None:
        # The knob seen at the off position: the pivot is the lever's length back along its tilt.
        knob_from_pivot = self.knob(-self.STABLE) - self.pivot
        self._lay_out(np.asarray(pose, float)[:2, 3] - knob_from_pivot[:2])

    def tilt(self) -> float:
        """Lever angle about world y, positive toward +x (the joint's own coordinate)."""
        return float(self.art.qpos[0])

    def pre_step(self) -> None:
        side = 1.0 if self.tilt() >= 0 else -1.0
        self.joint.set_drive_target(side * self.STABLE)

    def knob(self, tilt: float) -> np.ndarray:
        r = self.LEVER_LEN - 0.008
        return self.pivot + np.array([r * math.sin(tilt), 0.0, r * math.cos(tilt)])

    def target_pose(self) -> np.ndarray:
        return down_pose(self.knob(self.tilt()), 0.0)

    def grasp_pose(self) -> np.ndarray:
        return self.target_pose()

    def goal_position(self) -> np.ndarray:
        return self.knob(-self.start_sign * self.STABLE)

    def progress(self) -> float:
        return self.tilt()

    def set_target_pose(self, pose: np.ndarray) -> None:
        d = np.asarray(pose, float)[:3, 3] - self.pivot
        self.art.set_qpos(np.array([float(np.clip(math.atan2(d[0], d[2]), -0.7, 0.7))]))
        self.art.set_qvel(np.zeros(1))

    def success(self) -> bool:
        return self.tilt() * -self.start_sign > math.radians(15)


class ButtonPress(_JointFixture):
    """Touch the button and press it down by 8 mm against its spring."""

    name = "button_press"
    grasp = False
    target_label = "button"
    TOP_Z, TRAVEL, PRESS_FOR_SUCCESS, CAP_RADIUS = 0.05, 0.012, 0.008, 0.012

    def build(self) -> None:
        v, m = self.visual, self.materials

        def housing(b):
            add_box(b, [0.03, 0.03, 0.02], (0.3, 0.3, 0.35), v, m.smooth, sapien.Pose([0, 0, 0.02]))

        def button(b):
            add_cylinder(b, self.CAP_RADIUS, 0.005, (0.85, 0.1, 0.1), v, m.grip,
                         sapien.Pose([0, 0, self.TOP_Z - 0.005], [0.7071068, 0, 0.7071068, 0]))

        # Prismatic joint along world z, expressed as the joint frame's x axis.
        self.art, self.button_link, self.joint = self._articulation(
            "button", housing, "button", button, "prismatic", [-self.TRAVEL, 0.0],
            sapien.Pose([0, 0, 0], [0.7071068, 0, -0.7071068, 0]), 0.01)
        self.joint.set_drive_properties(300.0, 3.0, 20.0)  # the spring
        self.joint.set_drive_target(0.0)
        self.target_entity = self.button_link.entity

    def reset(self, rng: np.random.Generator) -> None:
        self._lay_out(_region_xy(rng))

    def _lay_out(self, xy: np.ndarray) -> None:
        self.art.set_root_pose(sapien.Pose([xy[0], xy[1], 0.0]))
        self.art.set_qpos(np.zeros(1))
        self.art.set_qvel(np.zeros(1))
        self.top = np.array([xy[0], xy[1], self.TOP_Z])

    def locate(self, pose: np.ndarray) -> None:
        self._lay_out(np.asarray(pose, float)[:2, 3])

    def depression(self) -> float:
        return -float(self.art.qpos[0])

    def target_pose(self) -> np.ndarray:
        return down_pose(self.top - np.array([0, 0, self.depression()]), 0.0)

    def grasp_pose(self) -> np.ndarray:
        return down_pose(self.top + np.array([0, 0, FINGERTIP_BELOW_TCP]), 0.0)

    def goal_position(self) -> np.ndarray:
        return self.top + np.array([0, 0, FINGERTIP_BELOW_TCP - self.TRAVEL - 0.002])

    def progress(self) -> float:
        return self.depression()

    def touched_pose(self, tcp: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        """The button's top is no higher than the fingertips while they are over its cap."""
        fingertip = np.asarray(tcp, float)[:3, 3] - np.array([0.0, 0.0, FINGERTIP_BELOW_TCP])
        if np.linalg.norm(fingertip[:2] - self.top[:2]) > self.CAP_RADIUS or fingertip[2] >= target[2, 3]:
            return None
        pressed = np.array(target, float)
        pressed[2, 3] = max(fingertip[2], self.TOP_Z - self.TRAVEL)
        return pressed

    def set_target_pose(self, pose: np.ndarray) -> None:
        depression = float(np.clip(self.TOP_Z - pose[2, 3], 0.0, self.TRAVEL))
        self.art.set_qpos(np.array([-depression]))
        self.art.set_qvel(np.zeros(1))

    def success(self) -> bool:
        return self.depression() >= self.PRESS_FOR_SUCCESS


class CubePush(TaskFixture):
    """Touch the cube from behind and push it 12 cm toward the robot into the goal zone."""

    name = "cube_push"
    grasp = False
    target_label = "push_cube"
    HALF, PUSH = 0.02, 0.12
    PAST = 0.01  # m beyond the goal (toward the robot) from which the cube is pushed back

    def build(self) -> None:
        self.cube = self._dynamic("push_cube", lambda b: add_box(b, [self.HALF] * 3, (0.15, 0.35, 0.85), self.visual,
                                                                  self.materials.table), 0.08)
        self.target_entity = self.cube
        self.goal_marker = self._marker("goal_zone", [0.03, 0.03, 0.0005], (0.95, 0.85, 0.2))

    def reset(self, rng: np.random.Generator) -> None:
        self._lay_out(_region_xy(rng))

    def _lay_out(self, xy: np.ndarray) -> None:
        self.cube.set_pose(sapien.Pose([xy[0], xy[1], self.HALF]))
        self._settle(self.cube)
        self.goal = np.array([xy[0] - self.PUSH, xy[1], self.HALF])
        self._place_marker(self.goal_marker, self.goal)

    def locate(self, pose: np.ndarray) -> None:
        super().locate(pose)  # the cube as seen (its yaw too); the goal is the push's length toward the robot
        p = np.asarray(pose, float)[:3, 3]
        self.goal = np.array([p[0] - self.PUSH, p[1], self.HALF])
        self._place_marker(self.goal_marker, self.goal)

    def side(self) -> float:
        """Which face the fingers push: +1 the far one, toward the robot (-x), the push the task asks for;
        -1 the near one, back out, once the cube has gone more than PAST beyond the goal (slid on, or
        dragged there by the avoiding arm)."""
        return -1.0 if self.target_pose()[0, 3] < self.goal[0] - self.PAST else 1.0

    # A cube the avoiding arm turned or knocked off its line: pushed from its far face along x, the fingers came down
    # on a corner (PhysX shot the cube 10 cm off) or slid past its side, which made most of cube_push's twin failures.
    # Beyond these dead bands (so that an undisturbed push is as it always was, to the bit) the push point stands
    # behind the cube on the line from it to the goal, clear of its footprint along that line by YAW_MARGIN more (the
    # fingers come down on a diagonal from a via point up to 1 cm off).
    ASIDE = 0.005  # m off the goal's line from which the cube is pushed along cube → goal instead of along x
    YAW_REACH = 0.001  # m the footprint must reach past HALF along the push before the stand-off grows
    YAW_MARGIN = 0.005

    @staticmethod
    def push_point(centre: np.ndarray, side: np.ndarray | float = 1.0, heading: np.ndarray | None = None,
                   yaw: float = 0.0) -> np.ndarray:
        """The TCP's place to push a cube at ``centre`` from its far face (``side`` +1) or its near face
        (-1); batched over (..., 3) centres and sides (the kinematic training cell's). Closed fingers are
        2 cm thick along x; they touch the pushed face at mid-height. With ``heading`` (a unit vector in the
        table's plane) the push goes that way instead of along ∓x, from behind a cube turned by ``yaw``
        about z, whose footprint reaches HALF·(|cos| + |sin|) of the angle between them along it."""
        lift = np.array([0.0, 0.0, FINGERTIP_BELOW_TCP + 0.008 - CubePush.HALF])
        if heading is None:
            behind = np.asarray(side, float)[..., None] * np.array([CubePush.HALF + 0.01 + 0.002, 0.0, 0.0])
            return centre + behind + lift
        reach = CubePush._reach(yaw - np.arctan2(heading[1], heading[0]))
        half = reach + CubePush.YAW_MARGIN if reach - CubePush.HALF > CubePush.YAW_REACH else CubePush.HALF
        return centre - (half + 0.01 + 0.002) * np.append(heading, 0.0) + lift

    @staticmethod
    def _reach(turn) -> float:
        """How far a cube turned by ``turn`` (radians about z) from the push's way reaches along it from its centre."""
        return CubePush.HALF * (abs(np.cos(turn)) + abs(np.sin(turn)))

    def _push_way(self) -> tuple[np.ndarray | None, float]:
        """The push's way where the cube is off the goal's line or turned (a unit vector; None: along ∓x), and the
        cube's yaw (radians)."""
        pose = self.target_pose()
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        to_goal = self.goal[:2] - pose[:2, 3]
        length = float(np.linalg.norm(to_goal))
        turned = self._reach(yaw) - self.HALF > self.YAW_REACH
        if length < 1e-6 or (abs(to_goal[1]) <= self.ASIDE and not turned):
            return None, yaw
        if abs(to_goal[1]) <= self.ASIDE:  # on the line, only turned: along ∓x as before, clear of the corner
            return np.array([-self.side(), 0.0]), yaw
        return to_goal / length, yaw

    def grasp_pose(self) -> np.ndarray:
        return down_pose(self.push_point(self.target_pose()[:3, 3], self.side(), *self._push_way()), 0.0)

    def goal_position(self) -> np.ndarray:
        return self.push_point(self.goal, self.side(), *self._push_way())

    def progress(self) -> float:
        return float(np.linalg.norm(self.target_pose()[:2, 3] - self.goal[:2]))

    def success(self) -> bool:
        return self.progress() < 0.02


TASKS: dict[str, type[TaskFixture]] = {
    cls.name: cls for cls in (PickPlace, DrawerOpen, LightSwitch, ButtonPress, CubePush)
}


def make_task(name: str, scene: sapien.Scene, materials: Materials, visual: bool) -> TaskFixture:
    if name not in TASKS:
        raise UnknownNameError("task", name, TASK_NAMES)
    return TASKS[name](scene, materials, visual)
