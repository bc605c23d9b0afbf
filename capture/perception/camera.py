"""Camera sources: the SAPIEN camera of a cell (with a D435i-like depth noise model) and a RealSense
D435i through pyrealsense2. Both yield ``CameraFrame``s: colour RGB uint8, depth float32 metres (0 = no
return), intrinsics K and the world-from-camera pose in OpenCV axes."""

from __future__ import annotations

import functools
import statistics
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from twincell.errors import ConfigError, DependencyNotInstalled

__all__ = ["CameraFrame", "CameraSource", "DepthNoise", "apply_depth_noise", "SapienCameraSource",
           "RealSenseSource", "realsense_to_frame", "realsense_available"]


@dataclass(frozen=True)
class CameraFrame:
    """One RGB-D frame. ``color`` (H,W,3) uint8 RGB; ``depth`` (H,W) float32 metres, 0 or NaN = no return;
    ``intrinsics`` 3x3 K (OpenCV convention: pixel centres at integer coordinates); ``camera_pose`` 4x4 world-from-camera (x right, y down, z forward); ``time`` s."""

    color: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    camera_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    time: float = 0.0
    seq: int = 0


class CameraSource(Protocol):
    """Anything that yields frames."""

    def read(self) -> CameraFrame: ...


@dataclass(frozen=True)
class DepthNoise:
    """D435i-like depth errors: Gaussian noise of standard deviation ``sigma0 + sigma2 * z**2`` metres,
    random dropouts (fraction ``dropout``), dropouts at depth edges (probability ``edge_dropout`` for
    pixels next to a jump larger than ``edge_jump`` m), no return beyond ``max_range``. ``color_sigma``
    adds sensor noise to the colour image (grey levels)."""

    sigma0: float = 0.001
    sigma2: float = 0.002
    dropout: float = 0.01
    edge_dropout: float = 0.5
    edge_jump: float = 0.02
    max_range: float = 3.0
    color_sigma: float = 2.0

    def __post_init__(self) -> None:
        for name in ("sigma0", "sigma2", "edge_jump", "max_range", "color_sigma"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"DepthNoise.{name} must be finite and >= 0, got {getattr(self, name)}")
        for name in ("dropout", "edge_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"DepthNoise.{name} is a probability in [0, 1], got {getattr(self, name)}")


NO_NOISE = DepthNoise(0.0, 0.0, 0.0, 0.0, 0.02, 1e9, 0.0)


@functools.lru_cache(maxsize=2)
def _normal_table(bits: int) -> np.ndarray:
    """Standard normal quantiles at the centres of 2**bits equal-probability bins: a uniform integer of
    that many bits looked up in it is a normal draw (inverse-transform sampling), about ten times
    cheaper than drawing the normals themselves (tails: 2.9 sigma at 8 bits, 4.3 at 16)."""
    inv = statistics.NormalDist().inv_cdf
    n = 1 << bits
    return np.array([inv((i + 0.5) / n) for i in range(n)], np.float32)


def _normal(rng: np.random.Generator, shape: tuple[int, ...], bits: int) -> np.ndarray:
    """float32 standard normal draws of ``shape`` quantised to 2**bits levels (``_normal_table``)."""
    dtype = np.uint8 if bits == 8 else np.uint16
    return _normal_table(bits)[rng.integers(0, 1 << bits, shape, dtype=dtype)]


def apply_depth_noise(color: np.ndarray, depth: np.ndarray, noise: DepthNoise,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Return (colour, depth) with the noise model applied; 0 in ``depth`` stays 'no return'. Drawn in
    float32 and the normals from quantile tables (a frame pair takes about 1.5 million draws, on the
    plant's path at 12 Hz)."""
    z = np.asarray(depth, dtype=np.float32)
    valid = z > 0
    sigma = np.float32(noise.sigma2) * z * z
    sigma += np.float32(noise.sigma0)
    noisy = _normal(rng, z.shape, 16)
    noisy *= sigma
    noisy += z
    drop = ~valid | (noisy <= 0) | (z > noise.max_range)
    if noise.dropout > 0:
        drop |= rng.random(z.shape, dtype=np.float32) < noise.dropout
    if noise.edge_dropout > 0:
        zz = np.where(valid, z, np.float32(10.0))
        jump = np.zeros(z.shape, dtype=bool)
        dx = np.abs(zz[:, 1:] - zz[:, :-1]) > noise.edge_jump
        dy = np.abs(zz[1:] - zz[:-1]) > noise.edge_jump
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        edge = np.flatnonzero(jump)  # a draw for each edge pixel only
        drop.flat[edge[rng.random(len(edge), dtype=np.float32) < noise.edge_dropout]] = True
    noisy[drop] = 0.0
    if noise.color_sigma > 0:
        c = _normal(rng, color.shape, 8)
        c *= np.float32(noise.color_sigma)
        c += color
        c += np.float32(0.5)
        color = np.empty(color.shape, np.uint8)
        np.clip(c, 0, 255, out=c)
        color[...] = c  # truncates, as astype does
    return color, noisy


class SapienCameraSource:
    """The camera of a rendering ``twin.Cell``; frames carry the noise model, seeded."""

    def __init__(self, cell, noise: DepthNoise | None = DepthNoise(), seed: int = 0) -> None:
        if getattr(cell, "camera", None) is None:
            raise ConfigError("SapienCameraSource needs a cell built with CellConfig(render=True)")
        self.cell, self.noise = cell, noise
        self._rng = np.random.default_rng(seed)
        self._seq = 0
        self.last_raw = None  # the twin's own Frame (with segmentation), for scoring only

    def read(self) -> CameraFrame:
        raw = self.cell.render()
        self.last_raw = raw
        color, depth = raw.color, raw.depth
        if self.noise is not None:
            color, depth = apply_depth_noise(color, depth, self.noise, self._rng)
        self._seq += 1
        # SAPIEN's K puts pixel centres at (u + 0.5, v + 0.5); CameraFrame uses OpenCV's integer centres.
        k = np.asarray(raw.intrinsics, float).copy()
        k[0, 2] -= 0.5
        k[1, 2] -= 0.5
        return CameraFrame(color=color, depth=depth, intrinsics=k,
                           camera_pose=np.asarray(raw.camera_pose, float), time=float(raw.time), seq=self._seq)


# -- RealSense D435i -------------------------------------------------------------------------------
def realsense_to_frame(depth_z16: np.ndarray, depth_scale: float, color: np.ndarray, color_format: str,
                       intrinsics: dict, camera_pose: np.ndarray | None = None, time: float = 0.0,
                       seq: int = 0) -> CameraFrame:
    """Convert RealSense buffers to a ``CameraFrame``: z16 depth times ``depth_scale`` to metres (0 stays
    'no return'); ``color_format`` 'rgb8' or 'bgr8'; ``intrinsics``: an ``rs.intrinsics`` (from the stream
    profile) or a dict with its fx, fy, ppx, ppy, of the stream the depth is aligned to."""
    depth_z16 = np.asarray(depth_z16)
    if depth_z16.ndim != 2 or depth_z16.dtype != np.uint16:
        raise ConfigError(f"depth must be a 2-D uint16 (z16) image, got {depth_z16.dtype} {depth_z16.shape}")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ConfigError(f"depth_scale must be > 0, got {depth_scale}")
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ConfigError(f"colour must be (H,W,3) uint8, got {color.dtype} {color.shape}")
    fmt = color_format.lower()
    if fmt not in ("rgb8", "bgr8"):
        raise ConfigError(f"colour format must be rgb8 or bgr8, got {color_format!r}")
    rgb = np.ascontiguousarray(color[..., ::-1]) if fmt == "bgr8" else color.copy()
    get = (lambda name: intrinsics[name]) if isinstance(intrinsics, dict) else (lambda name: getattr(intrinsics, name))
    try:
        fx, fy, ppx, ppy = (float(get(name)) for name in ("fx", "fy", "ppx", "ppy"))
    except (KeyError, AttributeError, TypeError, ValueError) as exc:
        raise ConfigError(f"intrinsics need fx, fy, ppx and ppy, got {intrinsics!r}") from exc
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, ppx, ppy]).all()):
        raise ConfigError(f"intrinsics must have positive focal lengths, got fx={fx}, fy={fy}")
    k = np.array([[fx, 0.0, ppx], [0.0, fy, ppy], [0.0, 0.0, 1.0]])
    depth = (depth_z16.astype(np.float32) * np.float32(depth_scale))
    return CameraFrame(color=rgb, depth=depth, intrinsics=k,
                       camera_pose=np.eye(4) if camera_pose is None else np.asarray(camera_pose, float),
                       time=float(time), seq=int(seq))


