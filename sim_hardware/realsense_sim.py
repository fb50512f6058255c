"""Simulated RealSense D435i: rendered frames pushed through librealsense's ``software_device``.

The simulated camera is a real librealsense device as far as the consumer can tell: a
``rs.software_device`` with a depth sensor (Z16, depth units option) and a colour sensor
(RGB8), D435i-like intrinsics for both and the depth-to-colour extrinsics registered, so the
SDK's own ``rs.align`` and ``rs.rs2_deproject_pixel_to_point`` run on simulated frames. Frames
go to an ``rs.syncer`` (:attr:`SimRealSenseD435i.source`) that
:class:`pdlor.drivers.realsense.RealSenseD435i` reads with the same code as a real pipeline.

pyrealsense2 2.59.1 findings: ``software_device.add_to(context)`` does not make the device
visible to ``context.query_devices()`` or ``rs.pipeline`` ("No device connected"), so the
pipeline path is not available; sensors started on an ``rs.syncer`` with the ``dlr_c`` matcher
work, alignment and deprojection work. The syncer emits the very first colour frame alone
(before it has seen both streams); consumers must skip incomplete framesets.

Frames come from ``render() -> (color_rgb uint8 HxWx3, depth_m float32 HxW)``: colour as seen by
the colour camera (:attr:`D435iCameraModel.color`), depth (z, metres, 0 or inf = no return) as
seen by the depth imager (:attr:`D435iCameraModel.depth`, posed at
:attr:`D435iCameraModel.T_color_depth`). A renderer with a single viewpoint (the PyBullet
world) uses :meth:`D435iCameraModel.single_view`::

    K = world.camera_intrinsics(640, 480)
    cam_sim = SimRealSenseD435i(lambda: world.render(640, 480)[:2], D435iCameraModel.single_view(K))
    camera = RealSenseD435i(source=cam_sim.source)
 The sim adds depth noise growing with z squared,
random zero holes, the min/max range cut, and quantises to the depth units. A synthetic
plane-and-box scene (:class:`PlaneBoxScene`) is provided for tests and demos.
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pdlor.drivers.base import CameraIntrinsics
from pdlor.drivers.realsense import import_pyrealsense2
from pdlor.errors import ConfigError, LimitViolation

RenderFn = Callable[[], tuple[np.ndarray, np.ndarray]]


def _check_intrinsics(name: str, intr: CameraIntrinsics) -> None:
    """Refuse what the SDK cannot stream. librealsense 2.59's ``rs.align`` crashes the process
    (SIGSEGV, heap corruption) or hangs on images whose pixel count is not a multiple of 8
    (100x75, 10x10); every D435i mode is one, so such sizes are refused here, before a frame."""
    w, h = intr.width, intr.height
    if any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0 for v in (w, h)):
        raise ConfigError(f"{name}: width and height must be positive integers, got {w!r} x {h!r}")
    if (w * h) % 8:
        raise ConfigError(f"{name}: {w}x{h} has {w * h} pixels, not a multiple of 8: librealsense's align "
                          "crashes on such images (every D435i mode, e.g. 640x480 or 424x240, is one)")
    vals = (intr.fx, intr.fy, intr.cx, intr.cy, *intr.coeffs)
    if not all(math.isfinite(float(v)) for v in vals) or intr.fx <= 0 or intr.fy <= 0:
        raise ConfigError(f"{name}: intrinsics must be finite with fx, fy > 0, got {intr}")


def _scaled(base: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    sx, sy = width / base.width, height / base.height
    return CameraIntrinsics(width, height, base.fx * sx, base.fy * sy, (base.cx + 0.5) * sx - 0.5,
                            (base.cy + 0.5) * sy - 0.5, base.coeffs)


D435I_COLOR_640 = CameraIntrinsics(640, 480, 615.0, 615.0, 321.0, 240.5)
"""Typical D435i colour intrinsics at 640x480 (pixels, no distortion)."""
D435I_DEPTH_640 = CameraIntrinsics(640, 480, 385.0, 385.0, 319.5, 239.5)
"""Typical D435i depth (left imager) intrinsics at 640x480."""


def _default_T_color_depth() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.0147, 0.0001, 0.0003]  # typical D435 depth->colour translation (m)
    return T


@dataclass(frozen=True)
class D435iCameraModel:
    """Geometry of the simulated camera. ``T_color_depth`` maps depth-frame points into the
    colour optical frame (librealsense's depth->colour extrinsics)."""

    color: CameraIntrinsics = D435I_COLOR_640
    depth: CameraIntrinsics = D435I_DEPTH_640
    T_color_depth: np.ndarray = field(default_factory=_default_T_color_depth)
    depth_unit_m: float = 0.001
    """Metres per Z16 count (the D435's default depth scale)."""
    fps: int = 30
    min_depth_m: float = 0.105
    """Closer returns are holes (D435 min-z at 640x480 is roughly 0.1-0.3 m)."""
    max_depth_m: float = 10.0

    def __post_init__(self) -> None:
        for name in ("color", "depth"):
            _check_intrinsics(name, getattr(self, name))
        T = np.asarray(self.T_color_depth, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]) \
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ConfigError(f"T_color_depth must be a finite 4x4 rigid transform, got\n{T}")
        if not (isinstance(self.depth_unit_m, numbers.Real) and math.isfinite(self.depth_unit_m)
                and 0.0 < self.depth_unit_m <= 0.01):
            raise ConfigError(f"depth_unit_m must be in (0, 0.01] m per count, got {self.depth_unit_m!r}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, numbers.Integral) or not 0 < self.fps <= 300:
            raise ConfigError(f"fps must be an integer in 1..300, got {self.fps!r}")
        if not (math.isfinite(self.min_depth_m) and math.isfinite(self.max_depth_m)
                and 0.0 <= self.min_depth_m < self.max_depth_m):
            raise ConfigError(f"need 0 <= min_depth_m < max_depth_m, finite; got {self.min_depth_m}, {self.max_depth_m}")

    @classmethod
    def single_view(cls, intrinsics: CameraIntrinsics, fps: int = 30, depth_unit_m: float = 0.001) -> D435iCameraModel:
        """Colour and depth from one viewpoint with the same intrinsics (identity extrinsics):
        for renderers that produce both images from one camera, such as
        ``SimWorld.render``. ``rs.align`` still runs, as an identity mapping."""
        return cls(intrinsics, intrinsics, np.eye(4), depth_unit_m, fps)

    @classmethod
    def at(cls, width: int, height: int, fps: int = 30, depth_unit_m: float = 0.001) -> D435iCameraModel:
        """The default model scaled to ``width`` x ``height``."""
        return cls(_scaled(D435I_COLOR_640, width, height), _scaled(D435I_DEPTH_640, width, height),
                   _default_T_color_depth(), depth_unit_m, fps)


# ----------------------------------------------------------------------------- synthetic scene


@dataclass
class PlaneBoxScene:
    """A plane ``z = plane_z_m`` facing the camera and an axis-aligned box, both in the colour
    optical frame (x right, y down, z forward; metres)."""

    plane_z_m: float = 1.0
    box_min_m: tuple[float, float, float] | None = (-0.10, -0.06, 0.70)
    box_max_m: tuple[float, float, float] | None = (0.10, 0.06, 0.85)
    plane_rgb: tuple[int, int, int] = (120, 110, 100)
    box_rgb: tuple[int, int, int] = (220, 40, 40)

    _ray_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def _rays(self, intr: CameraIntrinsics, T_color_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = (intr, T_color_cam.tobytes())
        hit = self._ray_cache.get(key)
        if hit is None:
            u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
            d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
            with np.errstate(divide="ignore"):
                hit = (T_color_cam[:3, 3].copy(), d_cam @ T_color_cam[:3, :3].T)
            self._ray_cache[key] = hit
        return hit

    def render_view(self, intr: CameraIntrinsics, T_color_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb uint8, z_m float32 in this camera's frame; inf = no hit)`` for a camera
        posed at ``T_color_cam`` (4x4, camera in the colour frame)."""
        o, d = self._rays(intr, T_color_cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.plane_z_m - o[2]) / d[..., 2]
        t = np.where(t > 0, t, np.inf)
        hit_box = np.zeros(t.shape, bool)
        if self.box_min_m is not None and self.box_max_m is not None:
            lo, hi = np.asarray(self.box_min_m), np.asarray(self.box_max_m)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            tnear = np.nanmax(np.minimum(t1, t2), axis=-1)
            tfar = np.nanmin(np.maximum(t1, t2), axis=-1)
            box = (tnear <= tfar) & (tnear > 0) & (tnear < t)
            t = np.where(box, tnear, t)
            hit_box = box
        rgb = np.empty(t.shape + (3,), np.uint8)
        rgb[...] = self.plane_rgb
        rgb[hit_box] = self.box_rgb
        rgb[~np.isfinite(t)] = 0
        # z in the camera frame = t * (ray direction's z in the camera frame) = t (unit z dir)
        return rgb, t.astype(np.float32)

    def renderer(self, model: D435iCameraModel) -> RenderFn:
        """``render()`` for :class:`SimRealSenseD435i`: colour from the colour camera, depth
        from the depth imager."""
        eye = np.eye(4)
        cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

        def render() -> tuple[np.ndarray, np.ndarray]:
            key = (self.plane_z_m, self.box_min_m, self.box_max_m, self.plane_rgb, self.box_rgb)
            if key not in cache:  # the scene is static until a field changes
                cache.clear()
                rgb, _ = self.render_view(model.color, eye)
                _, z = self.render_view(model.depth, model.T_color_depth)
                cache[key] = (rgb, z)
            return cache[key]

        return render


# ----------------------------------------------------------------------------- the device


def _rs_intrinsics(rs, i: CameraIntrinsics):  # noqa: ANN001, ANN202
    r = rs.intrinsics()
    r.width, r.height, r.fx, r.fy, r.ppx, r.ppy = i.width, i.height, i.fx, i.fy, i.cx, i.cy
    r.model = rs.distortion.brown_conrady
    r.coeffs = list(i.coeffs)
    return r


class SimRealSenseD435i:
    """A simulated D435i on an ``rs.software_device``.

    :param render: frame source (see module docstring); defaults to :class:`PlaneBoxScene`.
    :param depth_noise_m_per_m2: depth noise standard deviation per metre squared of z
        (0.001: 1 mm at 1 m, 4 mm at 2 m).
    :param hole_fraction: fraction of depth pixels randomly set to 0 (no return).
    :param queue_size: frames the syncer holds; older unread framesets are dropped (as
        librealsense does when the consumer is slow).
    """

    def __init__(self, render: RenderFn | None = None, model: D435iCameraModel | None = None,
                 depth_noise_m_per_m2: float = 0.001, hole_fraction: float = 0.005, seed: int = 0,
                 serial: str = "SIM435I01", queue_size: int = 1) -> None:
        if isinstance(queue_size, bool) or not isinstance(queue_size, numbers.Integral) or queue_size < 1:
            raise ConfigError(f"queue_size must be an integer >= 1 (0 never delivers a frame), got {queue_size!r}")
        for name, v in (("depth_noise_m_per_m2", depth_noise_m_per_m2), ("hole_fraction", hole_fraction)):
            if not (math.isfinite(float(v)) and v >= 0.0):
                raise ConfigError(f"{name} must be finite and >= 0, got {v!r}")
        if hole_fraction > 1.0:
            raise ConfigError(f"hole_fraction must be <= 1, got {hole_fraction!r}")
        rs = self._rs = import_pyrealsense2()
        self.model = model or D435iCameraModel()
        self.render = render or PlaneBoxScene().renderer(self.model)
        self.depth_noise_m_per_m2 = float(depth_noise_m_per_m2)
        self.hole_fraction = float(hole_fraction)
        self._rng = np.random.default_rng(seed)
        self.frame_number = 0
        self.frames_pushed = 0
        self.frames_skipped = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

        m = self.model
        dev = self.device = rs.software_device()
        dev.register_info(rs.camera_info.name, "Intel RealSense D435I (pdlor simulated)")
        dev.register_info(rs.camera_info.serial_number, serial)
        self._depth_sensor = dev.add_sensor("Stereo Module")
        self._color_sensor = dev.add_sensor("RGB Camera")

        def stream(kind, uid: int, intr: CameraIntrinsics, bpp: int, fmt):  # noqa: ANN001, ANN202
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = intr.width, intr.height, m.fps, bpp, fmt
            vs.intrinsics = _rs_intrinsics(rs, intr)
            return vs

        self._depth_profile = self._depth_sensor.add_video_stream(
            stream(rs.stream.depth, 0, m.depth, 2, rs.format.z16)).as_video_stream_profile()
        self._color_profile = self._color_sensor.add_video_stream(
            stream(rs.stream.color, 1, m.color, 3, rs.format.rgb8)).as_video_stream_profile()
        self._depth_sensor.add_read_only_option(rs.option.depth_units, float(m.depth_unit_m))
        ext = rs.extrinsics()
        ext.rotation = [float(x) for x in m.T_color_depth[:3, :3].T.reshape(-1)]  # column-major
        ext.translation = [float(x) for x in m.T_color_depth[:3, 3]]
        self._depth_profile.register_extrinsics_to(self._color_profile, ext)
        dev.create_matcher(rs.matchers.dlr_c)
        self.source = rs.syncer(queue_size)
        """The ``rs.syncer`` the frames arrive at: pass it as ``RealSenseD435i(source=...)``."""
        self._depth_sensor.open(self._depth_profile)
        self._color_sensor.open(self._color_profile)
        self._depth_sensor.start(self.source)
        self._color_sensor.start(self.source)
        self._closed = False

    # ------------------------------------------------------------------ frames

    def depth_counts(self, depth_m: np.ndarray) -> np.ndarray:
        """Noise, holes, range cut and Z16 quantisation of a rendered depth image (metres)."""
        m = self.model
        z = np.asarray(depth_m, dtype=np.float32)
        valid = np.isfinite(z) & (z >= m.min_depth_m) & (z <= m.max_depth_m)
        z = np.where(valid, z, np.float32(0.0))
        if self.depth_noise_m_per_m2 > 0:
            noise = self._rng.standard_normal(z.shape, dtype=np.float32)
            noise *= np.float32(self.depth_noise_m_per_m2) * z * z
            z = z + noise
        if self.hole_fraction > 0:
            valid &= self._rng.random(z.shape, dtype=np.float32) >= np.float32(self.hole_fraction)
        counts = np.rint(z * np.float32(1.0 / m.depth_unit_m))
        counts[~valid] = 0
        return np.clip(counts, 0, 65535).astype(np.uint16)

    def push(self) -> int:
        """Render one frame pair and push it into the device. Returns its frame number."""
        rs = self._rs
        color, depth_m = self.render()
        m = self.model
        color = np.ascontiguousarray(color, dtype=np.uint8)
        if color.shape != (m.color.height, m.color.width, 3):
            raise ValueError(f"render(): colour must be {(m.color.height, m.color.width, 3)}, got {color.shape}")
        if np.shape(depth_m) != (m.depth.height, m.depth.width):
            raise ValueError(f"render(): depth must be {(m.depth.height, m.depth.width)}, got {np.shape(depth_m)}")
        counts = self.depth_counts(depth_m)
        with self._lock:
            self.frame_number += 1
            n = self.frame_number
            ts_ms = n * 1000.0 / m.fps
            d = rs.software_video_frame()
            d.pixels, d.bpp, d.stride = counts, 2, 2 * m.depth.width
            d.timestamp, d.domain, d.frame_number = ts_ms, rs.timestamp_domain.hardware_clock, n
            d.profile, d.depth_units = self._depth_profile, float(m.depth_unit_m)
            self._depth_sensor.on_video_frame(d)
            c = rs.software_video_frame()
            c.pixels, c.bpp, c.stride = color, 3, 3 * m.color.width
            c.timestamp, c.domain, c.frame_number = ts_ms, rs.timestamp_domain.hardware_clock, n
            c.profile = self._color_profile
            self._color_sensor.on_video_frame(c)
            self.frames_pushed += 1
        return n

    def skip(self, n: int = 1) -> None:
        """Lose ``n`` frames upstream (the numbers are used up, nothing is pushed)."""
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise LimitViolation(f"skip: n must be an integer >= 0 (frame numbers only grow), got {n!r}")
        with self._lock:
            self.frame_number += int(n)
            self.frames_skipped += int(n)

    # ------------------------------------------------------------------ streaming

    def start_streaming(self, fps: float | None = None) -> SimRealSenseD435i:
        """Push frames from a background thread at ``fps`` (default: the model's)."""
        if fps is not None and not (isinstance(fps, numbers.Real) and math.isfinite(fps) and 0.0 < fps <= 1000.0):
            raise LimitViolation(f"start_streaming: fps must be in (0, 1000], got {fps!r}")
        if self._thread is None:
            period = 1.0 / (fps or self.model.fps)
            self._stop.clear()

            def run() -> None:
                nxt = time.monotonic()
                while not self._stop.is_set():
                    self.push()
                    nxt += period
                    self._stop.wait(max(0.0, nxt - time.monotonic()))

            self._thread = threading.Thread(target=run, name="sim-realsense", daemon=True)
            self._thread.start()
        return self

    def stop_streaming(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        """Stop streaming and the sensors. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_streaming()
        for s in (self._color_sensor, self._depth_sensor):
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass

    def __enter__(self) -> SimRealSenseD435i:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
