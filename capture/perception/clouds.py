"""Open3D, loaded on first use and held to one thread (its sums in a fixed order), and the clouds it
works on: a mask's points, and a model's dense outer surface with its normals (ICP's target)."""

from __future__ import annotations

import functools
import math

import numpy as np

from capture.perception.models import ObjectModel, _sample_part
from capture.perception.sdf import model_sdf
from twincell.errors import DependencyNotInstalled

__all__ = ["open3d", "point_cloud", "model_cloud"]


@functools.cache
def open3d():
    """The open3d module (imported on first use: it takes a while to load), limited to one thread. Open3D
    0.20 sums ICP's normal equations with a TBB ``parallel_reduce`` whose split depends on the threads'
    timing, so two calls on one frame differed in the last bits (227 distinct results in 300 repeats of
    one registration); ``OMP_NUM_THREADS`` does not reach TBB. One thread keeps ``perceive`` a pure
    function and is faster on these small clouds. The limit is process-wide: it holds for every Open3D
    call in the process (set once: asking for it costs 0.06 ms, eight times a frame)."""
    from twincell.numerics import PERCEPTION_FLAGS, check_cpu

    check_cpu(need=PERCEPTION_FLAGS)  # a clear error rather than SIGILL on a CPU without AVX
    try:
        import open3d as o3d  # noqa: PLC0415
    except ImportError as exc:
        raise DependencyNotInstalled("perception needs open3d: pip install open3d==0.20.* (and the system library "
                                     "libusb-1.0-0: apt-get install libusb-1.0-0)") from exc
    o3d.utility.set_max_threads(1)
    return o3d


def point_cloud(points: np.ndarray):
    """An Open3D point cloud of (N,3) world points."""
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


_MODEL_CLOUDS: dict[str, object] = {}


def model_cloud(model: ObjectModel, spacing: float = 0.0015, limit: int = 2500):
    """The model's surface as an Open3D cloud with its (exact) outward normals, in the object frame at
    joint 0 (a tilted part: in the lever's frame), ``spacing`` apart or coarser so that it holds at most
    about ``limit`` points (ICP searches it once per correspondence). Built once per model; ICP's target."""
    cloud = _MODEL_CLOUDS.get(model.label)
    if cloud is None:
        area = 0.0
        for part in model.parts:
            a, b, c = part.size if part.shape == "box" else (part.size[0], part.size[0], part.size[1])
            area += 8 * (a * b + b * c + a * c) if part.shape == "box" else 2 * math.pi * a * (a + 2 * c)
        spacing = max(spacing, math.sqrt(area / limit))
        pts, nrm = (np.concatenate(a) for a in zip(*(_sample_part(part, spacing) for part in model.parts)))
        # Only the outer surface: where two parts overlap (the bicylinder's waist), their inner walls go.
        outer = model_sdf(model, pts, np.zeros((1, 5)))[0] > -1e-4
        cloud = point_cloud(pts[outer])
        cloud.normals = open3d().utility.Vector3dVector(nrm[outer])
        _MODEL_CLOUDS[model.label] = cloud
    return cloud