def realsense_available() -> bool:
    """True when pyrealsense2 imports and at least one device is connected."""
    try:
        import pyrealsense2 as rs  # noqa: PLC0415
    except ImportError:
        return False
    try:
        return len(rs.context().query_devices()) > 0
    except Exception:  # noqa: BLE001 - a broken driver means no device
        return False


class RealSenseSource:
    """A RealSense D435i: depth aligned to colour, 640x480 at 30 fps by default. ``camera_pose`` is the
    extrinsic calibration (world from colour camera, OpenCV axes)."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30,
                 camera_pose: np.ndarray | None = None) -> None:
        try:
            import pyrealsense2 as rs  # noqa: PLC0415
        except ImportError as exc:
            raise DependencyNotInstalled("the RealSense source needs pyrealsense2: pip install pyrealsense2") from exc
        self._rs = rs
        self.camera_pose = np.eye(4) if camera_pose is None else np.asarray(camera_pose, float)
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        profile = self.pipeline.start(cfg)
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.color)
        self._seq = 0

    def read(self) -> CameraFrame:
        frames = self.align.process(self.pipeline.wait_for_frames())
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        intr = color.profile.as_video_stream_profile().intrinsics
        self._seq += 1
        return realsense_to_frame(np.asanyarray(depth.get_data()), self.depth_scale, np.asanyarray(color.get_data()),
                                  "rgb8", intr, self.camera_pose, frames.get_timestamp() / 1000.0, self._seq)

    def close(self) -> None:
        self.pipeline.stop()
