"""The SAPIEN cell: the JAKA Zu3 with its gripper, the table, one task fixture, the moving obstacle and
the RGB-D camera, stepped at the physics rate under 20 Hz joint-target commands.

A ``Cell`` is a stateful object over a pure recipe: everything it does is a function of its config,
the seed given to ``reset`` and the ordered commands given to ``step``. Physics-only cells need no
Vulkan device; rendering ones go through lavapipe on the CPU when there is no GPU.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sapien

from planning import zu3
from planning.spline import interpolate_step
from twin import distance
from twin.build import Materials, add_box, hull_boxes, matrix_pose, pose_matrix
from twin.obstacle import ObstacleMotion, obstacle_half_extents, sample_motion
from twin.robot import FINGER_JOINTS, part_boxes, robot_urdf
from planning.stages import Stage, next_stage
from twin.tasks import TaskFixture, make_task
from twincell.errors import ConfigError, RenderingUnavailable, check_keys
from twincell.spec import CellSpec

__all__ = ["CellConfig", "CellState", "Cell", "Frame", "CAMERA_EYE", "CAMERA_TARGET", "camera_pose",
           "ensure_vulkan_icd"]

CAMERA_EYE = (0.80, -0.50, 0.50)
# The camera's shaders: SAPIEN's forward "minimal" pipeline with float positions and the segmentation as
# its own target, so that colour, position and segmentation are what the deferred default gives (the
# same pixels but at about 1 in 10,000 silhouette pixels, measured) in half the time on lavapipe.
CAMERA_SHADERS = Path(__file__).resolve().parent / "shaders" / "fast"
CAMERA_TARGET = (0.30, 0.02, 0.14)
LAVAPIPE_ICD = "/usr/share/vulkan/icd.d/lvp_icd.json"
ARRIVE_DISTANCE = 0.003  # P_Arrive: D_gt < 3 mm (paper §3.4.3)
HOLD_MIN_WIDTH = 0.005  # a gripper closed wider than this holds something (closed on nothing it reaches 0)
_DISTAL_LINKS = ("link_5", "link_6", "gripper_base", "finger_left", "finger_right")


def ensure_vulkan_icd() -> None:
    """Point Vulkan at lavapipe when no GPU is present and the user has not chosen a driver."""
    if "VK_ICD_FILENAMES" not in os.environ and not os.path.exists("/dev/nvidia0") and os.path.exists(LAVAPIPE_ICD):
        os.environ["VK_ICD_FILENAMES"] = LAVAPIPE_ICD


@dataclass(frozen=True)
class CellConfig:
    """What a cell is made of. Defaults are the paper's cell: 1D plate, 6 and 9 key vertices, 20 Hz control.
    ``robot_vertices`` None: the motion's (``twin.distance.ROBOT_VERTICES``)."""

    task: str = "pick_place"
    obstacle: str | None = "plate"  # None: no obstacle in the cell
    motion: str = "1d"
    physics_hz: int = 240
    control_hz: int = zu3.CONTROL_HZ
    robot_vertices: int | None = None
    obstacle_vertices: int = 9
    distance_noise: float = 0.0  # D_n: standard deviation of the Gaussian noise on D_ro, metres
    exact_distance: bool = True  # also compute the exact box-box distance (about 0.7 ms a step)
    render: bool = False
    width: int = 640
    height: int = 480

    def __post_init__(self) -> None:
        # The names and D_n are checked where they are defined: ``CellSpec``.
        CellSpec(task=self.task, obstacle=self.obstacle, motion=self.motion, distance_noise=self.distance_noise)
        if self.control_hz <= 0 or self.physics_hz % self.control_hz:
            raise ConfigError(f"physics_hz ({self.physics_hz}) must be a positive multiple of control_hz ({self.control_hz})")
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        object.__setattr__(self, "robot_vertices", distance.robot_vertices(self.motion, self.robot_vertices))
        distance.robot_key_points(self.robot_vertices)
        distance.obstacle_key_vertices(np.eye(4), np.ones(3), self.obstacle_vertices)

    @classmethod
    def of(cls, spec, **options) -> "CellConfig":
        """The cell a ``twincell.spec.CellSpec`` describes, with the twin's own ``options`` (render, ...)."""
        return cls(task=spec.task, obstacle=spec.obstacle, motion=spec.motion, distance_noise=spec.distance_noise,
                   **options)

    @classmethod
    def from_dict(cls, data: dict) -> "CellConfig":
        """Strict: an unknown key is an error, not ignored."""
        check_keys(cls, data, "cell")
        return cls(**data)

    @property
    def substeps(self) -> int:
        return self.physics_hz // self.control_hz


