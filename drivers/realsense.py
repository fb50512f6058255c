"""Intel RealSense D435i through pyrealsense2: colour + depth, depth aligned to colour.

The driver reads framesets from a *frame source*: anything with librealsense's
``wait_for_frames(timeout_ms)`` (an ``rs.pipeline`` or an ``rs.syncer``). Without one it opens
the camera itself (``rs.pipeline`` on the device with ``config.serial``, or the first D4xx found).
Passing ``source=`` is the seam the simulated camera
(:class:`pdlor.sim_hardware.realsense_sim.SimRealSenseD435i`) uses: the same driver code, with
librealsense's own ``rs.align``, runs on frames pushed through an ``rs.software_device``.

Per frame: ``rs.align(color)`` maps depth into the colour image; depth counts are converted to
metres with the frame's own depth units (the device's depth scale), so
:class:`~pdlor.drivers.base.RgbdFrame` ``depth_m`` is float32 metres with 0 for holes. Lost
frames are detected from gaps in the colour frame numbers (``dropped_before``, and the running
total :attr:`RealSenseD435i.frames_dropped`).

pyrealsense2 is imported only in :meth:`configure`; if it is missing,
:class:`~pdlor.errors.DeviceNotAvailableError` is raised.
"""

from __future__ import annotations

import numbers
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pdlor.clock import Clock, WallClock
from pdlor.drivers.base import CameraIntrinsics, RgbdCamera, RgbdFrame
from pdlor.errors import ConfigError, DeviceNotAvailableError, DeviceTimeoutError, NotConnectedError


