"""UR10 over RTDE: the real arm driver, built on SDU's ``ur_rtde`` (``rtde_receive``,
``rtde_control``, ``dashboard_client``).

Lifecycle (see :mod:`pdlor.drivers.base`):

* ``configure()`` opens an ``RTDEReceiveInterface`` (port 30004) streaming at
  ``frequency_hz``; ``read()`` works from then on.
* ``activate()`` opens an ``RTDEControlInterface`` (uploads ur_rtde's control script through
  port 30003, uses the dashboard on 29999) and sets the TCP offset to ``tcp_offset``, so that
  the controller's TCP is known to the driver.
* ``deactivate()`` stops any motion, ends the control script and closes the control link.
* ``shutdown()`` closes everything.

Conventions: joint values in rad, rad/s, rad/s^2; poses are ``T_base_tool0``
(:class:`~pdlor.geometry.Pose`, frame ``base`` = the UR controller base). The controller's
``actual_TCP_pose`` (a UR rotation vector pose of the TCP) is converted to ``tool0`` by removing
the TCP offset the driver set; poses sent to the controller get it added.

Errors: a controller that cannot be reached or went away raises
:class:`~pdlor.errors.NotConnectedError`; a protective or emergency stop raises
:class:`~pdlor.errors.SafetyStop` on every command until :meth:`Ur10RtdeArm.recover` (dashboard
``unlock protective stop`` and a new control script); bad values raise
:class:`~pdlor.errors.LimitViolation` and are never sent.

Note: the ur_rtde constructors hold Python's GIL while they talk to the controller, so the
controller must not be served from the same Python process (run ``pdlor sim ur10`` as its own
process for hardware-in-the-loop work).

ur_rtde always uses ports 30004 (RTDE), 29999 (dashboard) and 30003 (script); only the host is
configurable.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pdlor.drivers.base import (
    Arm,
    ArmLimits,
    ArmState,
    Lifecycle,
    RobotMode,
    SafetyMode,
    check_positive,
    check_vector,
)
from pdlor.errors import (
    ConfigError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    LimitViolation,
    NotConnectedError,
    SafetyStop,
)
from pdlor.geometry import Pose, matrix_to_rotvec, rotvec_to_matrix

log = logging.getLogger(__name__)

UR_JOINT_SPEED_MAX_RAD_S = 3.14
UR_JOINT_ACCEL_MAX_RAD_S2 = 40.0
UR_TOOL_SPEED_MAX_M_S = 3.0
UR_TOOL_ACCEL_MAX_M_S2 = 150.0
UR10_LIMITS = ArmLimits(
    q_min_rad=(-2 * math.pi,) * 6,
    q_max_rad=(2 * math.pi,) * 6,
    dq_max_rad_s=(2.094, 2.094, 3.142, 3.142, 3.142, 3.142),
)


@dataclass(frozen=True)
class Ur10RtdeConfig:
    """Settings of the RTDE arm driver."""

    host: str = "127.0.0.1"
    """Controller address (ports are fixed by ur_rtde: 30004, 29999, 30003)."""
    frequency_hz: float = 500.0
    """RTDE output rate asked for (e-Series: up to 500 Hz, CB3: 125 Hz)."""
    servo_time_s: float = 0.002
    """``t`` of servoJ: how long one servo target is tracked (one control tick)."""
    servo_lookahead_s: float = 0.1
    """servoJ lookahead time (ur_rtde range 0.03..0.2 s): more is smoother and lags more."""
    servo_gain: float = 300.0
    """servoJ proportional gain (ur_rtde range 100..2000)."""
    tcp_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    """TCP in tool0 as UR pose ``[x, y, z, rx, ry, rz]`` (m, rotation vector), set on activate."""
    upper_range_registers: bool = False
    """Use RTDE registers 24..47 (leave 0..23 to a fieldbus/PLC)."""
    stop_on_deactivate_decel_rad_s2: float = 4.0
    """Deceleration of the stop issued on deactivate."""
    watchdog_min_frequency_hz: float = 10.0
    """The controller's RTDE watchdog (ur_rtde ``setWatchdog``), armed on activate: if the
    driver stops writing for longer than ``1 / watchdog_min_frequency_hz`` (its process died or
    hung, the link broke), the controller stops the control script and the arm. Without it a UR
    keeps executing the last command, a speedJ included. Every command feeds it, and so does
    every :meth:`Ur10RtdeArm.read` (the control loop reads each tick). 0 disables it."""
    max_stale_s: float = 0.1
    """:meth:`Ur10RtdeArm.read` raises DeviceTimeoutError once the controller's timestamp has
    not advanced for this long (a stalled controller or link; ur_rtde itself notices only
    after 2.5 s, and served the frozen state meanwhile). 0 disables it. On a shared machine
    that stalls (the HIL configs), allow more."""

    def __post_init__(self) -> None:
        if not 0.0 < self.frequency_hz <= 500.0:
            raise ConfigError(f"frequency_hz must be in (0, 500], got {self.frequency_hz}")
        if not 0.002 <= self.servo_time_s <= 1.0:
            raise ConfigError(f"servo_time_s must be in [0.002, 1], got {self.servo_time_s}")
        if not 0.03 <= self.servo_lookahead_s <= 0.2:
            raise ConfigError(f"servo_lookahead_s must be in [0.03, 0.2], got {self.servo_lookahead_s}")
        if not 100.0 <= self.servo_gain <= 2000.0:
            raise ConfigError(f"servo_gain must be in [100, 2000], got {self.servo_gain}")
        if len(self.tcp_offset) != 6 or not all(math.isfinite(v) for v in self.tcp_offset):
            raise ConfigError(f"tcp_offset must be 6 finite numbers, got {self.tcp_offset}")
        if math.dist(self.tcp_offset[:3], (0.0, 0.0, 0.0)) > 1.0:
            raise ConfigError(f"tcp_offset: the TCP must lie within 1 m of tool0, got {self.tcp_offset[:3]} m")
        st = self.max_stale_s
        if not (math.isfinite(st) and (st == 0.0 or st >= 2.0 / self.frequency_hz)):
            raise ConfigError(f"max_stale_s must be 0 (off) or at least two RTDE periods "
                              f"({2.0 / self.frequency_hz:g} s), got {st}")
        w = self.watchdog_min_frequency_hz
        if not (math.isfinite(w) and (w == 0.0 or 0.0 < w <= self.frequency_hz)):
            raise ConfigError(f"watchdog_min_frequency_hz must be 0 (off) or in (0, frequency_hz = "
                              f"{self.frequency_hz:g}], got {w}")


def _pose_matrix(p: list[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.asarray(p[3:6], dtype=np.float64))
    T[:3, 3] = p[:3]
    return T


def _matrix_pose(T: np.ndarray) -> list[float]:
    return [*T[:3, 3].tolist(), *matrix_to_rotvec(T[:3, :3]).tolist()]


def ur_pose_to_pose(p: list[float] | np.ndarray, frame: str = "base", child: str = "tool0") -> Pose:
    """UR pose ``[x, y, z, rx, ry, rz]`` (m, rotation vector) to a :class:`Pose`."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (6,):
        raise LimitViolation(f"UR pose needs 6 values, got {a.shape}")
    return Pose.from_rotvec(a[:3], a[3:], frame, child)


