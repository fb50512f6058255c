"""Device interfaces: arm, force/torque sensor, RGB-D camera.

Every device follows one lifecycle (after ros2_control's hardware components)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                           |  ^                     |
         +------ (error) ------------+  +----deactivate()-----+
    any state --shutdown()--> FINALIZED   (idempotent)

* UNCONFIGURED: no communication.
* INACTIVE: communication up, state readable, commands refused.
* ACTIVE: commands accepted.
* FINALIZED: everything released; nothing works any more.

Commands are refused with :class:`~pdlor.errors.LifecycleError` unless the device is ACTIVE.
Bad command values (NaN, inf, wrong length) raise :class:`~pdlor.errors.LimitViolation` and are
never applied. Units are SI; every pose and wrench names its frame.

Frames: ``base`` is the UR controller base (the URDF's ``base`` link, which is ``base_link``
rotated 180 degrees about z); ``tool0`` is UR's flange frame; ``ft_sensor`` the F/T sensor's
measurement frame; ``camera_color_optical`` the camera's optical frame (x right, y down, z out).
"""

from __future__ import annotations

import enum
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from pdlor.errors import LifecycleError, LimitViolation
from pdlor.geometry import Pose

N_JOINTS = 6


class Lifecycle(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class RobotMode(enum.IntEnum):
    """UR robot modes (values as in UR's RTDE ``robot_mode``)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7


class SafetyMode(enum.IntEnum):
    """UR safety modes (values as in UR's RTDE ``safety_mode``)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


def check_vector(name: str, value: object, n: int = N_JOINTS) -> np.ndarray:
    """Return ``value`` as a float64 array of length ``n``; NaN, inf or wrong length raise."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LimitViolation(f"{name}: not numeric: {value!r}") from e
    if a.shape != (n,):
        raise LimitViolation(f"{name}: expected {n} values, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LimitViolation(f"{name}: contains NaN or inf: {a}")
    return a


def check_positive(name: str, value: float) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0.0):
        raise LimitViolation(f"{name}: must be a finite number > 0, got {value!r}")
    return v


# ----------------------------------------------------------------------------- states


@dataclass(frozen=True)
class ArmState:
    """One sample of the arm. ``tcp_pose_b`` is ``T_base_tool0``."""

    stamp_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tcp_pose_b: Pose
    robot_mode: RobotMode = RobotMode.RUNNING
    safety_mode: SafetyMode = SafetyMode.NORMAL
    target_q_rad: np.ndarray | None = None
    """Joint positions the controller's drives are holding/tracking now (UR ``target_q``), when
    the arm reports them; under load they differ from ``q_rad`` by the servo error."""

    @classmethod
    def trusted(cls, stamp_s: float, q_rad: np.ndarray, dq_rad_s: np.ndarray, tcp_pose_b: Pose,
                robot_mode: RobotMode, safety_mode: SafetyMode, target_q_rad: np.ndarray | None) -> ArmState:
        """The same ArmState as the constructor's, built without the frozen dataclass's
        per-field ``object.__setattr__`` (about 1 us less, once per tick on the 500 Hz path):
        for a driver's own readings, every field given."""
        s = object.__new__(cls)
        d = s.__dict__
        d["stamp_s"] = stamp_s
        d["q_rad"] = q_rad
        d["dq_rad_s"] = dq_rad_s
        d["tcp_pose_b"] = tcp_pose_b
        d["robot_mode"] = robot_mode
        d["safety_mode"] = safety_mode
        d["target_q_rad"] = target_q_rad
        return s


@dataclass(frozen=True)
class Wrench:
    """Force and torque acting on the sensor, expressed in frame ``frame``."""

    stamp_s: float
    force_n: np.ndarray
    torque_nm: np.ndarray
    frame: str = "ft_sensor"

    def as_array(self) -> np.ndarray:
        """``[fx, fy, fz, tx, ty, tz]`` in N and N*m."""
        return np.concatenate([self.force_n, self.torque_nm])

    @classmethod
    def from_array(cls, stamp_s: float, w: np.ndarray, frame: str = "ft_sensor") -> Wrench:
        w = np.asarray(w, dtype=np.float64)
        return cls(stamp_s, w[:3].copy(), w[3:6].copy(), frame)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (Brown-Conrady coefficients k1 k2 p1 p2 k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RgbdFrame:
    """A colour image and a depth image aligned to it.

    ``color_rgb``: (H, W, 3) uint8. ``depth_m``: (H, W) float32 metres, 0 where there is no
    depth (holes). Both in frame ``frame`` with ``intrinsics``.
    """

    stamp_s: float
    sequence: int
    color_rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    frame: str = "camera_color_optical"
    dropped_before: int = 0
    """Frames lost between the previous frame returned and this one."""


# ----------------------------------------------------------------------------- lifecycle


class Device(ABC):  # noqa: B024 - abstract by role; hooks are optional
    """Lifecycle shared by all devices. Subclasses implement the ``_on_*`` hooks."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._lifecycle = Lifecycle.UNCONFIGURED
        self._lifecycle_lock = threading.RLock()

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    def configure(self) -> None:
        with self._lifecycle_lock:
            self._expect("configure", Lifecycle.UNCONFIGURED)
            self._on_configure()
            self._lifecycle = Lifecycle.INACTIVE

    def activate(self) -> None:
        with self._lifecycle_lock:
            if self._lifecycle is Lifecycle.UNCONFIGURED:
                self.configure()
            self._expect("activate", Lifecycle.INACTIVE)
            self._on_activate()
            self._lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        with self._lifecycle_lock:
            self._expect("deactivate", Lifecycle.ACTIVE)
            self._on_deactivate()
            self._lifecycle = Lifecycle.INACTIVE

    def shutdown(self) -> None:
        """Release everything. Idempotent; safe from any state."""
        with self._lifecycle_lock:
            if self._lifecycle is Lifecycle.FINALIZED:
                return
            try:
                if self._lifecycle is Lifecycle.ACTIVE:
                    self._on_deactivate()
            finally:
                try:
                    self._on_shutdown()
                finally:
                    self._lifecycle = Lifecycle.FINALIZED

    def __enter__(self):  # noqa: ANN204
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def _expect(self, op: str, *states: Lifecycle) -> None:
        if self._lifecycle not in states:
            want = " or ".join(s.value for s in states)
            raise LifecycleError(f"{self.name}: cannot {op} while {self._lifecycle.value} (needs {want})")

    def _require_readable(self) -> None:
        self._expect("read", Lifecycle.INACTIVE, Lifecycle.ACTIVE)

    def _require_active(self, op: str) -> None:
        self._expect(op, Lifecycle.ACTIVE)

    def _on_configure(self) -> None:  # noqa: B027 - optional hook
        """Open communication (connect, read calibration)."""

    def _on_activate(self) -> None:  # noqa: B027
        """Enable commands (release brakes, start streams)."""

    def _on_deactivate(self) -> None:  # noqa: B027
        """Stop motion, disable commands; communication stays up."""

    def _on_shutdown(self) -> None:  # noqa: B027
        """Close communication and release resources."""


# ----------------------------------------------------------------------------- interfaces


@dataclass(frozen=True)
class ArmLimits:
    """Joint limits of the arm, per joint (UR10 defaults)."""

    q_min_rad: tuple[float, ...] = (-2 * np.pi,) * 6
    q_max_rad: tuple[float, ...] = (2 * np.pi,) * 6
    dq_max_rad_s: tuple[float, ...] = (2.094, 2.094, 3.142, 3.142, 3.142, 3.142)
    ddq_max_rad_s2: tuple[float, ...] = (10.0,) * 6
    dddq_max_rad_s3: tuple[float, ...] = (200.0,) * 6


class Arm(Device):
    """A 6-joint arm. Reads :class:`ArmState`; commands are non-blocking (progress shows in
    the state): a servo target per control tick, a joint or pose move, a joint-speed command,
    and a stop."""

    limits: ArmLimits = ArmLimits()

    @abstractmethod
    def read(self) -> ArmState:
        """Latest state. Raises NotConnectedError if the arm went away."""

    @abstractmethod
    def servo_joint(self, q_rad: np.ndarray) -> None:
        """Track joint target ``q_rad`` (called every control tick)."""

    @abstractmethod
    def speed_joint(self, dq_rad_s: np.ndarray, accel_rad_s2: float = 1.4) -> None:
        """Move at joint velocity ``dq_rad_s``, reached with ``accel_rad_s2``."""

    @abstractmethod
    def move_joint(self, q_rad: np.ndarray, speed_rad_s: float = 1.05, accel_rad_s2: float = 1.4) -> None:
        """Start a trapezoidal joint move to ``q_rad``."""

    @abstractmethod
    def move_pose(self, pose_b: Pose, speed_m_s: float = 0.25, accel_m_s2: float = 1.2) -> None:
        """Start a move of tool0 to ``pose_b`` (``T_base_tool0``). Raises LimitViolation if
        the pose is unreachable."""

    @abstractmethod
    def stop(self, decel_rad_s2: float = 2.0) -> None:
        """Decelerate to standstill."""


class ForceTorqueSensor(Device):
    """A six-axis force/torque sensor. It has no commands that move anything."""

    @abstractmethod
    def read(self) -> Wrench:
        """Latest wrench in the sensor frame, bias removed. Raises DeviceTimeoutError if the
        sensor stopped answering, ProtocolError/SafetyStop on a bad status."""

    def read_array(self) -> np.ndarray:
        """:meth:`read` as a fresh ``[fx, fy, fz, tx, ty, tz]`` array (N, N*m, sensor frame,
        bias removed), for the control loop, which keeps no Wrench; a device may answer it
        without building one. Raises as :meth:`read` does."""
        return self.read().as_array()

    @abstractmethod
    def zero(self) -> None:
        """Take the current reading as the bias (subtracted from later readings)."""


class RgbdCamera(Device):
    """An RGB-D camera with depth aligned to colour."""

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the colour stream (depth is aligned to it)."""

    @abstractmethod
    def read(self) -> RgbdFrame:
        """Latest frame pair."""


@dataclass
class DeviceSet:
    """The devices one robot daemon drives."""

    arm: Arm
    ft: ForceTorqueSensor
    camera: RgbdCamera | None = None
    extras: dict[str, Device] = field(default_factory=dict)

    def all(self) -> list[Device]:
        out: list[Device] = [self.arm, self.ft]
        if self.camera is not None:
            out.append(self.camera)
        return out + list(self.extras.values())