def import_pyrealsense2() -> Any:
    """``pyrealsense2`` or DeviceNotAvailableError."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise DeviceNotAvailableError(
            "pyrealsense2 is not installed (pip install pyrealsense2; on ARM build librealsense "
            "with its Python bindings)") from e
    return rs


def intrinsics_from_rs(i: Any) -> CameraIntrinsics:
    """Convert ``rs.intrinsics`` to :class:`CameraIntrinsics` (pixels)."""
    c = tuple(float(x) for x in i.coeffs)
    return CameraIntrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx),
                            float(i.ppy), c[:5])  # type: ignore[arg-type]


MAX_FRAME_TIMEOUT_S = 3600.0
"""Longest frame deadline accepted (librealsense takes the timeout as 32-bit milliseconds)."""


@dataclass(frozen=True)
class RealSenseConfig:
    """Configuration of :class:`RealSenseD435i`."""

    serial: str | None = None
    """Serial number of the camera to open (None: the first RealSense found)."""
    width: int = 640
    """Colour and depth width in pixels."""
    height: int = 480
    """Colour and depth height in pixels."""
    fps: int = 30
    """Frame rate of both streams (frames/s)."""
    frame_timeout_s: float = 1.0
    """Deadline for one aligned frame pair in :meth:`RealSenseD435i.read`."""
    color_format: Literal["rgb8", "bgr8"] = "rgb8"
    """Colour format requested from the camera (converted to RGB either way)."""

    def __post_init__(self) -> None:
        for name in ("width", "height", "fps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        t = self.frame_timeout_s
        if isinstance(t, bool) or not isinstance(t, numbers.Real) or not (0.0 < t <= MAX_FRAME_TIMEOUT_S):
            raise ConfigError(f"frame_timeout_s must be in (0, {MAX_FRAME_TIMEOUT_S:g}] s, got {t!r}")
        if self.color_format not in ("rgb8", "bgr8"):
            raise ConfigError(f"color_format must be 'rgb8' or 'bgr8', got {self.color_format!r}")


class RealSenseD435i(RgbdCamera):
    """RealSense D435i RGB-D camera, depth aligned to colour (frame ``camera_color_optical``).

    :param source: an object with ``wait_for_frames(timeout_ms)`` (a started ``rs.pipeline``
        or an ``rs.syncer`` fed by sensors); it is not started or stopped by the driver. None:
        open the camera in :meth:`configure` and stop it on shutdown.
    """

    def __init__(self, config: RealSenseConfig | None = None, source: Any = None, name: str = "realsense",
                 clock: Clock | None = None) -> None:
        super().__init__(name)
        self.config = config or RealSenseConfig()
        self._source = source
        self._pipeline: Any = None
        self._clock = clock or WallClock()
        self._rs: Any = None
        self._align: Any = None
        self._intr: CameraIntrinsics | None = None
        self._last_number: int | None = None
        self._seq = 0
        self.serial: str | None = None
        self.depth_scale_m: float | None = None
        """Metres per depth count of the latest frame (the device's depth units)."""
        self.frames_dropped = 0
        """Frames lost (gaps in the colour frame numbers) since configure."""
        self.framesets_incomplete = 0
        """Framesets that lacked colour or depth and were skipped."""

    # ------------------------------------------------------------------ lifecycle

    def _on_configure(self) -> None:
        rs = self._rs = import_pyrealsense2()
        self._align = rs.align(rs.stream.color)
        if self._source is None:
            self._open_device(rs)
        try:
            first = self._wait_aligned(self.config.frame_timeout_s)
        except BaseException:
            self._close_device()
            raise
        self._intr = intrinsics_from_rs(first[1].profile.as_video_stream_profile().intrinsics)
        self._last_number = None

    def _open_device(self, rs: Any) -> None:
        cfg = self.config
        ctx = rs.context()
        found = [(d.get_info(rs.camera_info.serial_number), d.get_info(rs.camera_info.name))
                 for d in ctx.query_devices()]
        if not found:
            raise NotConnectedError(f"{self.name}: no RealSense device connected")
        serials = [s for s, _ in found]
        serial = cfg.serial or serials[0]
        if serial not in serials:
            raise NotConnectedError(f"{self.name}: RealSense serial {serial} not found (connected: {found})")
        rcfg = rs.config()
        rcfg.enable_device(serial)
        rcfg.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        fmt = rs.format.rgb8 if cfg.color_format == "rgb8" else rs.format.bgr8
        rcfg.enable_stream(rs.stream.color, cfg.width, cfg.height, fmt, cfg.fps)
        pipe = rs.pipeline(ctx)
        try:
            pipe.start(rcfg)
        except RuntimeError as e:
            raise NotConnectedError(f"{self.name}: cannot start RealSense {serial}: {e}") from e
        self._pipeline = pipe
        self._source = pipe
        self.serial = serial

    def _close_device(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass
            self._pipeline = None
            self._source = None

    def _on_shutdown(self) -> None:
        self._close_device()

    # ------------------------------------------------------------------ frames

    def _wait_aligned(self, timeout_s: float) -> tuple[Any, Any]:
        """(aligned depth frame, colour frame) of the next complete frameset."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int(1000 * (deadline - time.monotonic()))
            if remaining_ms <= 0:
                raise DeviceTimeoutError(f"{self.name}: no colour+depth frame pair within {timeout_s:.3f} s")
            try:
                fs = self._source.wait_for_frames(remaining_ms)
            except RuntimeError as e:  # librealsense: "Frame didn't arrive within N"
                raise DeviceTimeoutError(f"{self.name}: no frames within {timeout_s:.3f} s: {e}") from e
            if not fs.get_color_frame() or not fs.get_depth_frame():
                self.framesets_incomplete += 1
                continue
            aligned = self._align.process(fs)
            depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
            if not depth or not color:
                self.framesets_incomplete += 1
                continue
            return depth, color

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Colour-stream intrinsics (depth is aligned to them)."""
        if self._intr is None:
            self._require_readable()  # raises LifecycleError before configure
            raise NotConnectedError(f"{self.name}: no intrinsics (configure failed?)")
        return self._intr

    def read(self) -> RgbdFrame:
        """The next aligned colour/depth pair. Raises DeviceTimeoutError after
        ``frame_timeout_s`` without one."""
        self._require_readable()
        depth, color = self._wait_aligned(self.config.frame_timeout_s)
        number = int(color.get_frame_number())
        dropped = 0
        if self._last_number is not None and number > self._last_number + 1:
            dropped = number - self._last_number - 1
            self.frames_dropped += dropped
        self._last_number = number
        units = float(depth.get_units()) or (self.depth_scale_m or 0.001)
        self.depth_scale_m = units
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(units)
        rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        if color.profile.format() == self._rs.format.bgr8:
            rgb = np.ascontiguousarray(rgb[..., ::-1])
        self._seq += 1
        return RgbdFrame(self._clock.now_s(), number, rgb, depth_m, self.intrinsics,
                         "camera_color_optical", dropped)