def pose_to_ur_pose(pose: Pose) -> list[float]:
    """:class:`Pose` to a UR pose ``[x, y, z, rx, ry, rz]``."""
    return [*pose.position_m.tolist(), *pose.rotvec().tolist()]


def _robot_mode(v: int) -> RobotMode:
    try:
        return RobotMode(v)
    except ValueError:
        return RobotMode.DISCONNECTED


def _safety_mode(v: int) -> SafetyMode:
    try:
        return SafetyMode(v)
    except ValueError:
        return SafetyMode.FAULT


_LINK_WAIT_S = 10.0
"""deactivate / shutdown wait at most this long for a running reset (about 6 s at most)."""


class Ur10RtdeArm(Arm):
    """A UR10 (PolyScope 5 / e-Series or CB3) driven over RTDE through ur_rtde."""

    limits = UR10_LIMITS

    def __init__(self, config: Ur10RtdeConfig | None = None, name: str = "ur10") -> None:
        super().__init__(name)
        self.config = config or Ur10RtdeConfig()
        self._rx: Any = None
        self._ctl: Any = None
        self._kick_every_s = (0.25 / self.config.watchdog_min_frequency_hz
                              if self.config.watchdog_min_frequency_hz > 0.0 else math.inf)
        self._last_kick = -math.inf
        self._last_stamp: tuple[float, float] | None = None  # (controller timestamp, monotonic when it changed)
        self._link_lock = threading.Lock()
        """Held by a reset or recover() (its thread) for its whole run, and around the loop
        thread's own watchdog, stop and protective-stop calls: ur_rtde's interfaces are not
        thread-safe. The loop thread never waits for it: it skips or refuses."""
        self._watchdog_armed = False
        self.watchdog_kicks = 0
        self._T_tool0_tcp = _pose_matrix(list(self.config.tcp_offset))
        self._T_tcp_tool0 = np.linalg.inv(self._T_tool0_tcp)

    # ------------------------------------------------------------------ lifecycle

    @staticmethod
    def _modules() -> tuple[Any, Any]:
        try:
            import rtde_control
            import rtde_receive
        except ImportError as e:  # pragma: no cover - ur-rtde is a dependency
            raise DeviceNotAvailableError("ur_rtde is not installed (pip install ur-rtde)") from e
        return rtde_receive, rtde_control

    def _on_configure(self) -> None:
        rtde_receive, _ = self._modules()
        cfg = self.config
        try:
            rx = rtde_receive.RTDEReceiveInterface(cfg.host, cfg.frequency_hz, [], False,
                                                   cfg.upper_range_registers)
        except RuntimeError as e:
            raise NotConnectedError(f"{self.name}: no RTDE connection to {cfg.host}:30004: {e}") from e
        if not rx.isConnected():
            rx.disconnect()
            raise NotConnectedError(f"{self.name}: RTDE connection to {cfg.host} closed during setup")
        self._rx = rx
        self._last_stamp = None

    def _on_activate(self) -> None:
        _, rtde_control = self._modules()
        cfg = self.config
        self._check_safety("activate")
        flags = rtde_control.RTDEControlInterface.Flags
        f = int(flags.FLAG_UPLOAD_SCRIPT)
        if cfg.upper_range_registers:
            f |= int(flags.FLAG_UPPER_RANGE_REGISTERS)
        try:
            ctl = rtde_control.RTDEControlInterface(cfg.host, cfg.frequency_hz, f)
        except RuntimeError as e:
            self._check_safety("activate")
            raise NotConnectedError(f"{self.name}: cannot start RTDE control on {cfg.host}: {e}") from e
        self._ctl = ctl
        if not self._call(ctl.setTcp, list(cfg.tcp_offset)):
            try:
                self._fail("setTcp")
            finally:
                # Not active: release the control link (it holds the controller's input
                # registers: the next activate was refused with "registers already in use").
                self._ctl = None
                try:
                    ctl.disconnect()
                except RuntimeError:
                    pass
        self._watchdog_armed = False  # armed by the first read or command (the loop may start later)

    def _feed_watchdog(self) -> None:
        """Arm the controller's watchdog on the first call after activate (or recover) that
        finds the control script running, then kick it at four times its minimum rate (a no-op
        in between). Never raises: a read must not fail because of the watchdog."""
        ctl = self._ctl
        if ctl is None or self._kick_every_s == math.inf:
            return
        now = time.monotonic()
        if self._watchdog_armed and now - self._last_kick < self._kick_every_s:
            return
        if not self._link_lock.acquire(blocking=False):
            return  # a reset began meanwhile: its thread owns the link
        self._last_kick = now
        try:
            ctl = self._ctl
            if ctl is None:
                return
            if not ctl.isProgramRunning():
                return  # no script (stopped, protective stop): nothing to guard
            if not self._watchdog_armed:
                f = self.config.watchdog_min_frequency_hz
                self._watchdog_armed = bool(ctl.setWatchdog(f))
                if not self._watchdog_armed:
                    log.warning("%s: the controller did not take setWatchdog(%g Hz)", self.name, f)
            else:
                ctl.kickWatchdog()
                self.watchdog_kicks += 1
        except RuntimeError as e:  # the link broke: the next command says so
            log.debug("%s: watchdog: %s", self.name, e)
        finally:
            self._link_lock.release()

    def _take_link(self, op: str) -> bool:
        """Wait for a running reset to let go of the link (it takes up to ~6 s); True when
        taken (release it), False after ``_LINK_WAIT_S``: ``op`` goes on regardless."""
        if self._link_lock.acquire(timeout=_LINK_WAIT_S):
            return True
        log.warning("%s: %s: a reset still holds the control link after %g s; going on", self.name, op,
                    _LINK_WAIT_S)
        return False

    def _on_deactivate(self) -> None:
        held = self._take_link("deactivate")
        try:
            ctl, self._ctl = self._ctl, None
            if ctl is None:
                return
            try:
                if ctl.isConnected() and ctl.isProgramRunning():
                    ctl.stopJ(self.config.stop_on_deactivate_decel_rad_s2, False)
                    ctl.stopScript()
            except RuntimeError:
                pass
            finally:
                ctl.disconnect()
        finally:
            if held:
                self._link_lock.release()

    def _on_shutdown(self) -> None:
        held = self._take_link("shutdown")
        try:
            if self._ctl is not None:
                self._ctl.disconnect()
                self._ctl = None
            rx, self._rx = self._rx, None
            if rx is not None:
                rx.disconnect()
        finally:
            if held:
                self._link_lock.release()

    # ------------------------------------------------------------------ state

    def _receiver(self) -> Any:
        rx = self._rx
        if rx is None or not rx.isConnected():
            raise NotConnectedError(f"{self.name}: RTDE connection to {self.config.host} lost")
        return rx

    def read(self) -> ArmState:
        """Latest state from the RTDE stream; ``tcp_pose_b`` is ``T_base_tool0``."""
        self._require_readable()
        rx = self._receiver()
        stamp = float(rx.getTimestamp())
        self._check_fresh(stamp)
        self._feed_watchdog()
        T_tcp = _pose_matrix(rx.getActualTCPPose())
        pose = Pose.from_matrix(T_tcp @ self._T_tcp_tool0, "base", "tool0")
        return ArmState(
            stamp_s=stamp,
            q_rad=np.asarray(rx.getActualQ(), dtype=np.float64),
            dq_rad_s=np.asarray(rx.getActualQd(), dtype=np.float64),
            tcp_pose_b=pose,
            robot_mode=_robot_mode(rx.getRobotMode()),
            safety_mode=_safety_mode(rx.getSafetyMode()),
            target_q_rad=np.asarray(rx.getTargetQ(), dtype=np.float64),  # what the drives hold (UR target_q)
        )

    def _check_fresh(self, stamp: float) -> None:
        now = time.monotonic()
        last = self._last_stamp
        if last is None or stamp != last[0]:
            self._last_stamp = (stamp, now)
            return
        limit = self.config.max_stale_s
        if limit > 0.0 and now - last[1] > limit:
            raise DeviceTimeoutError(f"{self.name}: no new RTDE state from {self.config.host} for "
                                     f"{now - last[1]:.3f} s (max_stale_s {limit:g}): controller or link stalled")

    def read_tcp_wrench_b(self) -> np.ndarray:
        """``actual_TCP_force``: external wrench at the TCP, base axes, ``[N, N, N, Nm, Nm, Nm]``."""
        self._require_readable()
        return np.asarray(self._receiver().getActualTCPForce(), dtype=np.float64)

    # ------------------------------------------------------------------ commands

    def _check_safety(self, op: str) -> None:
        rx = self._receiver()
        if rx.isProtectiveStopped():
            raise SafetyStop(f"{self.name}: {op} refused: protective stop")
        if rx.isEmergencyStopped():
            raise SafetyStop(f"{self.name}: {op} refused: emergency stop")

    def _controller(self, op: str) -> Any:
        self._require_active(op)
        self._check_safety(op)
        ctl = self._ctl
        if ctl is None or not ctl.isConnected():
            raise NotConnectedError(f"{self.name}: RTDE control connection to {self.config.host} lost")
        if not self._watchdog_armed:
            self._feed_watchdog()
        return ctl

    @staticmethod
    def _call(fn: Any, *args: Any) -> bool:
        try:
            r = fn(*args)
        except (ValueError, TypeError) as e:  # ur_rtde range checks (invalid_argument/range_error)
            raise LimitViolation(str(e)) from e
        return True if r is None else bool(r)

    def _fail(self, op: str) -> None:
        """A command returned False: say why, with the most specific error."""
        self._check_safety(op)
        ctl = self._ctl
        if ctl is None or not ctl.isConnected():
            raise NotConnectedError(f"{self.name}: {op}: RTDE control connection lost")
        if not ctl.isProgramRunning():
            raise NotConnectedError(f"{self.name}: {op}: the control script is not running on the controller")
        raise NotConnectedError(f"{self.name}: {op}: the controller did not accept the command")

    def _check_q(self, name: str, q: object) -> list[float]:
        a = check_vector(name, q)
        lo, hi = np.asarray(self.limits.q_min_rad), np.asarray(self.limits.q_max_rad)
        if np.any(a < lo) or np.any(a > hi):
            raise LimitViolation(f"{self.name}: {name} outside the joint limits: {a}")
        return a.tolist()

    def servo_joint(self, q_rad: np.ndarray) -> None:
        """servoJ to ``q_rad`` for ``servo_time_s`` with the configured lookahead and gain."""
        ctl = self._controller("servo_joint")
        q = self._check_q("q_rad", q_rad)
        c = self.config
        if not self._call(ctl.servoJ, q, 0.0, 0.0, c.servo_time_s, c.servo_lookahead_s, c.servo_gain):
            self._fail("servo_joint")

    def speed_joint(self, dq_rad_s: np.ndarray, accel_rad_s2: float = 1.4) -> None:
        ctl = self._controller("speed_joint")
        dq = check_vector("dq_rad_s", dq_rad_s)
        a = check_positive("accel_rad_s2", accel_rad_s2)
        if np.any(np.abs(dq) > np.asarray(self.limits.dq_max_rad_s)):
            raise LimitViolation(f"{self.name}: dq_rad_s exceeds the joint speed limits: {dq}")
        if a > UR_JOINT_ACCEL_MAX_RAD_S2:
            raise LimitViolation(f"{self.name}: accel_rad_s2 {a} > {UR_JOINT_ACCEL_MAX_RAD_S2}")
        if not self._call(ctl.speedJ, dq.tolist(), a, 0.0):
            self._fail("speed_joint")

    def move_joint(self, q_rad: np.ndarray, speed_rad_s: float = 1.05, accel_rad_s2: float = 1.4) -> None:
        """Start moveJ (asynchronous: returns at once, progress shows in :meth:`read`)."""
        ctl = self._controller("move_joint")
        q = self._check_q("q_rad", q_rad)
        v = check_positive("speed_rad_s", speed_rad_s)
        a = check_positive("accel_rad_s2", accel_rad_s2)
        if v > UR_JOINT_SPEED_MAX_RAD_S or a > UR_JOINT_ACCEL_MAX_RAD_S2:
            raise LimitViolation(f"{self.name}: move_joint speed {v} / accel {a} above the UR maxima")
        if not self._call(ctl.moveJ, q, v, a, True):
            self._fail("move_joint")

    def move_pose(self, pose_b: Pose, speed_m_s: float = 0.25, accel_m_s2: float = 1.2) -> None:
        """Start moveL of tool0 to ``pose_b`` (``T_base_tool0``), asynchronous. The controller's
        IK is asked first: an unreachable pose raises LimitViolation and nothing moves."""
        ctl = self._controller("move_pose")
        if not isinstance(pose_b, Pose) or pose_b.frame != "base" or pose_b.child != "tool0":
            raise LimitViolation(f"{self.name}: move_pose needs a Pose T_base_tool0, got {pose_b!r}")
        v = check_positive("speed_m_s", speed_m_s)
        a = check_positive("accel_m_s2", accel_m_s2)
        if v > UR_TOOL_SPEED_MAX_M_S or a > UR_TOOL_ACCEL_MAX_M_S2:
            raise LimitViolation(f"{self.name}: move_pose speed {v} / accel {a} above the UR maxima")
        target = _matrix_pose(pose_b.matrix() @ self._T_tool0_tcp)
        if not self._call(ctl.getInverseKinematicsHasSolution, target):
            self._check_safety("move_pose")
            raise LimitViolation(f"{self.name}: move_pose target unreachable: {pose_b.as_array()}")
        if not self._call(ctl.moveL, target, v, a, True):
            self._fail("move_pose")

    def stop(self, decel_rad_s2: float = 2.0) -> None:
        """stopJ (asynchronous). Without an active control link there is nothing to stop.
        During a reset (another thread owns the link, ur_rtde is not thread-safe; the arm is
        stopped anyway) NotConnectedError."""
        self._require_readable()
        a = check_positive("decel_rad_s2", decel_rad_s2)
        if not self._link_lock.acquire(blocking=False):
            raise NotConnectedError(f"{self.name}: stop: a reset owns the control link")
        try:
            ctl = self._ctl
            if ctl is None:
                return
            self._receiver()
            if not ctl.isConnected():
                raise NotConnectedError(f"{self.name}: RTDE control connection lost")
            if ctl.isProgramRunning():
                self._call(ctl.stopJ, a, True)
        finally:
            self._link_lock.release()

    # ------------------------------------------------------------------ recovery

    def protective_stop(self, reason: str = "protective stop") -> None:
        """Put the controller into a protective stop (ur_rtde ``triggerProtectiveStop``): the
        UR's own safety system halts the arm and refuses motion until :meth:`recover`. This is
        how the daemon's safety supervisor makes its trips show in the arm's safety mode, as on
        :class:`~pdlor.sim_hardware.devices.SimArm`. Without a control link (inactive, or the
        controller gone) the arm cannot be commanded anyway: NotConnectedError."""
        self._require_readable()
        if not self._link_lock.acquire(blocking=False):
            # a reset is re-establishing the link (its thread owns it); the daemon's reset
            # ends by stopping the arm again when the cause persists
            raise NotConnectedError(f"{self.name}: protective stop ({reason}): a reset owns the control link")
        try:
            ctl = self._ctl
            if ctl is None or not ctl.isConnected():
                raise NotConnectedError(f"{self.name}: protective stop ({reason}): no RTDE control link")
            if self._receiver().isProtectiveStopped():
                return  # already stopped (a second trip while latched)
            if not self._call(ctl.triggerProtectiveStop):
                raise SafetyStop(f"{self.name}: the controller did not take the protective stop ({reason})")
        finally:
            self._link_lock.release()

    def reset_protective_stop(self) -> None:
        """The daemon's reset: first a new RTDE link if the old one is gone (the controller
        restarted); then :meth:`recover` when the controller is protective-stopped; a new
        control script when the controller stopped ours without a protective stop (its RTDE
        watchdog, after the driver went quiet for longer than it allows); nothing otherwise.
        Blocks for up to about 6 s (dashboard round trip, new control script), so the daemon
        calls it off its control thread; while it runs, the loop's reads keep off the control link
        (ur_rtde's interface is not thread-safe: a read arming the new link's watchdog while
        setTcp waited for the controller hung the reset for good)."""
        with self._link_lock:
            if self._rx is None or not self._rx.isConnected():
                self._reconnect()
            if self._receiver().isProtectiveStopped():
                self._require_active("recover")
                self._recover()
                return
            ctl = self._ctl
            if self.lifecycle is Lifecycle.ACTIVE and ctl is not None and ctl.isConnected() \
                    and not ctl.isProgramRunning():
                self._restart_script()

    def _reconnect(self) -> None:
        """The RTDE link is gone (the controller restarted, a cable): ur_rtde does not reconnect
        by itself, so both interfaces are built anew, as configure() and (when active)
        activate() build them. Raises NotConnectedError while the controller is unreachable."""
        if self.lifecycle not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            raise NotConnectedError(f"{self.name}: RTDE connection to {self.config.host} lost")
        for old in (self._ctl, self._rx):
            if old is not None:
                try:
                    old.disconnect()
                except RuntimeError:
                    pass
        self._ctl = self._rx = None
        self._on_configure()
        log.info("%s: RTDE connection to %s restored", self.name, self.config.host)
        if self.lifecycle is Lifecycle.ACTIVE:
            self._on_activate()

    def recover(self) -> None:
        """After a protective stop: unlock it through the dashboard and restart the control
        script. Raises SafetyStop if the controller refuses (e.g. within 5 s of the stop)."""
        self._require_active("recover")
        with self._link_lock:  # the loop's reads keep off the control link meanwhile
            self._recover()

    def _recover(self) -> None:
        import dashboard_client

        dash = dashboard_client.DashboardClient(self.config.host)
        try:
            dash.connect()
            dash.unlockProtectiveStop()
        except RuntimeError as e:
            raise SafetyStop(f"{self.name}: unlock protective stop refused: {e}") from e
        finally:
            try:
                dash.disconnect()
            except RuntimeError:
                pass
        t_end = time.monotonic() + 1.0  # the unlock shows in the next RTDE packages
        while self._receiver().isProtectiveStopped() and time.monotonic() < t_end:
            time.sleep(0.005)
        self._check_safety("recover")
        self._restart_script()

    def _restart_script(self) -> None:
        """Send the control script again unless it runs, then the TCP; the watchdog is armed
        again by the next read."""
        ctl = self._ctl
        if ctl is None or not ctl.isConnected():
            raise NotConnectedError(f"{self.name}: RTDE control connection lost")
        if not ctl.isProgramRunning():
            if not ctl.reuploadScript():
                raise NotConnectedError(f"{self.name}: the control script could not be sent")
            # reuploadScript returns once the script is sent; wait for the program to run
            t_end = time.monotonic() + 5.0
            while not ctl.isProgramRunning():
                if time.monotonic() > t_end:
                    raise NotConnectedError(f"{self.name}: the control script did not restart within 5 s")
                time.sleep(0.01)
        self._call(ctl.setTcp, list(self.config.tcp_offset))
        self._watchdog_armed = False  # a new script starts without one: the next read arms it
