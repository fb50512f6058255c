"""Simulated UR10 controller: the RTDE (30004), dashboard (29999) and script (30003) ports of a
PolyScope 5.15 e-Series controller, over the physics of :class:`~pdlor.sim_hardware.world.SimWorld`.

Unmodified RTDE clients (SDU's ``ur_rtde``, UR's ``rtde`` module) connect to it as to a robot.
The controller runs a 500 Hz cycle (2 ms): the control-script emulator reads the input
registers and commands the simulated arm, the world steps 2 ms of physics, and the new state is
published as one snapshot that every RTDE output stream packs (see
:mod:`pdlor.sim_hardware.rtde_server`). The cycle is paced by absolute deadlines in its own
thread (``start()``), or driven by a host that calls :meth:`Ur10Controller.cycle` itself (the
daemon in lock-step, with ``step_physics=False`` if the host steps the world).

State served (all in the UR ``base`` frame, UR units): ``actual_q/qd`` from the physics,
``target_q/qd`` from the arm's motion generator, ``actual_TCP_pose`` = ``T_base_tool0`` times
the TCP offset (``setTcp``) as ``[x, y, z, rx, ry, rz]`` (rotation vector),
``actual_TCP_speed`` from the Jacobian, ``actual_TCP_force`` = the external wrench acting on
the tool, from the simulated F/T sensor, payload-compensated (``setPayload``), zeroed by
``zeroFtSensor``, forces in base axes and torques about the TCP; ``ft_raw_wrench`` = the raw
sensor reading in the sensor frame. Safety: a protective stop of the simulated arm
(``SimArm.protective_stop``, a joint limit, or ``triggerProtectiveStop``) sets
``safety_mode`` 3 and ``safety_status_bits`` bit 2, stops the running program
(``runtime_state`` 1, so the client's next command fails as on a real robot) and is released
by the dashboard's ``unlock protective stop`` (not sooner than ``unlock_delay_s``).

Run on its own: ``pdlor sim ur10 --host 127.0.0.1 --rtde-port 30004 --dashboard-port 29999
--script-port 30003``. Note that SDU's ur_rtde always uses ports 30004/29999/30003: to run
several simulated robots on one machine give each its own loopback address (127.0.0.2, ...).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pdlor.drivers import rtde_codec as rc
from pdlor.drivers.base import Arm, ForceTorqueSensor, Lifecycle, RobotMode, SafetyMode
from pdlor.errors import ConfigError, LimitViolation, SafetyStop
from pdlor.geometry import Pose
from pdlor.kinematics import UR10Kinematics
from pdlor.sim_hardware.rtde_server import RtdeServer, Snapshot
from pdlor.sim_hardware.ur_dashboard import DashboardServer
from pdlor.sim_hardware.ur_script_emulator import (
    ControlScriptEmulator,
    ScriptError,
    ScriptServer,
    matrix_to_pose,
    pose_to_matrix,
    program_kind,
)

if TYPE_CHECKING:
    from pdlor.sim_hardware.world import SimWorld

log = logging.getLogger(__name__)

RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSED = 1, 2, 4
_WATCHDOG_STALL_CYCLES = 10
"""A gap of more than this many cycle periods between two watchdog checks is the controller's
own stall (its process descheduled), not counted against the RTDE client (20 ms at 500 Hz)."""
JOINT_MODE_RUNNING, JOINT_MODE_IDLE, JOINT_MODE_POWER_OFF = 253, 255, 239

# safety_status_bits
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_REDUCED = 1 << 1
SAFETY_BIT_PROTECTIVE_STOPPED = 1 << 2
SAFETY_BIT_EMERGENCY_STOPPED = 1 << 7
SAFETY_BIT_STOPPED_DUE_TO_SAFETY = 1 << 10


@dataclass(frozen=True)
class Ur10ControllerConfig:
    """Simulated controller settings (ports, identity, timing)."""

    host: str = "127.0.0.1"
    """Address all three servers bind to."""
    rtde_port: int = 30004
    """RTDE port (ur_rtde always uses 30004)."""
    dashboard_port: int = 29999
    """Dashboard port; -1 disables the dashboard (ur_rtde's control interface then fails)."""
    script_port: int = 30003
    """Script ("realtime") port that receives programs; -1 disables it."""
    version: str = "5.15.0.0"
    """URControl version answered to RTDE 'v' and the dashboard's PolyscopeVersion."""
    control_hz: float = 500.0
    """Controller cycle rate (e-Series: 500 Hz); RTDE outputs stream at divisors of it."""
    serial_number: str = "20185500001"
    """Answer to 'get serial number' (digits only)."""
    robot_model: str = "UR10"
    """Answer to 'get robot model'."""
    remote_control: bool = True
    """Answer to 'is in remote control'."""
    unlock_delay_s: float = 5.0
    """A protective stop cannot be unlocked sooner than this after it happened (UR: 5 s)."""
    stale_resend_s: float = 0.1
    """If the cycle stalls, RTDE streams resend the last state this often (must stay << 2.5 s)."""
    payload_kg: float = -1.0
    """Payload mass for the F/T gravity compensation; negative: what the world's tool weighs
    beyond the sensor's measurement plane."""
    payload_cog_m: tuple[float, float, float] | None = None
    """Payload centre of gravity in tool0; None: from the world's tool geometry."""

    def __post_init__(self) -> None:
        try:
            rc.ControllerVersion.parse(self.version)
        except ValueError as e:
            raise ConfigError(str(e)) from e
        if not 1.0 <= self.control_hz <= 1000.0:
            raise ConfigError(f"control_hz must be in [1, 1000], got {self.control_hz}")
        if not self.serial_number.isdigit():
            raise ConfigError("serial_number must be digits only (ur_rtde checks)")
        if not 0.0 < self.stale_resend_s < 2.0:
            raise ConfigError("stale_resend_s must be in (0, 2) s")
        for name in ("rtde_port", "dashboard_port", "script_port"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not (v == -1 or 0 <= v <= 65535):
                raise ConfigError(f"{name} must be a TCP port 0..65535 (0: any free one) or -1 (off), got {v!r}")
        if self.rtde_port == -1:
            raise ConfigError("rtde_port cannot be -1: the controller is reached over RTDE")
        if not (math.isfinite(self.unlock_delay_s) and 0.0 <= self.unlock_delay_s <= 3600.0):
            raise ConfigError(f"unlock_delay_s must be in [0, 3600] s, got {self.unlock_delay_s!r}")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (numpy's np.cross costs ~20 us per call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _default_payload(world: SimWorld) -> tuple[float, np.ndarray]:
    """Mass and tool0-frame centre of gravity of everything beyond the F/T measurement plane."""
    cfg = world.config
    g = cfg.tool_geometry
    sensor_h = 2.0 * g.ft_offset_m
    flange_h = g.flange_offset_m - sensor_h
    parts = [(cfg.ft_body_mass_kg, np.array([0.0, 0.0, 1.5 * g.ft_offset_m])),
             (cfg.flange_mass_kg, np.array([0.0, 0.0, g.flange_offset_m - flange_h / 2]))]
    for x, y in g.peg_positions_m:
        parts.append((cfg.peg_mass_kg, np.array([x, y, g.flange_offset_m + g.peg_length_m / 2])))
    m = sum(p[0] for p in parts)
    c = sum(p[0] * p[1] for p in parts) / m
    return m, c


class Ur10Controller:
    """The simulated controller. Give it a :class:`SimWorld` (or an arm, an F/T sensor and
    optionally a stepping callback). ``start()`` opens the ports and, with ``realtime=True``,
    runs the cycle thread; ``stop()`` closes everything (idempotent)."""

    def __init__(self, config: Ur10ControllerConfig | None = None, *, world: SimWorld | None = None,
                 arm: Arm | None = None, ft: ForceTorqueSensor | None = None,
                 step_fn: Callable[[int], object] | None = None, physics_dt_s: float = 0.001,
                 step_physics: bool = True, lock: threading.RLock | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.config = cfg = config or Ur10ControllerConfig()
        self.version = rc.ControllerVersion.parse(cfg.version)
        self.control_hz = float(cfg.control_hz)
        self.dt_s = 1.0 / self.control_hz
        self.polyscope_version = str(self.version)
        self.serial_number = cfg.serial_number
        self.robot_model = cfg.robot_model
        self.remote_control = cfg.remote_control
        if world is not None:
            devs = world.devices()
            arm, ft = devs.arm, devs.ft
            step_fn = world.step
            physics_dt_s = world.physics_dt_s
            lock = world.lock
            clock = world.clock.now_s
            self.kin = UR10Kinematics(tool=world.config.tool_geometry)
            m, c = _default_payload(world)
        else:
            if arm is None:
                raise ConfigError("Ur10Controller needs a world or an arm")
            self.kin = UR10Kinematics()
            m, c = 0.0, np.zeros(3)
        self.world = world
        self.arm: Arm = arm
        self.ft = ft
        self._step_fn = step_fn if step_physics else None
        self._steps_per_cycle = max(1, round(self.dt_s / physics_dt_s))
        self._lock = lock or threading.RLock()
        t0 = time.monotonic()
        self._clock = clock or (lambda: time.monotonic() - t0)
        self.payload_kg = cfg.payload_kg if cfg.payload_kg >= 0.0 else m
        self.payload_cog_m = np.asarray(cfg.payload_cog_m if cfg.payload_cog_m is not None else c, dtype=np.float64)
        self.payload_inertia = np.zeros(6)
        self.gravity_b = np.array([0.0, 0.0, 9.82])
        self._T_tool0_ft = np.eye(4)
        self._T_tool0_ft[2, 3] = self.kin.tool.ft_offset_m
        self._q_min = np.asarray(self.kin.q_min_rad, dtype=np.float64)
        self._q_max = np.asarray(self.kin.q_max_rad, dtype=np.float64)
        self._dq_max = np.asarray(self.kin.dq_max_rad_s, dtype=np.float64)
        try:  # elbow_position: origin of the forearm link (the elbow joint)
            self.kin.frame_id("forearm_link")
            self._elbow_frame = "forearm_link"
        except ConfigError:
            self._elbow_frame = ""

        # registers and inputs (written by RTDE clients under _io_lock)
        self._io_lock = threading.Lock()
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = [False] * 64
        self.other_inputs: dict[str, object] = {
            n: (0.0 if t == "DOUBLE" else (0.0,) * 6 if t == "VECTOR6D" else 0)
            for n, t in rc._INPUT_FIXED.items()
        }
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = [False] * 64
        self.digital_out_bits = 0
        self.analog_out = [0.0, 0.0]
        self.speed_fraction = 1.0

        # controller state
        self.robot_mode = int(RobotMode.RUNNING)
        self.safety_mode = int(SafetyMode.NORMAL)
        self.runtime_state = RUNTIME_STOPPED
        self.program_name = ""
        self.emulator: ControlScriptEmulator | None = None
        self.last_program_error = ""
        self._protective_stop_t = -math.inf
        self._tcp = np.zeros(6)
        self._T_tool0_tcp = np.eye(4)
        self._ft_bias = np.zeros(6)
        self._watchdog: tuple[float, int] | None = None
        self._watchdog_stamp = time.monotonic()
        self._last_check_s: float | None = None
        self.watchdog_stall_s = 0.0
        """Time the controller's own cycle stalled (the process descheduled) while its RTDE
        watchdog was armed: not counted as the client's silence (s, summed)."""
        self.cycle_count = 0
        self._cv = threading.Condition()
        self._snapshot: Snapshot = {}
        self._thread: threading.Thread | None = None
        self._running = False
        self._exec_time_ms = 0.0
        self.rt_priority = 0
        self.cycle_overruns = 0

        self.rtde: RtdeServer | None = None
        self.dashboard: DashboardServer | None = None
        self.script_port: ScriptServer | None = None

        with self._lock:
            for dev in (self.arm, self.ft):
                if dev is not None and dev.lifecycle is not Lifecycle.ACTIVE:
                    dev.activate()
            self._read_state()
            self._publish()

    # ================================================================== lifecycle

    def start(self, realtime: bool = True, rt_priority: int = 0) -> Ur10Controller:
        """Open the ports; with ``realtime`` also run the 500 Hz cycle thread (with
        ``rt_priority`` > 0: as a SCHED_FIFO thread of that priority, Linux, needs privileges)."""
        cfg = self.config
        self.rt_priority = int(rt_priority)
        try:
            self.rtde = RtdeServer(self, cfg.host, cfg.rtde_port, stale_resend_s=cfg.stale_resend_s)
            self.rtde.start()
            if cfg.dashboard_port >= 0:
                self.dashboard = DashboardServer(self, cfg.host, cfg.dashboard_port)
                self.dashboard.start()
            if cfg.script_port >= 0:
                self.script_port = ScriptServer(self.on_program, cfg.host, cfg.script_port)
                self.script_port.start()
        except OSError:
            self.stop()
            raise
        if realtime:
            self._running = True
            self._thread = threading.Thread(target=self._run, name="ur10-controller", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the cycle and close every port. Idempotent."""
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for srv in (self.rtde, self.dashboard, self.script_port):
            if srv is not None:
                srv.stop()
        with self._cv:
            self._cv.notify_all()

    def __enter__(self) -> Ur10Controller:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        prio = self.rt_priority
        if prio > 0:
            try:  # Linux: a TID names one thread; needs CAP_SYS_NICE (root)
                os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(prio))
            except (OSError, AttributeError) as e:
                log.warning("cannot set SCHED_FIFO priority %d for the cycle thread: %s", prio, e)
        period = self.dt_s
        t_next = time.monotonic()
        while self._running:
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            elif delay < -20 * period:
                self.cycle_overruns += 1
                t_next = time.monotonic()
            try:
                self.cycle()
            except Exception:  # noqa: BLE001 - the controller must keep serving
                log.exception("controller cycle failed")

    # ================================================================== the cycle

    def cycle(self) -> None:
        """One controller cycle: script emulator -> physics (2 ms) -> state -> snapshot."""
        t_start = time.perf_counter()
        with self._lock:
            self._check_safety()
            self._check_watchdog()
            emu = self.emulator
            if emu is not None and self.runtime_state == RUNTIME_PLAYING:
                with self._io_lock:
                    in_int = list(self.in_int)
                    in_double = list(self.in_double)
                emu.cycle(in_int, in_double)
            if self._step_fn is not None:
                self._step_fn(self._steps_per_cycle)
            self._read_state()
            self._check_safety()
            self._exec_time_ms = (time.perf_counter() - t_start) * 1e3
            snap = self._publish()
        srv = self.rtde
        if srv is not None:
            srv.on_cycle(snap)

    def _read_state(self) -> None:
        arm = self.arm
        st = arm.read()
        self.t_s = float(self._clock())
        self.q = np.asarray(st.q_rad, dtype=np.float64)
        self.dq = np.asarray(st.dq_rad_s, dtype=np.float64)
        self.T_base_tool0 = st.tcp_pose_b.matrix()
        tq = getattr(arm, "target_q_rad", None)
        self.target_q_now = np.asarray(tq, dtype=np.float64) if tq is not None else self.q.copy()
        tdq = getattr(arm, "target_dq_rad_s", None)
        self.target_dq_now = np.asarray(tdq, dtype=np.float64) if tdq is not None else self.dq.copy()
        self.T_base_tcp = self.T_base_tool0 @ self._T_tool0_tcp
        J = self.kin.jacobian(self.q, "tool0")
        tw = J @ self.dq
        r = self.T_base_tcp[:3, 3] - self.T_base_tool0[:3, 3]
        tw[:3] = tw[:3] + _cross(tw[3:], r)
        self.tcp_speed_b = tw
        # F/T
        if self.ft is not None:
            raw_fn = getattr(self.ft, "raw", None)
            raw = np.asarray(raw_fn() if raw_fn is not None else self.ft.read().as_array(), dtype=np.float64)
        else:
            raw = np.zeros(6)
        self.ft_raw = raw
        T_b_ft = self.T_base_tool0 @ self._T_tool0_ft
        R = T_b_ft[:3, :3]
        w = raw - self._ft_bias - self._gravity_wrench_ft(R)
        f_b = R @ w[:3]
        tau_b = R @ w[3:] + _cross(T_b_ft[:3, 3] - self.T_base_tcp[:3, 3], f_b)
        self.tcp_force_b = np.concatenate([f_b, tau_b])
        arm_safety = getattr(arm, "safety_mode", SafetyMode.NORMAL)
        self._arm_safety = int(arm_safety)

    def _gravity_wrench_ft(self, R_b_ft: np.ndarray) -> np.ndarray:
        """Wrench the payload's weight exerts on the sensor, in the ft_sensor frame."""
        f = R_b_ft.T @ (-self.payload_kg * self.gravity_b)
        c = self.payload_cog_m - self._T_tool0_ft[:3, 3]
        return np.concatenate([f, _cross(c, f)])

    def _check_safety(self) -> None:
        s = getattr(self.arm, "safety_mode", SafetyMode.NORMAL)
        s = int(s)
        if s != self.safety_mode:
            if s == SafetyMode.PROTECTIVE_STOP:
                self._protective_stop_t = time.monotonic()
                reason = getattr(self.arm, "protective_stop_reason", "") or "protective stop"
                log.warning("protective stop: %s", reason)
                self.safety_mode = s
                self.stop_program(f"protective stop: {reason}")
            self.safety_mode = s

    def _check_watchdog(self) -> None:
        """Stop the program when the watchdog's register went unwritten for longer than the
        client's ``setWatchdog`` period. A real controller cycles on a real-time kernel; this
        one is a process that can be descheduled, and when its cycle comes late the client's
        updates may still wait in the socket for the receiver thread. The time the cycle itself
        stalled (more than ``_WATCHDOG_STALL_CYCLES`` periods between checks) is therefore not
        the client's silence: the deadline moves on by it (``watchdog_stall_s``). A client that
        stops writing while the controller cycles trips it as on the real controller."""
        wd = self._watchdog
        now = time.monotonic()
        last, self._last_check_s = self._last_check_s, now
        if wd is not None and self.runtime_state == RUNTIME_PLAYING:
            if last is not None and now - last > _WATCHDOG_STALL_CYCLES * self.dt_s:
                stall = now - last - self.dt_s
                with self._io_lock:
                    self._watchdog_stamp += stall
                self.watchdog_stall_s += stall
                log.debug("controller cycle stalled %.1f ms: not counted by the RTDE watchdog", stall * 1e3)
            silent = now - self._watchdog_stamp
            if silent > wd[0]:
                self.stop_program(f"RTDE watchdog: input_int_register not updated in time ({silent * 1e3:.0f} ms "
                                  f"without an update, limit {wd[0] * 1e3:.0f} ms)")

    def _publish(self) -> Snapshot:
        q = self.q
        sm = self.safety_mode
        bits = 0
        if sm == SafetyMode.NORMAL:
            bits |= SAFETY_BIT_NORMAL
        elif sm == SafetyMode.REDUCED:
            bits |= SAFETY_BIT_NORMAL | SAFETY_BIT_REDUCED
        elif sm == SafetyMode.PROTECTIVE_STOP:
            bits |= SAFETY_BIT_PROTECTIVE_STOPPED | SAFETY_BIT_STOPPED_DUE_TO_SAFETY
        elif sm in (SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP):
            bits |= SAFETY_BIT_EMERGENCY_STOPPED | SAFETY_BIT_STOPPED_DUE_TO_SAFETY
        rm = self.robot_mode
        status = (1 if rm >= RobotMode.POWER_ON else 0) | (2 if self.runtime_state == RUNTIME_PLAYING else 0)
        jm = JOINT_MODE_RUNNING if rm == RobotMode.RUNNING else (
            JOINT_MODE_POWER_OFF if rm <= RobotMode.POWER_OFF else JOINT_MODE_IDLE)
        tcp_pose = tuple(matrix_to_pose(self.T_base_tcp))
        tq = tuple(self.target_q_now)
        z6 = (0.0,) * 6
        zero3 = (0.0, 0.0, 0.0)
        R_tool = self.T_base_tool0[:3, :3]
        acc = tuple(R_tool.T @ self.gravity_b)
        elbow = tuple(self.kin.fk(q, self._elbow_frame)[:3, 3]) if self._elbow_frame else zero3
        tcp_force = tuple(self.tcp_force_b)
        payload = (self.payload_kg, tuple(self.payload_cog_m))
        with self._io_lock:
            in_int = tuple(self.in_int)
            in_double = tuple(self.in_double)
            in_bits = tuple(self.in_bits)
            others = dict(self.other_inputs)
            dout = self.digital_out_bits
            aout = tuple(self.analog_out)
            speed_fraction = self.speed_fraction
        snap: Snapshot = {
            "timestamp": self.t_s,
            "actual_execution_time": self._exec_time_ms,
            "target_execution_time": self.dt_s * 1e3,
            "speed_scaling": 1.0 if rm == RobotMode.RUNNING else 0.0,
            "target_speed_fraction": speed_fraction,
            "actual_momentum": 0.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if rm >= RobotMode.POWER_ON else 0.0,
            "actual_robot_current": 1.5 if rm >= RobotMode.POWER_ON else 0.0,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0,
            "standard_analog_output0": aout[0], "standard_analog_output1": aout[1],
            "io_current": 0.0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_current": 0.0, "tool_temperature": 30.0,
            "tcp_force_scalar": float(np.linalg.norm(self.tcp_force_b[:3])),
            "payload": payload[0], "payload_cog": payload[1],
            "payload_inertia": tuple(self.payload_inertia),
            "joint_position_deviation_ratio": 0.0, "collision_detection_ratio": 0.0,
            "euromap67_24V_voltage": 0.0, "euromap67_24V_current": 0.0,
            "actual_robot_energy_consumed": 0.0, "actual_robot_braking_energy_dissipated": 0.0,
            "target_q": tq, "target_qd": tuple(self.target_dq_now), "target_qdd": z6,
            "target_current": z6, "target_moment": z6,
            "actual_q": tuple(q), "actual_qd": tuple(self.dq),
            "actual_current": z6, "actual_current_window": z6, "actual_current_as_torque": z6,
            "joint_control_output": z6,
            "actual_TCP_pose": tcp_pose, "actual_TCP_speed": tuple(self.tcp_speed_b),
            "actual_TCP_force": tcp_force,
            "target_TCP_pose": tuple(matrix_to_pose(self.fk_tcp(self.target_q_now))),
            "target_TCP_speed": tuple(self.tcp_speed_b),
            "joint_temperatures": (30.0,) * 6, "actual_joint_voltage": (48.0,) * 6,
            "tcp_offset": tuple(self._tcp),
            "ft_raw_wrench": tuple(self.ft_raw),
            "wrench_calc_from_currents": tcp_force,
            "target_base_acceleration": z6, "target_base_wrench": z6,
            "actual_tool_accelerometer": acc, "elbow_position": elbow, "elbow_velocity": zero3,
            "target_gravity": tuple(-self.gravity_b),
            "robot_mode": rm, "safety_mode": sm, "safety_status": sm,
            "tool_output_voltage": 0, "encoder0_raw": 0, "encoder1_raw": 0, "time_scale_source": 0,
            "runtime_state": self.runtime_state, "robot_status_bits": status,
            "safety_status_bits": bits, "analog_io_types": 0, "tool_mode": 0,
            "tool_analog_input_types": 0, "euromap67_input_bits": 0, "euromap67_output_bits": 0,
            "script_control_line": 0,
            "output_bit_registers0_to_31": 0, "output_bit_registers32_to_63": 0,
            "actual_digital_input_bits": 0, "actual_digital_output_bits": dout,
            "actual_configurable_digital_input_bits": 0,
            "actual_configurable_digital_output_bits": (dout >> 8) & 0xFF,
            "control_step": self.cycle_count,
            "joint_mode": (jm,) * 6,
            "tool_output_mode": 0, "tool_digital_output0_mode": 0, "tool_digital_output1_mode": 0,
            "_out_int": tuple(self.out_int), "_out_double": tuple(self.out_double),
            "_out_bits": tuple(self.out_bits),
            "_in_int": in_int, "_in_double": in_double, "_in_bits": in_bits,
        }
        snap.update(others)
        with self._cv:
            self.cycle_count += 1
            snap["_cycle"] = self.cycle_count
            self._snapshot = snap
            self._cv.notify_all()
        return snap

    # ================================================================== RtdeBackend

    def wait_cycle(self, cycle: int, timeout_s: float) -> tuple[Snapshot, bool]:
        with self._cv:
            if self._snapshot["_cycle"] >= cycle:
                return self._snapshot, True
            if timeout_s > 0.0:
                self._cv.wait_for(lambda: self._snapshot["_cycle"] >= cycle or not self._running_or_hosted(),
                                  timeout_s)
            s = self._snapshot
            return s, s["_cycle"] >= cycle

    def _running_or_hosted(self) -> bool:
        return self._running or self._thread is None

    def snapshot(self) -> Snapshot:
        """The latest published state (read-only)."""
        with self._cv:
            return self._snapshot

    def apply_inputs(self, setters: Sequence[tuple[str, int]], values: Sequence[object]) -> None:
        wd = self._watchdog
        with self._io_lock:
            touched: list[str] = []
            for (kind, idx), v in zip(setters, values, strict=True):
                if kind == "int":
                    self.in_int[idx] = v  # type: ignore[assignment]
                    if wd is not None and idx == wd[1]:
                        self._watchdog_stamp = time.monotonic()
                elif kind == "double":
                    self.in_double[idx] = v  # type: ignore[assignment]
                elif kind == "bit":
                    self.in_bits[idx] = bool(v)
                else:
                    name = kind[6:]
                    self.other_inputs[name] = v
                    touched.append(name)
            if touched:
                self._apply_io(touched)

    def _apply_io(self, touched: list[str]) -> None:
        o = self.other_inputs
        for mask_name, value_name, shift in (("standard_digital_output_mask", "standard_digital_output", 0),
                                             ("configurable_digital_output_mask", "configurable_digital_output", 8),
                                             ("tool_digital_output_mask", "tool_digital_output", 16)):
            if mask_name in touched:
                m, v = int(o[mask_name]) << shift, int(o[value_name]) << shift  # type: ignore[call-overload]
                self.digital_out_bits = (self.digital_out_bits & ~m) | (v & m)
        if "standard_analog_output_mask" in touched:
            m = int(o["standard_analog_output_mask"])  # type: ignore[call-overload]
            for i in range(2):
                if m & (1 << i):
                    self.analog_out[i] = float(o[f"standard_analog_output_{i}"])  # type: ignore[arg-type]
        if "speed_slider_mask" in touched and int(o["speed_slider_mask"]) & 1:  # type: ignore[call-overload]
            self.speed_fraction = float(np.clip(o["speed_slider_fraction"], 0.0, 1.0))  # type: ignore[arg-type]

    # ================================================================== programs

    def on_program(self, text: str) -> None:
        """A program arrived on the script port."""
        kind = program_kind(text)
        with self._lock:
            if kind == "sec":
                # A secondary program runs alongside the main program on a real UR (it must not
                # block, and does not stop what runs): so ur_rtde's control script stays running.
                log.warning("script port: secondary program not interpreted; the running program "
                            "is left alone; first line: %r", text.strip().splitlines()[0][:80])
                return
            if kind != "rtde_control":
                log.warning("script port: program not interpreted (only ur_rtde's control script is "
                            "emulated); first line: %r", text.strip().splitlines()[0][:80] if text.strip() else "")
                self.stop_program("another program was sent")
                self.last_program_error = "program not interpreted"
                return
            if self.robot_mode != RobotMode.RUNNING or self.safety_mode != SafetyMode.NORMAL:
                self.last_program_error = (f"cannot start program: robot mode {self.robot_mode}, "
                                           f"safety mode {self.safety_mode}")
                log.warning("script port: %s", self.last_program_error)
                return
            if self.runtime_state != RUNTIME_STOPPED:
                self.stop_program("replaced by a new program")
            self._watchdog = None
            emu = ControlScriptEmulator(self, self._register_offset())
            emu.start()
            self.emulator = emu
            self.runtime_state = RUNTIME_PLAYING
            self.program_name = "rtde_control"
            self.last_program_error = ""
            log.info("control script started (register offset %d)", emu.off)

    def _register_offset(self) -> int:
        """0, or 24 when the newest control client set its recipes up on the upper registers
        (ur_rtde's FLAG_UPPER_RANGE_REGISTERS): the script's command register is the one
        claimed last."""
        if self.rtde is None:
            return 0
        t0 = self.rtde.claimed_at("input_int_register_0")
        t24 = self.rtde.claimed_at("input_int_register_24")
        if t24 is not None and (t0 is None or t24 > t0):
            return 24
        return 0

    def stop_program(self, reason: str) -> None:
        """Stop the running program (runtime_state 1) and bring the arm to rest."""
        with self._lock:
            if self.runtime_state == RUNTIME_STOPPED:
                return
            log.info("program stopped: %s", reason)
            self.runtime_state = RUNTIME_STOPPED
            self.program_name = ""
            emu, self.emulator = self.emulator, None
            if emu is not None:
                self.last_program_error = reason
            self._watchdog = None
            if self.safety_mode == SafetyMode.NORMAL and self.arm.lifecycle is Lifecycle.ACTIVE:
                try:
                    self.arm.stop(4.0)
                except (SafetyStop, LimitViolation):
                    pass

    @property
    def program_running(self) -> bool:
        return self.runtime_state == RUNTIME_PLAYING

    # ================================================================== dashboard backend

    def dashboard_stop(self) -> bool:
        self.stop_program("dashboard stop")
        return True

    def dashboard_pause(self) -> bool:
        with self._lock:
            if self.runtime_state != RUNTIME_PLAYING:
                return False
            self.runtime_state = RUNTIME_PAUSED
            try:
                self.arm.stop(4.0)
            except (SafetyStop, LimitViolation):
                pass
            return True

    def dashboard_play(self) -> bool:
        with self._lock:
            if self.runtime_state == RUNTIME_PAUSED and self.emulator is not None and self.safety_mode == 1:
                self.runtime_state = RUNTIME_PLAYING
                return True
            return False  # no loaded program to start

    def power_on(self) -> bool:
        with self._lock:
            if self.robot_mode == RobotMode.POWER_OFF:
                self.robot_mode = int(RobotMode.IDLE)
            return True

    def power_off(self) -> bool:
        with self._lock:
            self.stop_program("power off")
            self.robot_mode = int(RobotMode.POWER_OFF)
            return True

    def brake_release(self) -> bool:
        with self._lock:
            if self.robot_mode == RobotMode.POWER_OFF:
                return False
            self.robot_mode = int(RobotMode.RUNNING)
            return True

    def unlock_protective_stop(self) -> tuple[bool, str]:
        with self._lock:
            if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
                return True, ""
            if time.monotonic() - self._protective_stop_t < self.config.unlock_delay_s:
                return False, ("Cannot unlock protective stop until 5s after occurrence. "
                               "Always inspect cause of protective stop before unlocking")
            reset = getattr(self.arm, "reset_protective_stop", None)
            if reset is not None:
                reset()
            else:
                self.arm.safety_mode = SafetyMode.NORMAL  # type: ignore[attr-defined, misc]
            self.safety_mode = int(SafetyMode.NORMAL)
            return True, ""

    def restart_safety(self) -> bool:
        with self._lock:
            self._protective_stop_t = -math.inf
            self.unlock_protective_stop()
            self.stop_program("restart safety")
            self.robot_mode = int(RobotMode.POWER_OFF)
            return True

    # ================================================================== for the emulator and tests

    def protective_stop(self, reason: str = "protective stop") -> None:
        """Simulate a protective stop (as a collision or a safety limit would cause)."""
        self.trigger_protective_stop(reason)

    def trigger_protective_stop(self, reason: str) -> None:
        with self._lock:
            ps = getattr(self.arm, "protective_stop", None)
            if ps is not None:
                ps(reason)
            else:
                self.arm.safety_mode = SafetyMode.PROTECTIVE_STOP  # type: ignore[attr-defined, misc]
            self._check_safety()

    @property
    def target_q(self) -> np.ndarray:
        return self.target_q_now.copy()

    @property
    def tcp_offset(self) -> np.ndarray:
        return self._tcp.copy()

    @property
    def joint_torques(self) -> np.ndarray:
        """UR get_joint_torques: joint torques corrected by what the arm itself needs (gravity,
        dynamics), i.e. the torques due to the external wrench at the TCP: ``J_tcp^T w_ext``
        (N m). In free space about zero."""
        J = self._jacobian_tcp(self.q)
        return J.T @ self.tcp_force_b

    def _jacobian_tcp(self, q: np.ndarray) -> np.ndarray:
        """6x6 Jacobian of the TCP point, ``[linear; angular]`` in base."""
        J = self.kin.jacobian(q, "tool0")
        T = self.kin.fk(q, "tool0")
        r = T[:3, :3] @ self._T_tool0_tcp[:3, 3]
        rx = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        Jt = J.copy()
        Jt[:3] = J[:3] - rx @ J[3:]  # v_tcp = v_tool0 + w x r
        return Jt

    def arm_motion_done(self) -> bool:
        done = getattr(self.arm, "motion_done", None)
        return True if done is None else bool(done)

    def check_joints(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ScriptError(f"joint target not 6 finite values: {q}")
        if not self.joints_within_limits(q):
            raise ScriptError(f"joint target outside the joint limits: {q}")
        return q

    def joints_within_limits(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(np.isfinite(q)) and np.all(q >= self._q_min) and np.all(q <= self._q_max))

    def set_tcp(self, pose: np.ndarray) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise ScriptError(f"setTcp: pose must be 6 finite values, got {pose}")
        self._tcp = pose.copy()
        self._T_tool0_tcp = pose_to_matrix(pose)

    def set_payload(self, mass_kg: float, cog_m: np.ndarray, inertia: np.ndarray | None = None) -> None:
        if not (math.isfinite(mass_kg) and mass_kg >= 0.0) or not np.all(np.isfinite(cog_m)):
            raise ScriptError(f"setPayload: invalid mass {mass_kg} or cog {cog_m}")
        self.payload_kg = float(mass_kg)
        self.payload_cog_m = np.asarray(cog_m, dtype=np.float64).copy()
        if inertia is not None:
            self.payload_inertia = np.asarray(inertia, dtype=np.float64).copy()

    def zero_ft_sensor(self) -> None:
        """UR zero_ftsensor: the current (gravity-compensated) reading becomes the bias."""
        R = (self.T_base_tool0 @ self._T_tool0_ft)[:3, :3]
        self._ft_bias = self.ft_raw - self._gravity_wrench_ft(R)

    def fk_tcp(self, q: np.ndarray) -> np.ndarray:
        """``T_base_tcp`` at ``q``."""
        return self.kin.fk(q, "tool0") @ self._T_tool0_tcp

    def ik_tcp(self, T_base_tcp: np.ndarray, q_near: np.ndarray) -> np.ndarray:
        """Joint positions that put the TCP at ``T_base_tcp``, starting from ``q_near``."""
        T_tool0 = T_base_tcp @ np.linalg.inv(self._T_tool0_tcp)
        q0 = np.asarray(q_near, dtype=np.float64)
        if q0.shape != (6,) or not np.all(np.isfinite(q0)):
            q0 = self.q
        r = self.kin.ik(T_tool0, q0, "tool0", tol_m=1e-7, tol_rad=1e-6)
        if not r.success:
            raise ScriptError(f"Inverse kinematics failed: {r.message}")
        return np.asarray(r.q_rad, dtype=np.float64)

    def move_joint(self, q: np.ndarray, v: float, a: float) -> float:
        """Start a joint move (speed clamped to the joint limits); returns its nominal duration."""
        d = np.abs(q - self.q)
        D = float(np.max(d))
        v = max(float(v), 1e-3)
        a = max(float(a), 1e-3)
        if D > 0.0:
            v = min(v, float(np.min(np.where(d > 0, self._dq_max * D / np.maximum(d, 1e-12), np.inf))) * 0.999)
        self.arm.move_joint(q, v, a)
        return D / v + v / a if D >= v * v / a else 2.0 * math.sqrt(D / a)

    def move_tcp(self, T_base_tcp: np.ndarray, v: float, a: float) -> float:
        """Start a straight-line move of the TCP (tool0 follows); returns a nominal duration."""
        T_tool0 = T_base_tcp @ np.linalg.inv(self._T_tool0_tcp)
        pose = Pose.from_matrix(T_tool0, "base", "tool0")
        v = max(float(v), 1e-4)
        a = max(float(a), 1e-4)
        try:
            self.arm.move_pose(pose, v, a)
        except LimitViolation as e:
            raise ScriptError(f"movel: {e}") from e
        L = float(np.linalg.norm(T_tool0[:3, 3] - self.T_base_tool0[:3, 3]))
        return (L / v + v / a if L >= v * v / a else 2.0 * math.sqrt(L / a)) + 2.0

    def joint_velocity_for_twist(self, q: np.ndarray, twist_b: np.ndarray) -> np.ndarray:
        """Joint velocities that give the TCP the twist ``[v; w]`` (base frame) at ``q``
        (damped least squares, scaled down to the joint speed limits)."""
        Jt = self._jacobian_tcp(q)
        lam2 = 1e-4
        dq = Jt.T @ np.linalg.solve(Jt @ Jt.T + lam2 * np.eye(6), twist_b)
        s = float(np.max(np.abs(dq) / self._dq_max))
        return dq / s if s > 1.0 else dq

    def set_watchdog(self, min_frequency_hz: float, reg_index: int) -> None:
        if not (math.isfinite(min_frequency_hz) and min_frequency_hz > 0.0):
            raise ScriptError(f"setWatchdog: frequency must be > 0, got {min_frequency_hz}")
        self._watchdog = (1.0 / min_frequency_hz, reg_index)
        self._watchdog_stamp = time.monotonic()


# ============================================================================ command line


def main(argv: list[str] | None = None) -> int:
    """``pdlor sim ur10``: a simulated UR10 controller in real time over a fresh SimWorld."""
    p = argparse.ArgumentParser(prog="pdlor sim ur10", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--rtde-port", type=int, default=30004)
    p.add_argument("--dashboard-port", type=int, default=29999, help="-1 disables")
    p.add_argument("--script-port", type=int, default=30003, help="-1 disables")
    p.add_argument("--version", default="5.15.0.0", help="URControl version to claim")
    p.add_argument("--unlock-delay-s", type=float, default=5.0)
    p.add_argument("--duration-s", type=float, default=0.0, help="exit after this long (0: run until signalled)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run the 500 Hz cycle thread as SCHED_FIFO with this priority (Linux, root; 0: off)")
    p.add_argument("--log-level", default="WARNING")
    a = p.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The cycle thread and the stream threads share the GIL; switch often so none waits long.
    sys.setswitchinterval(0.0005)
    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    try:
        cfg = Ur10ControllerConfig(host=a.host, rtde_port=a.rtde_port, dashboard_port=a.dashboard_port,
                                   script_port=a.script_port, version=a.version, unlock_delay_s=a.unlock_delay_s)
        if not (math.isfinite(a.duration_s) and 0.0 <= a.duration_s <= 1e7):
            raise ConfigError(f"--duration-s must be in [0, 1e7] s (0: until signalled), got {a.duration_s!r}")
    except ConfigError as e:
        print(f"pdlor sim ur10: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    with SimWorld(SimWorldConfig()) as world:
        ctrl = Ur10Controller(cfg, world=world)
        try:
            ctrl.start(realtime=True, rt_priority=a.rt_priority)
        except (OSError, OverflowError) as e:
            print(f"pdlor sim ur10: cannot bind: {e}", file=sys.stderr)
            return 1
        print(f"pdlor sim ur10: URControl {cfg.version} on {cfg.host}: RTDE {ctrl.rtde.port}"  # type: ignore[union-attr]
              f", dashboard {cfg.dashboard_port}, script {cfg.script_port}", flush=True)
        try:
            stop.wait(a.duration_s if a.duration_s > 0 else None)
        finally:
            ctrl.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
