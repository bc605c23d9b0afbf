"""Object models for perception: the twin's primitive shapes (boxes, upright cylinders) with their colour
classes, how each object rests in the cell, and how its pose is reported (the twin's ground-truth
convention). Signed distance functions and surface samples of the models drive registration and scoring."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Part", "ObjectModel", "MODELS", "TARGET_LABELS", "OBSTACLE_LABELS", "FIXTURE_LABELS",
           "rot_z", "rot_y", "DOWN"]

DOWN = np.diag([1.0, -1.0, -1.0])  # twin's down_pose(yaw=0): tool z along -world z


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class Part:
    """A primitive in the object frame: a box (``size`` = half extents) or a cylinder along z (``size`` =
    (radius, half height, 0)); ``tilted`` parts turn about the frame's y axis by the model's joint angle."""

    shape: str
    size: tuple[float, float, float]
    center: tuple[float, float, float]
    color: str
    tilted: bool = False


@dataclass(frozen=True)
class ObjectModel:
    """One known object. Parameters are (x, y, z, yaw, joint); ``free`` names those the fit estimates,
    the others take ``defaults``. ``symmetry`` is the order of its yaw symmetry (0: any yaw)."""

    label: str
    parts: tuple[Part, ...]
    free: tuple[str, ...]
    defaults: tuple[float, float, float, float, float]
    symmetry: int
    kind: str  # "target", "obstacle" or "fixture"
    report: str = "frame"  # "frame": the object frame; "down": down-pose at the frame; "knob": lever knob
    knob_radius: float = 0.0
    joint_range: tuple[float, float] = (0.0, 0.0)
    z_range: tuple[float, float] = (-1.0, 2.0)  # where a free z may lie
    samples: np.ndarray = field(default=None, repr=False, compare=False)   # (S,3) surface points, object frame at joint 0
    normals: np.ndarray = field(default=None, repr=False, compare=False)
    sample_part: np.ndarray = field(default=None, repr=False, compare=False)

    @property
    def colors(self) -> frozenset[str]:
        return frozenset(p.color for p in self.parts)

    @property
    def free_index(self) -> list[int]:
        return [PARAMS.index(name) for name in self.free]

    def pose_matrix(self, theta: np.ndarray) -> np.ndarray:
        """World-from-object transform for parameters theta = (x, y, z, yaw, joint)."""
        m = np.eye(4)
        m[:3, :3] = rot_z(float(theta[3]))
        m[:3, 3] = theta[:3]
        return m

    def reported_pose(self, theta: np.ndarray) -> np.ndarray:
        """The pose in the twin's convention (what ``CellState.target_pose`` would say)."""
        m = self.pose_matrix(theta)
        if self.report == "down":
            m[:3, :3] = m[:3, :3] @ DOWN
        elif self.report == "knob":
            m[:3, 3] = m[:3, 3] + m[:3, :3] @ rot_y(float(theta[4])) @ np.array([0.0, 0.0, self.knob_radius])
            m[:3, :3] = m[:3, :3] @ DOWN
        return m


PARAMS = ("x", "y", "z", "yaw", "joint")


def _sample_part(part: Part, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on a part's surface, about ``spacing`` apart."""
    pts, nrm = [], []
    c = np.asarray(part.center)
    if part.shape == "box":
        h = np.asarray(part.size)
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            na = max(2, int(math.ceil(2 * h[a] / spacing)))
            nb = max(2, int(math.ceil(2 * h[b] / spacing)))
            ua = (np.arange(na) + 0.5) / na * 2 * h[a] - h[a]
            ub = (np.arange(nb) + 0.5) / nb * 2 * h[b] - h[b]
            ga, gb = np.meshgrid(ua, ub, indexing="ij")
            for sign in (-1.0, 1.0):
                p = np.zeros((ga.size, 3))
                p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), sign * h[axis]
                n = np.zeros_like(p)
                n[:, axis] = sign
                pts.append(p + c), nrm.append(n)
    else:
        r, hh = part.size[0], part.size[1]
        nt = max(8, int(math.ceil(2 * math.pi * r / spacing)))
        nz = max(2, int(math.ceil(2 * hh / spacing)))
        t = (np.arange(nt) + 0.5) / nt * 2 * math.pi
        zz = (np.arange(nz) + 0.5) / nz * 2 * hh - hh
        gt, gz = np.meshgrid(t, zz, indexing="ij")
        p = np.stack([r * np.cos(gt).ravel(), r * np.sin(gt).ravel(), gz.ravel()], 1)
        n = np.stack([np.cos(gt).ravel(), np.sin(gt).ravel(), np.zeros(gt.size)], 1)
        pts.append(p + c), nrm.append(n)
        # caps: a polar grid
        nr = max(1, int(math.ceil(r / spacing)))
        for sign in (-1.0, 1.0):
            cap = [np.zeros((1, 2))]
            for i in range(1, nr + 1):
                rr = r * i / (nr + 0.5)
                k = max(6, int(2 * math.pi * rr / spacing))
                a = np.arange(k) / k * 2 * math.pi
                cap.append(np.stack([rr * np.cos(a), rr * np.sin(a)], 1))
            cap = np.concatenate(cap)
            p = np.column_stack([cap, np.full(len(cap), sign * hh)])
            n = np.zeros_like(p)
            n[:, 2] = sign
            pts.append(p + c), nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def _with_samples(model: ObjectModel, spacing: float = 0.003, limit: int = 500) -> ObjectModel:
    pts, nrm, idx = [], [], []
    for i, part in enumerate(model.parts):
        p, n = _sample_part(part, spacing)
        pts.append(p), nrm.append(n), idx.append(np.full(len(p), i))
    pts, nrm, idx = np.concatenate(pts), np.concatenate(nrm), np.concatenate(idx)
    if len(pts) > limit:  # an even, deterministic thinning
        keep = np.random.default_rng(0).choice(len(pts), limit, replace=False)
        pts, nrm, idx = pts[keep], nrm[keep], idx[keep]
    object.__setattr__(model, "samples", pts)
    object.__setattr__(model, "normals", nrm)
    object.__setattr__(model, "sample_part", idx)
    return model


