"""The JAKA Zu3 with its two-finger gripper as a URDF generated from the kinematic facts.

The joint origins and limits come from ``planning.zu3`` (the same numbers the numpy kinematics use);
the link bodies are primitives sized like the real arm. Each part is drawn as its true shape and
collides as its bounding box, so the exact robot-obstacle distance (``twin.distance``) is a box-box
distance that matches what PhysX sees.
"""

from __future__ import annotations

import functools

import math
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from planning import zu3
from planning.transforms import rpy_to_matrix

__all__ = ["Part", "LINK_PARTS", "FINGER_JOINTS", "ARM_LINKS", "MOVING_LINKS", "robot_urdf", "write_urdf",
           "part_boxes", "link_frames", "collision_boxes", "box_poses", "home_boxes"]

_H = math.pi / 2


@dataclass(frozen=True)
class Part:
    """A primitive in its link's frame. ``size`` is (x, y, z) full extents for a box, (radius, length)
    for a cylinder along its own z axis."""

    shape: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    size: tuple[float, ...]
    color: tuple[float, float, float] = (0.85, 0.86, 0.88)

    @property
    def box_size(self) -> tuple[float, float, float]:
        """Full extents of the collision box in the part's own frame."""
        if self.shape == "box":
            return tuple(self.size)  # type: ignore[return-value]
        r, length = self.size
        return (2 * r, 2 * r, length)


_GREY = (0.25, 0.27, 0.30)
_BLUE = (0.20, 0.35, 0.60)

# Link bodies in each joint's child frame (see planning/zu3.py for where the frames sit).
LINK_PARTS: dict[str, tuple[Part, ...]] = {
    "base_link": (Part("cylinder", (0, 0, 0.045), (0, 0, 0), (0.065, 0.09), _GREY),),
    "link_1": (Part("cylinder", (0, 0, -0.025), (0, 0, 0), (0.06, 0.12)),),
    "link_2": (
        Part("cylinder", (0, 0, 0), (0, 0, 0), (0.06, 0.13)),
        Part("cylinder", (0.124, 0, 0), (0, _H, 0), (0.045, 0.19)),
        Part("cylinder", (0.248, 0, 0), (0, 0, 0), (0.05, 0.11)),
    ),
    "link_3": (
        Part("cylinder", (0, 0, -0.07), (0, 0, 0), (0.045, 0.06)),
        Part("cylinder", (0.114, 0, -0.115), (0, _H, 0), (0.037, 0.17)),
    ),
    "link_4": (
        Part("cylinder", (0, 0, 0), (0, 0, 0), (0.04, 0.09)),
        Part("cylinder", (0, -0.06, 0), (_H, 0, 0), (0.035, 0.06)),
    ),
    "link_5": (
        Part("cylinder", (0, 0, 0), (0, 0, 0), (0.04, 0.09)),
        Part("cylinder", (0, 0.055, 0), (_H, 0, 0), (0.035, 0.05)),
    ),
    "link_6": (Part("cylinder", (0, 0, -0.02), (0, 0, 0), (0.035, 0.04), _GREY),),
    "gripper_base": (Part("box", (0, 0, 0.03), (0, 0, 0), (0.09, 0.05, 0.06), _BLUE),),
    # Fingers: inner face at x=0 of the finger frame, so the opening is the sum of the two joints.
    "finger_left": (Part("box", (0.005, 0, 0.025), (0, 0, 0), (0.01, 0.022, 0.05), _GREY),),
    "finger_right": (Part("box", (-0.005, 0, 0.025), (0, 0, 0), (0.01, 0.022, 0.05), _GREY),),
}

ARM_LINKS = ("link_1", "link_2", "link_3", "link_4", "link_5", "link_6")
MOVING_LINKS = (*ARM_LINKS, "gripper_base", "finger_left", "finger_right")  # all but the base
FINGER_JOINTS = ("finger_left_joint", "finger_right_joint")
FINGER_BASE_Z = 0.06  # where the fingers slide, along the flange z axis
_MASS = {"base_link": 4.0, "link_1": 2.0, "link_2": 2.5, "link_3": 1.4, "link_4": 0.6, "link_5": 0.6,
         "link_6": 0.3, "gripper_base": 0.4, "finger_left": 0.05, "finger_right": 0.05}


def _geometry_xml(part: Part, collision: bool) -> str:
    if collision or part.shape == "box":
        sx, sy, sz = part.box_size
        return f'<box size="{sx:.6g} {sy:.6g} {sz:.6g}"/>'
    r, length = part.size
    return f'<cylinder radius="{r:.6g}" length="{length:.6g}"/>'


def _origin_xml(xyz: tuple[float, ...], rpy: tuple[float, ...]) -> str:
    return '<origin xyz="{} {} {}" rpy="{} {} {}"/>'.format(*(f"{v:.9g}" for v in (*xyz, *rpy)))


def _link_xml(name: str, visual: bool) -> str:
    parts = LINK_PARTS[name]
    mass = _MASS[name]
    # Inertia of the first part's bounding box: adequate for a position-driven arm with gravity off.
    sx, sy, sz = parts[0].box_size
    ixx, iyy, izz = (mass / 12 * (sy**2 + sz**2), mass / 12 * (sx**2 + sz**2), mass / 12 * (sx**2 + sy**2))
    body = [f'<inertial>{_origin_xml(parts[0].xyz, (0, 0, 0))}<mass value="{mass}"/>'
            f'<inertia ixx="{ixx:.6g}" iyy="{iyy:.6g}" izz="{izz:.6g}" ixy="0" ixz="0" iyz="0"/></inertial>']
    for i, p in enumerate(parts):
        color = "{} {} {} 1".format(*p.color)
        if visual:
            body.append(f'<visual name="{name}_v{i}">{_origin_xml(p.xyz, p.rpy)}<geometry>{_geometry_xml(p, False)}'
                        f'</geometry><material name="{name}_m{i}"><color rgba="{color}"/></material></visual>')
        body.append(f'<collision name="{name}_c{i}">{_origin_xml(p.xyz, p.rpy)}<geometry>'
                    f'{_geometry_xml(p, True)}</geometry></collision>')
    return f"<link name={quoteattr(name)}>{''.join(body)}</link>"


