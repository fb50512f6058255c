"""Fakes: ordinary backends with no physics, for unit and contract tests.

They mirror commands into state (a servo or move target becomes the joint position at once, a
speed command is integrated on :meth:`FakeArm.read` from the injected clock) and can be made to
``disconnect()``: every later call raises :class:`~pdlor.errors.NotConnectedError`, which is how
tests exercise the daemon's dead-peer handling.
"""

from __future__ import annotations

import numpy as np

from pdlor.clock import Clock, WallClock
from pdlor.drivers.base import (
    Arm,
    ArmState,
    CameraIntrinsics,
    ForceTorqueSensor,
    RgbdCamera,
    RgbdFrame,
    RobotMode,
    SafetyMode,
    Wrench,
    check_positive,
    check_vector,
)
from pdlor.errors import LimitViolation, NotConnectedError
from pdlor.geometry import Pose

HOME_Q_RAD = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


class _Disconnectable:
    _connected = True
    name: str

    def disconnect(self) -> None:
        """Simulate a dead link: every later call raises NotConnectedError."""
        self._connected = False

    def reconnect(self) -> None:
        self._connected = True

    def _check_link(self) -> None:
        if not self._connected:
            raise NotConnectedError(f"{self.name}: link lost")


class FakeArm(_Disconnectable, Arm):
    """Kinematic fake arm. ``fk`` maps q to ``T_base_tool0`` (defaults to identity pose); pass
    ``pdlor.kinematics.UR10Kinematics().fk`` for a realistic pose."""

    def __init__(self, name: str = "fake_arm", clock: Clock | None = None, fk=None, ik=None,
                 q0_rad: np.ndarray | None = None) -> None:
        super().__init__(name)
        self._clock = clock or WallClock()
        self._fk = fk
        self._ik = ik
        self._q = np.array(HOME_Q_RAD if q0_rad is None else q0_rad, dtype=np.float64)
        self._dq = np.zeros(6)
        self._t_last = self._clock.now_s()
        self.safety_mode = SafetyMode.NORMAL
        self.commands: list[tuple[str, object]] = []

    def _integrate(self) -> None:
        t = self._clock.now_s()
        dt = max(0.0, t - self._t_last)
        self._t_last = t
        self._q = self._q + self._dq * dt

    def read(self) -> ArmState:
        self._check_link()
        self._require_readable()
        self._integrate()
        if self._fk is not None:
            pose = Pose.from_matrix(self._fk(self._q), "base", "tool0")
        else:
            pose = Pose.identity("base", "tool0")
        mode = RobotMode.RUNNING if self.lifecycle.value == "active" else RobotMode.IDLE
        return ArmState(self._clock.now_s(), self._q.copy(), self._dq.copy(), pose, mode, self.safety_mode)

    def _command(self, op: str) -> None:
        self._check_link()
        self._require_active(op)

    def servo_joint(self, q_rad: np.ndarray) -> None:
        self._command("servo_joint")
        q = check_vector("q_rad", q_rad)
        self._integrate()
        self._q, self._dq = q, np.zeros(6)
        self.commands.append(("servo_joint", q))

    def speed_joint(self, dq_rad_s: np.ndarray, accel_rad_s2: float = 1.4) -> None:
        self._command("speed_joint")
        dq = check_vector("dq_rad_s", dq_rad_s)
        check_positive("accel_rad_s2", accel_rad_s2)
        self._integrate()
        self._dq = dq
        self.commands.append(("speed_joint", dq))

    def move_joint(self, q_rad: np.ndarray, speed_rad_s: float = 1.05, accel_rad_s2: float = 1.4) -> None:
        self._command("move_joint")
        q = check_vector("q_rad", q_rad)
        check_positive("speed_rad_s", speed_rad_s)
        check_positive("accel_rad_s2", accel_rad_s2)
        self._integrate()
        self._q, self._dq = q, np.zeros(6)
        self.commands.append(("move_joint", q))

    def move_pose(self, pose_b: Pose, speed_m_s: float = 0.25, accel_m_s2: float = 1.2) -> None:
        self._command("move_pose")
        check_positive("speed_m_s", speed_m_s)
        check_positive("accel_m_s2", accel_m_s2)
        if self._ik is None:
            raise LimitViolation(f"{self.name}: no IK given, cannot move to a pose")
        res = self._ik(pose_b.matrix(), self._q)
        if not res.success:
            raise LimitViolation(f"{self.name}: pose unreachable: {res.message}")
        self._q, self._dq = np.asarray(res.q_rad, float), np.zeros(6)
        self.commands.append(("move_pose", pose_b))

    def stop(self, decel_rad_s2: float = 2.0) -> None:
        self._check_link()
        self._require_readable()
        check_positive("decel_rad_s2", decel_rad_s2)
        self._integrate()
        self._dq = np.zeros(6)
        self.commands.append(("stop", decel_rad_s2))


class FakeForceTorque(_Disconnectable, ForceTorqueSensor):
    """Fake F/T sensor: reads ``wrench`` (settable), minus the bias taken by :meth:`zero`."""

    def __init__(self, name: str = "fake_ft", clock: Clock | None = None) -> None:
        super().__init__(name)
        self._clock = clock or WallClock()
        self.wrench = np.zeros(6)
        self._bias = np.zeros(6)

    def read(self) -> Wrench:
        self._check_link()
        self._require_readable()
        return Wrench.from_array(self._clock.now_s(), self.wrench - self._bias, "ft_sensor")

    def zero(self) -> None:
        self._check_link()
        self._require_readable()
        self._bias = np.array(self.wrench, dtype=np.float64)


class FakeCamera(_Disconnectable, RgbdCamera):
    """Fake RGB-D camera: a flat grey scene at ``plane_depth_m``."""

    def __init__(self, name: str = "fake_camera", clock: Clock | None = None, width: int = 320,
                 height: int = 240, plane_depth_m: float = 0.8) -> None:
        super().__init__(name)
        self._clock = clock or WallClock()
        f = width / (2 * np.tan(np.deg2rad(69.4) / 2))  # D435i colour HFOV 69.4 deg
        self._intr = CameraIntrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
        self._depth = np.full((height, width), plane_depth_m, dtype=np.float32)
        self._color = np.full((height, width, 3), 128, dtype=np.uint8)
        self._seq = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    def read(self) -> RgbdFrame:
        self._check_link()
        self._require_readable()
        self._seq += 1
        return RgbdFrame(self._clock.now_s(), self._seq, self._color.copy(), self._depth.copy(), self._intr)