def _build_models() -> dict[str, ObjectModel]:
    from twin.obstacle import OBSTACLE_SHAPES  # the twin's shapes, one source of truth
    from twin.tasks import BICYL_HALF_HEIGHT, BICYL_OFFSET, BICYL_RADIUS, CUBE_HALF, CubePush, DrawerOpen, LightSwitch

    m: list[ObjectModel] = []
    c = CUBE_HALF
    m.append(ObjectModel("cube", (Part("box", (c, c, c), (0, 0, 0), "red"),), ("x", "y", "yaw"),
                         (0, 0, c, 0, 0), 4, "target"))
    r, hh, o = BICYL_RADIUS, BICYL_HALF_HEIGHT, BICYL_OFFSET
    m.append(ObjectModel("bicylinder", (Part("cyl", (r, hh, 0), (-o, 0, 0), "yellow"),
                                        Part("cyl", (r, hh, 0), (o, 0, 0), "yellow")),
                         ("x", "y", "yaw"), (0, 0, hh, 0, 0), 2, "target"))
    h = CubePush.HALF
    m.append(ObjectModel("push_cube", (Part("box", (h, h, h), (0, 0, 0), "blue"),), ("x", "y", "yaw"),
                         (0, 0, h, 0, 0), 4, "target"))
    # Button: the red cap, frame at its top centre; z is free (it is pressed down).
    m.append(ObjectModel("button", (Part("cyl", (0.012, 0.005, 0), (0, 0, -0.005), "red"),), ("x", "y", "z"),
                         (0, 0, 0.05, 0, 0), 0, "target", report="down", z_range=(0.034, 0.053)))
    # Drawer handle: the bar and its two posts, frame at the bar's centre.
    post_half = (DrawerOpen.STANDOFF - 0.0075) / 2
    post_x = (-0.11 - post_half) - (-0.11 - DrawerOpen.STANDOFF)
    m.append(ObjectModel("drawer_handle", (Part("box", (0.0075, 0.05, 0.0075), (0, 0, 0), "dark"),
                                           Part("box", (post_half, 0.006, 0.006), (post_x, -0.04, 0), "dark"),
                                           Part("box", (post_half, 0.006, 0.006), (post_x, 0.04, 0), "dark")),
                         ("x", "y", "yaw"), (0, 0, DrawerOpen.HANDLE_Z, 0, 0), 1, "target", report="down"))
    # Switch lever: a box turning about the pivot's y axis; the knob is reported.
    ll = LightSwitch.LEVER_LEN
    m.append(ObjectModel("switch_lever", (Part("box", (0.006, 0.01, ll / 2), (0, 0, ll / 2), "dark", tilted=True),),
                         ("x", "y", "yaw", "joint"), (0, 0, LightSwitch.PIVOT_Z, 0, 0), 2, "target",
                         report="knob", knob_radius=ll - 0.008, joint_range=(-0.75, 0.75)))
    # Fixtures (context): known, reported, not targets.
    m.append(ObjectModel("drawer_base", (Part("box", (0.10, 0.10, 0.04), (0, 0, 0.04), "brown"),
                                         Part("box", (0.005, 0.09, 0.03), (-0.105, 0, 0.04), "brown")),
                         ("x", "y", "yaw"), (0, 0, 0, 0, 0), 1, "fixture"))
    # The drawer's panel on its own: pulled out 2 cm or more, it is a mask apart from the cabinet's.
    m.append(ObjectModel("drawer_panel", (Part("box", (0.005, 0.09, 0.03), (0, 0, 0.04), "brown"),),
                         ("x", "y", "yaw"), (0, 0, 0, 0, 0), 2, "fixture"))
    m.append(ObjectModel("switch_base", (Part("box", (0.04, 0.03, 0.01), (0, 0, 0.01), "white"),
                                         Part("box", (0.008, 0.004, 0.012), (0, -0.018, 0.03), "white"),
                                         Part("box", (0.008, 0.004, 0.012), (0, 0.018, 0.03), "white")),
                         ("x", "y", "yaw"), (0, 0, 0, 0, 0), 2, "fixture"))
    m.append(ObjectModel("button_base", (Part("box", (0.03, 0.03, 0.02), (0, 0, 0.02), "dark"),),
                         ("x", "y", "yaw"), (0, 0, 0, 0, 0), 4, "fixture"))
    for name, (sx, sy, sz) in OBSTACLE_SHAPES.items():
        m.append(ObjectModel(name, (Part("box", (sx / 2, sy / 2, sz / 2), (0, 0, 0), "white"),),
                             ("x", "y", "z", "yaw"), (0, 0, 0.2, 0, 0), 4 if sx == sy else 2, "obstacle",
                             z_range=(0.05, 0.6)))
    return {model.label: _with_samples(model) for model in m}


MODELS: dict[str, ObjectModel] = _build_models()
TARGET_LABELS = tuple(k for k, v in MODELS.items() if v.kind == "target")
OBSTACLE_LABELS = tuple(k for k, v in MODELS.items() if v.kind == "obstacle")
FIXTURE_LABELS = tuple(k for k, v in MODELS.items() if v.kind == "fixture")