def robot_urdf(visual: bool = True) -> str:
    """The Zu3 + gripper URDF, as text. Revolute joints 1-6, a fixed gripper mount, two prismatic fingers.
    ``visual=False`` leaves out the visual elements, for physics-only scenes that have no renderer."""
    links = ["base_link", *MOVING_LINKS]
    out = ['<?xml version="1.0"?>', '<robot name="jaka_zu3">']
    out += [_link_xml(n, visual) for n in links]
    parent = "base_link"
    for spec, child in zip(zu3.JOINTS, ARM_LINKS):
        out.append(
            f'<joint name="{spec.name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'{_origin_xml(spec.xyz, spec.rpy)}<axis xyz="0 0 1"/>'
            f'<limit lower="{spec.lower}" upper="{spec.upper}" effort="150" velocity="{spec.velocity}"/></joint>'
        )
        parent = child
    out.append('<joint name="gripper_mount" type="fixed"><parent link="link_6"/><child link="gripper_base"/>'
               f'{_origin_xml((0, 0, 0), (0, 0, 0))}</joint>')
    for joint, child, axis in zip(FINGER_JOINTS, ("finger_left", "finger_right"), ("1 0 0", "-1 0 0")):
        out.append(
            f'<joint name="{joint}" type="prismatic"><parent link="gripper_base"/><child link="{child}"/>'
            f'{_origin_xml((0, 0, FINGER_BASE_Z), (0, 0, 0))}<axis xyz="{axis}"/>'
            f'<limit lower="0" upper="{zu3.FINGER_TRAVEL}" effort="40" velocity="0.1"/></joint>'
        )
    out.append("</robot>")
    return "\n".join(out)


def write_urdf(path: str | Path) -> Path:
    """Write the generated URDF for viewers (rerun, Foxglove) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(robot_urdf())
    return path


@functools.lru_cache(maxsize=None)
def part_boxes(link: str) -> tuple[np.ndarray, np.ndarray]:
    """Collision boxes of a link in its own frame: (k, 4, 4) poses and (k, 3) half extents (constants,
    read-only: perception asks for them on every frame)."""
    parts = LINK_PARTS[link]
    poses = np.tile(np.eye(4), (len(parts), 1, 1))
    half = np.empty((len(parts), 3))
    for i, p in enumerate(parts):
        poses[i, :3, :3] = rpy_to_matrix(p.rpy)
        poses[i, :3, 3] = p.xyz
        half[i] = np.asarray(p.box_size) / 2
    poses.setflags(write=False)
    half.setflags(write=False)
    return poses, half


def link_frames(frames: np.ndarray, finger: np.ndarray) -> dict[str, np.ndarray]:
    """World frames of the moving links from ``planning.kinematics.fk_frames`` (N, 6, 4, 4), the fingers
    opened by ``finger`` (N,) metres each: what the collision boxes of ``part_boxes`` hang on."""
    gripper = frames[:, 5]
    out = {f"link_{k + 1}": frames[:, k] for k in range(6)}
    out["gripper_base"] = gripper
    for name, sign in (("finger_left", 1.0), ("finger_right", -1.0)):
        f = gripper.copy()
        f[:, :3, 3] += gripper[:, :3, :3] @ np.array([0, 0, FINGER_BASE_Z]) + \
            gripper[:, :3, 0] * (sign * finger)[:, None]
        out[name] = f
    return out


@functools.lru_cache(maxsize=None)
def collision_boxes() -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Every collision box of the moving links, in ``MOVING_LINKS`` order: its link's name, its pose in that link
    (k, 4, 4) and its half extents (k, 3) (read-only)."""
    names, poses, halves = [], [], []
    for name in MOVING_LINKS:
        local, half = part_boxes(name)
        names += [name] * len(local)
        poses.append(local)
        halves.append(half)
    poses, halves = np.concatenate(poses), np.concatenate(halves)
    poses.setflags(write=False)
    halves.setflags(write=False)
    return tuple(names), poses, halves


def box_poses(frames: np.ndarray, finger: np.ndarray) -> np.ndarray:
    """World poses (k, N, 4, 4) of the ``collision_boxes`` for N arms (``link_frames``' arguments)."""
    links = link_frames(frames, finger)
    names, local, _ = collision_boxes()
    return np.stack([links[name] @ local[b] for b, name in enumerate(names)])


@functools.lru_cache(maxsize=1)
def home_boxes() -> tuple[np.ndarray, np.ndarray]:
    """The arm's collision boxes at home (``zu3.HOME_Q``, gripper open) in the world frame: (k, 4, 4) poses and
    (k, 3) half extents (read-only), for checking that an episode's obstacle starts clear of the arm."""
    from planning.kinematics import fk_frames

    poses = box_poses(fk_frames(zu3.HOME_Q)[None], np.array([zu3.FINGER_TRAVEL]))[:, 0]
    poses.setflags(write=False)
    return poses, collision_boxes()[2]