@dataclass(frozen=True)
class CellState:
    """Everything observable about the cell after a control step (poses are 4x4, world frame)."""

    step: int
    time: float
    qpos: np.ndarray
    gripper_width: float
    tcp_pose: np.ndarray
    target_pose: np.ndarray
    grasp_pose: np.ndarray
    goal_position: np.ndarray
    obstacle_pose: np.ndarray | None
    d_ro: float
    d_ro_exact: float | None  # None when the config turns the exact distance off
    d_gt: float
    d_gp: float
    stage: int
    arrived: bool
    manipulated: bool
    success: bool
    collided: bool
    progress: float


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: colour uint8 (H,W,3), depth float32 metres (0 = no return), segmentation int32
    per-actor ids with ``labels`` naming them, intrinsics K (3x3), camera pose (4x4, OpenCV axes)."""

    color: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    labels: dict[int, str]
    intrinsics: np.ndarray
    camera_pose: np.ndarray
    time: float


# OpenCV camera axes (x right, y down, z forward) from SAPIEN's (x forward, y left, z up).
_CV_FROM_SAPIEN = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)


def camera_pose() -> np.ndarray:
    """World-from-camera (OpenCV axes) of the cell's fixed camera mount: what ``render`` reports, bit for
    bit, without a renderer (replay re-simulates the plant physics-only)."""
    return _camera_pose().copy()


@functools.cache
def _camera_pose() -> np.ndarray:  # the mount is fixed: computed once (a plant re-run asks each camera tick)
    return pose_matrix(_look_at(CAMERA_EYE, CAMERA_TARGET)) @ np.linalg.inv(_CV_FROM_SAPIEN)


def _look_at(eye, target) -> sapien.Pose:
    """SAPIEN camera pose (x forward, y left, z up) at eye looking at target."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = (target - eye) / np.linalg.norm(target - eye)
    left = np.cross([0.0, 0.0, 1.0], fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    m = np.eye(4)
    m[:3, :3] = np.stack([fwd, left, up], axis=1)
    m[:3, 3] = eye
    return matrix_pose(m)


class Cell:
    """The twin of one JAKA Zu3 cell. ``reset(seed)`` then ``step(q_target, gripper_open)`` at 20 Hz."""

    def __init__(self, config: CellConfig | None = None) -> None:
        self.config = config or CellConfig()
        self._key_points = distance.robot_key_points(self.config.robot_vertices)
        self._distal = [(name, *part_boxes(name)) for name in _DISTAL_LINKS]
        self._rng = np.random.default_rng(0)
        self.motion: ObstacleMotion | None = None
        self.seed: int | None = None
        self._build()

    def _build(self) -> None:
        """Build the scene from the config. ``reset`` builds it anew after the first episode: PhysX
        keeps solver and contact caches across teleports, and an episode must depend on its seed alone."""
        c = self.config
        self.scene = self._make_scene(c.render)
        self.scene.set_timestep(1.0 / c.physics_hz)
        self.materials = Materials()
        self._build_table(c.render)
        self.robot = self._build_robot(c.render)
        self.task: TaskFixture = make_task(c.task, self.scene, self.materials, c.render)
        self.obstacle = self._build_obstacle(c.obstacle, c.render) if c.obstacle else None
        self._obstacle_body = (self.obstacle.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
                               if self.obstacle is not None else None)
        self.obstacle_half = obstacle_half_extents(c.obstacle) if c.obstacle else None
        self.camera = self._build_camera() if c.render else None
        self._links = {link.name: link for link in self.robot.links}
        self._robot_ids = {link.entity.per_scene_id for link in self.robot.links}
        self._finger_ids = {self._links[n].entity.per_scene_id: n for n in ("finger_left", "finger_right")}
        self._pristine = True

    # -- construction ---------------------------------------------------------------------------
    @staticmethod
    def _make_scene(render: bool) -> sapien.Scene:
        if not render:
            return sapien.Scene([sapien.physx.PhysxCpuSystem()])
        ensure_vulkan_icd()
        try:
            systems = [sapien.physx.PhysxCpuSystem(), sapien.render.RenderSystem()]
        except RuntimeError as exc:
            raise RenderingUnavailable(
                f"cannot render: SAPIEN found no Vulkan device ({exc}). Install lavapipe (Mesa >= 24.3, e.g. "
                "`apt-get install -t bookworm-backports mesa-vulkan-drivers`, done by scripts/setup.sh) and set "
                f"VK_ICD_FILENAMES={LAVAPIPE_ICD}, or use a physics-only cell (render=False)"
            ) from exc
        scene = sapien.Scene(systems)
        scene.set_ambient_light([0.35, 0.35, 0.35])
        scene.add_directional_light([0.2, 0.4, -1.0], [0.9, 0.9, 0.85], shadow=False)
        scene.add_point_light([0.5, -0.3, 1.0], [0.6, 0.6, 0.6])
        return scene

    def _build_table(self, render: bool) -> None:
        b = self.scene.create_actor_builder()
        b.add_plane_collision(sapien.Pose(q=[0.7071068, 0, -0.7071068, 0]), material=self.materials.table)
        if render:
            add_box(b, [0.6, 0.7, 0.01], (0.62, 0.62, 0.60), True, pose=sapien.Pose([0.25, 0, -0.01]), collision=False)
        self.table = b.build_static(name="table")

    def _build_robot(self, render: bool) -> sapien.physx.PhysxArticulation:
        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        loader.set_material(1.5, 1.2, 0.0)  # the fingers and links grip like the objects
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "jaka_zu3.urdf"
            path.write_text(robot_urdf(visual=render))
            builders, _, _ = loader.parse(str(path))
        builder = builders[0]
        for link_builder in builder.link_builders:
            # Robot links never collide with each other (group bit 0 in the ignore mask).
            link_builder.collision_groups = [1, 1, 1 << 0, 0]
            hull_boxes(link_builder.collision_records)  # never box against box (twin.build.BOX_MESH)
        robot = builder.build()
        robot.set_name("jaka_zu3")
        for link in robot.links:
            link.disable_gravity = True  # a position-controlled industrial arm compensates gravity itself
        for joint in robot.active_joints:
            if joint.name in FINGER_JOINTS:
                joint.set_drive_properties(2000.0, 60.0, 25.0)  # 25 N grip per finger
            else:
                joint.set_drive_properties(2.0e5, 4.0e3, 1.0e4)
        return robot

    def _build_obstacle(self, shape: str, render: bool) -> sapien.Entity:
        b = self.scene.create_actor_builder()
        add_box(b, obstacle_half_extents(shape), (0.95, 0.95, 0.95), render, self.materials.smooth, hull=True)
        return b.build_kinematic(name="obstacle")

    def _build_camera(self):
        c = self.config
        # D435i colour field of view: about 69° x 42°; keep its vertical one at the image's aspect.
        cam = sapien.render.RenderCameraComponent(c.width, c.height, str(CAMERA_SHADERS))
        cam.set_fovy(math.radians(42.5), compute_x=True)
        cam.near, cam.far = 0.1, 3.0
        mount = sapien.Entity()
        mount.add_component(cam)
        mount.name = cam.name = "camera"
        self.scene.add_entity(mount)
        mount.set_pose(_look_at(CAMERA_EYE, CAMERA_TARGET))
        return cam

    # -- episode --------------------------------------------------------------------------------
    def reset(self, seed: int) -> CellState:
        """Place the task and obstacle from the seed and put the arm at home with the gripper open."""
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        if not self._pristine:
            self._build()
        self._pristine = False
        self.seed = int(seed)
        rng = np.random.default_rng(seed)
        self.task.reset(rng)
        self.motion = None if self.obstacle is None else sample_motion(self.config.motion, rng, self.config.obstacle)
        self._rng = np.random.default_rng(rng.integers(2**63))  # D_n noise stream
        q = np.concatenate([zu3.HOME_Q, [zu3.FINGER_TRAVEL, zu3.FINGER_TRAVEL]])
        self.robot.set_qpos(q)
        self.robot.set_qvel(np.zeros_like(q))
        self._set_targets(q)
        self._q_target = zu3.HOME_Q.copy()
        self._v_target = np.zeros(6)
        self._gripper_open = True
        self._step = 0
        self._substep = 0
        self._stage = Stage.APPROACHING
        self._collided = False
        if self.obstacle is not None:
            self.obstacle.set_pose(sapien.Pose(self.motion.position(0.0)))
        self._state = self._observe()
        return self._state

    def enter_world(self, target_pose: np.ndarray | None, motion=None, arm: np.ndarray | None = None) -> CellState:
        """After ``reset``: make the episode a logged one's. The task's fixture is laid out around the target's
        logged start (``locate``), the obstacle follows ``motion`` (a ``LoggedPath``, or any object with
        ``position(t)``), the arm starts at the logged joints with the gripper open. None keeps the seed's."""
        if self.seed is None:
            raise ConfigError("call reset(seed) before enter_world()")
        if target_pose is not None:
            self.locate(target_pose)
        if motion is not None and self.obstacle is not None:
            self.motion = motion
            self.obstacle.set_pose(sapien.Pose(self.motion.position(0.0)))
        if arm is not None:
            q6 = np.asarray(arm, float)
            if q6.shape != (6,) or not np.all(np.isfinite(q6)):
                raise ConfigError(f"the arm's start needs 6 finite joint angles, got {arm!r}")
            q = np.concatenate([np.clip(q6, zu3.LOWER, zu3.UPPER), [zu3.FINGER_TRAVEL, zu3.FINGER_TRAVEL]])
            self.robot.set_qpos(q)
            self.robot.set_qvel(np.zeros_like(q))
            self._set_targets(q)
            self._q_target = q[:6].copy()
        self._state = self._observe()
        return self._state

    def _set_targets(self, q: np.ndarray) -> None:
        for joint, target in zip(self.robot.active_joints, q):
            joint.set_drive_target(float(target))

    @property
    def time(self) -> float:
        return self._substep / self.config.physics_hz

    def step(self, q_target: np.ndarray, gripper_open: bool) -> CellState:
        """Execute one control period: a cubic spline from the last target to ``q_target`` over the
        physics substeps, the obstacle moving along its rail, the gripper driven open or closed."""
        if self.seed is None:
            raise ConfigError("call reset(seed) before step()")
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (6,) or not np.all(np.isfinite(q_target)):
            raise ConfigError(f"q_target must be 6 finite joint angles, got {q_target!r}")
        q_target = np.clip(q_target, zu3.LOWER, zu3.UPPER)
        n, dt = self.config.substeps, 1.0 / self.config.control_hz
        v_end = (q_target - self._q_target) / dt
        path = interpolate_step(self._q_target, self._v_target, q_target, n, dt, v_end=v_end).q
        finger = zu3.FINGER_TRAVEL if gripper_open else 0.0
        # The substeps' targets and obstacle positions in one call each (the values n calls would give, element
        # for element): per substep only what must happen between physics steps is left in Python.
        targets = np.concatenate([path, np.full((n, 2), finger)], axis=1).tolist()
        joints, physx = self.robot.active_joints, self.scene.physx_system
        if self.obstacle is not None:
            positions = self.motion.position((self._substep + 1 + np.arange(n)) / self.config.physics_hz)
        for k in range(n):
            for joint, target in zip(joints, targets[k]):
                joint.set_drive_target(target)
            self._substep += 1
            if self.obstacle is not None:
                self._obstacle_body.set_kinematic_target(sapien.Pose(positions[k]))
            self.task.pre_step()
            physx.step()
            if self.obstacle is not None and not self._collided:
                self._collided = self._robot_touches_obstacle()
        self._q_target, self._v_target, self._gripper_open = q_target, v_end, bool(gripper_open)
        self._step += 1
        self._state = self._observe()
        return self._state

    def locate(self, target_pose: np.ndarray) -> None:
        """Lay the task's fixture out around its target's first sighting (``TaskFixture.locate``): a twin of
        a real cell, whose world has no seed to lay it out from. Call it after ``reset``, before ``sync``."""
        if self.seed is None:
            raise ConfigError("call reset(seed) before locate()")
        pose = np.asarray(target_pose, float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ConfigError(f"locate needs a finite 4x4 target pose, got {target_pose!r}")
        self.task.locate(pose)

    def sync(self, qpos: np.ndarray, gripper_width: float, gripper_open: bool, obstacle_pose: np.ndarray | None,
             target_pose: np.ndarray | None) -> CellState:
        """Make this cell a digital twin of another one for a moment: put the arm at the measured joints
        and gripper width, and the obstacle and the target where they were seen (None: where they were
        last), then observe D_ro, D_gt, D_gp and the stage as ``step`` does. One physics step with the
        drives on their measured targets refreshes the contacts the touch check reads; nothing is
        simulated forward, and collisions are the plant's to judge, not the twin's.

        A grab is judged as a gripper reports it, not from contacts (a perceived pose a millimetre off
        leaves one finger short of the part): closed on something (a width of more than
        ``HOLD_MIN_WIDTH``) with the target between the fingers (D_gt < 2 cm)."""
        if self.seed is None:
            raise ConfigError("call reset(seed) before sync()")
        q = np.asarray(qpos, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)) or not math.isfinite(gripper_width):
            raise ConfigError(f"sync needs 6 finite joint angles and a finite gripper width, got {qpos!r}, {gripper_width!r}")
        finger = float(np.clip(gripper_width / 2.0, 0.0, zu3.FINGER_TRAVEL))
        full = np.concatenate([q, [finger, finger]])
        self.robot.set_qpos(full)
        self.robot.set_qvel(np.zeros_like(full))
        self._set_targets(full)
        self._q_target, self._v_target = q.copy(), np.zeros(6)
        self._gripper_open = bool(gripper_open)
        if obstacle_pose is not None and self.obstacle is not None:
            self._obstacle_body.set_kinematic_target(matrix_pose(np.asarray(obstacle_pose, float)))
            self.obstacle.set_pose(matrix_pose(np.asarray(obstacle_pose, float)))
        if target_pose is not None:
            self.task.set_target_pose(np.asarray(target_pose, float))
        self.scene.step()
        self.robot.set_qpos(full)  # undo the physics step's drift: the twin shows what was measured
        if target_pose is not None:
            self.task.set_target_pose(np.asarray(target_pose, float))
        self._step += 1
        grabbed = None
        if self.task.grasp:
            tcp = self.link_poses()["gripper_base"]
            d_gt = float(np.linalg.norm(tcp[:3, 3] + tcp[:3, 2] * zu3.TCP_OFFSET - self.task.grasp_pose()[:3, 3]))
            grabbed = not self._gripper_open and gripper_width > HOLD_MIN_WIDTH and d_gt < 0.02
        self._state = self._observe(grabbed)
        return self._state

    # -- contacts and distances ----------------------------------------------------------------
    def _robot_touches_obstacle(self) -> bool:
        oid, robot = self.obstacle.per_scene_id, self._robot_ids
        for contact in self.scene.physx_system.get_contacts():
            first, second = contact.bodies
            a, b = first.entity.per_scene_id, second.entity.per_scene_id
            other = b if a == oid else a if b == oid else None
            if other in robot and any(p.separation <= 0.0 for p in contact.points):
                return True
        return False

    def _fingers_touching(self, entity: sapien.Entity) -> set[str]:
        tid = entity.per_scene_id
        touching = set()
        for contact in self.scene.get_contacts():
            a, b = contact.bodies[0].entity.per_scene_id, contact.bodies[1].entity.per_scene_id
            other = b if a == tid else a if b == tid else None
            if other in self._finger_ids and any(p.separation <= 1e-3 for p in contact.points):
                touching.add(self._finger_ids[other])
        return touching

    def link_poses(self) -> dict[str, np.ndarray]:
        return {name: pose_matrix(link.entity.pose) for name, link in self._links.items()}

    def robot_key_vertices(self, poses: dict[str, np.ndarray] | None = None) -> np.ndarray:
        poses = poses or self.link_poses()
        return np.array([poses[link][:3, :3] @ np.asarray(p) + poses[link][:3, 3] for link, p in self._key_points])

    def obstacle_key_vertices(self) -> np.ndarray:
        return distance.obstacle_key_vertices(pose_matrix(self.obstacle.pose), self.obstacle_half,
                                              self.config.obstacle_vertices)

    def exact_distance(self, poses: dict[str, np.ndarray] | None = None) -> float:
        """Distance between the collision boxes of the robot's distal links and the obstacle box."""
        poses = poses or self.link_poses()
        box_poses = np.concatenate([poses[name] @ local for name, local, _ in self._distal])
        halves = np.concatenate([half for _, _, half in self._distal])
        k = len(halves)
        obstacle = np.repeat(pose_matrix(self.obstacle.pose)[None], k, axis=0)
        return float(distance.box_box_distance(box_poses, halves, obstacle, np.repeat(self.obstacle_half[None], k, 0)).min())

    # -- state ----------------------------------------------------------------------------------
    def state(self) -> CellState:
        """The state after the last ``reset`` or ``step`` (observing has no side effects)."""
        if self.seed is None:
            raise ConfigError("call reset(seed) before state()")
        return self._state

    def _observe(self, grabbed: bool | None = None) -> CellState:
        """Read the simulator once per control step: D_ro with this step's noise draw, and the stage.
        ``grabbed``: the grab as a gripper reports it (``sync``), instead of the contacts."""
        poses = self.link_poses()
        qpos = np.asarray(self.robot.qpos, dtype=float)
        tcp = poses["gripper_base"].copy()
        tcp[:3, 3] += tcp[:3, 2] * zu3.TCP_OFFSET
        if self.obstacle is not None:
            d_true = distance.vertex_distance(self.robot_key_vertices(poses), self.obstacle_key_vertices())
            d_ro = max(0.0, d_true + float(self._rng.normal(0.0, self.config.distance_noise))) \
                if self.config.distance_noise > 0 else d_true
            d_exact = self.exact_distance(poses) if self.config.exact_distance else None
            obstacle_pose = pose_matrix(self.obstacle.pose)
        else:
            d_ro = d_exact = math.inf
            obstacle_pose = None
        grasp = self.task.grasp_pose()
        goal = self.task.goal_position()
        d_gt = float(np.linalg.norm(tcp[:3, 3] - grasp[:3, 3]))
        d_gp = float(np.linalg.norm(tcp[:3, 3] - goal))
        fingers = self._fingers_touching(self.task.target_entity)
        if self.task.grasp and grabbed is not None:
            manipulated = grabbed
        elif self.task.grasp:
            manipulated = len(fingers) == 2 and not self._gripper_open
        else:
            manipulated = len(fingers) >= 1
        arrived = d_gt < ARRIVE_DISTANCE
        success = self.task.success()
        self._stage = next_stage(self._stage, arrived, manipulated, d_gt, self.task.grasp)
        return CellState(
            step=self._step, time=self.time, qpos=qpos[:6], gripper_width=float(qpos[6] + qpos[7]),
            tcp_pose=tcp, target_pose=self.task.target_pose(), grasp_pose=grasp, goal_position=goal,
            obstacle_pose=obstacle_pose, d_ro=float(d_ro), d_ro_exact=d_exact, d_gt=d_gt, d_gp=d_gp,
            stage=self._stage, arrived=arrived, manipulated=manipulated, success=success,
            collided=self._collided, progress=self.task.progress(),
        )

    # -- rendering ------------------------------------------------------------------------------
    def render(self) -> Frame:
        """Colour, depth (metres), per-actor segmentation and intrinsics of the cell camera."""
        if self.camera is None:
            raise RenderingUnavailable("this cell was built physics-only; create it with CellConfig(render=True)")
        self.scene.update_render()
        self.camera.take_picture()
        rgba = self.camera.get_picture("Color")
        position = self.camera.get_picture("Position")
        seg = self.camera.get_picture("Segmentation")
        color = np.empty(rgba.shape[:2] + (3,), np.uint8)
        np.clip(rgba[..., :3] * np.float32(255.0) + np.float32(0.5), 0, 255, out=color, casting="unsafe")
        depth = np.where(position[..., 3] < 1.0, -position[..., 2], np.float32(0.0))
        labels = {e.per_scene_id: e.name for e in self.scene.entities if e.name}
        pose = pose_matrix(self.camera.entity.pose) @ np.linalg.inv(_CV_FROM_SAPIEN)
        return Frame(color=color, depth=depth, segmentation=seg[..., 1].astype(np.int32), labels=labels,
                     intrinsics=np.asarray(self.camera.get_intrinsic_matrix(), dtype=float),
                     camera_pose=pose, time=self.time)
