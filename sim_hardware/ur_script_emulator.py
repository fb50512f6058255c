"""Emulation of the register protocol that SDU's ur_rtde control script speaks, and the script
port (30003) that receives the script.

No URScript is interpreted. When a program whose first line is ``def rtde_control():`` arrives
on the script port, the controller starts :class:`ControlScriptEmulator`, a Python
re-implementation of that script's command loop as described in shared/specs/rtde.md (3.4,
3.5), written from the description, not from the script:

* ``input_int_register_0`` (+offset) holds the command id, arguments follow in
  ``input_int_register_1..7`` and ``input_double_register_0..17`` (+offset);
* ``output_int_register_0`` is the handshake: 1 = ready for a command, 2 = done;
  ``output_int_register_1`` carries integer answers, ``output_double_register_0..5`` vector
  answers, ``output_int_register_2`` the async progress word (bits 24-30 operation id,
  16-23 write counter, bit 15 running, 0-14 progress = waypoint index);
* real-time commands are processed every cycle they are in the register and answered 1;
  any other command runs once (latched until the client writes 0) and is answered 2 when it
  has finished (blocking moves) or started (asynchronous ones);
* command 255 ends the script (``runtime_state`` back to 1).

The motions run on the simulated arm (``SimArm``): moves and stops through its trapezoid/stop
generators, servo and Cartesian-speed commands through ``servo_joint`` every 2 ms cycle.
Approximations (documented in the README, "UR10 over RTDE", "Approximations"): servoJ's lookahead/gain act as a
first-order set-point filter with time constant ``lookahead_time * 100 / gain``; force mode is
a mass-damper admittance along the selected task-frame axes (see :class:`_ForceMode`); stopL
decelerates in joint space; a command this emulator does not implement stops the script, as
a URScript runtime error would, so the client's call returns False instead of pretending.
"""

from __future__ import annotations

import logging
import math
import re
import socket
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pdlor.errors import LimitViolation, PdlorError, SafetyStop
from pdlor.geometry import matrix_to_rotvec, rotvec_to_matrix
from pdlor.sim_hardware.tcp_server import ThreadedTcpServer

if TYPE_CHECKING:
    from pdlor.sim_hardware.ur10_controller import Ur10Controller

log = logging.getLogger(__name__)

READY = 1
DONE = 2

# Command ids (ur_rtde 1.6.5, shared/specs/rtde.md 3.5)
MOVEJ, MOVEJ_IK, MOVEL, MOVEL_FK = 1, 2, 3, 4
FORCE_MODE, FORCE_MODE_STOP, ZERO_FT_SENSOR = 6, 7, 8
SPEEDJ, SPEEDL, SERVOJ = 9, 10, 11
SPEED_STOP, SERVO_STOP, SET_PAYLOAD = 15, 16, 17
FORCE_MODE_SET_DAMPING, FORCE_MODE_SET_GAIN_SCALING = 20, 21
SERVOL, TOOL_CONTACT, GET_STEP_TIME, GET_ACTUAL_JOINT_POSITIONS_HISTORY = 24, 25, 26, 27
GET_TARGET_WAYPOINT, SET_TCP, GET_INVERSE_KINEMATICS_ARGS, PROTECTIVE_STOP = 28, 29, 30, 31
STOPL, STOPJ, SET_WATCHDOG = 33, 34, 35
IS_POSE_WITHIN_SAFETY_LIMITS, IS_JOINTS_WITHIN_SAFETY_LIMITS = 36, 37
GET_JOINT_TORQUES, POSE_TRANS, GET_TCP_OFFSET = 38, 39, 40
JOG_START, JOG_STOP = 41, 42
GET_FORWARD_KINEMATICS_DEFAULT, GET_FORWARD_KINEMATICS_ARGS = 43, 44
GET_INVERSE_KINEMATICS_DEFAULT, IS_STEADY = 46, 47
GET_TOOL_FLANGE_POSE, SET_GRAVITY = 58, 59
GET_IK_HAS_SOLUTION_DEFAULT, GET_IK_HAS_SOLUTION_ARGS = 60, 61
SET_TARGET_PAYLOAD, GET_TARGET_JOINT_ACCELERATIONS = 65, 69
STOP_SCRIPT = 255

REALTIME_COMMANDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})

COMMAND_NAMES = {
    1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode", 7: "forceModeStop",
    8: "zeroFtSensor", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop",
    16: "servoStop", 17: "setPayload", 18: "teachMode", 19: "endTeachMode",
    20: "forceModeSetDamping", 21: "forceModeSetGainScaling", 24: "servoL", 25: "toolContact",
    26: "getStepTime", 27: "getActualJointPositionsHistory", 28: "getTargetWaypoint",
    29: "setTcp", 30: "getInverseKinematics", 31: "triggerProtectiveStop", 33: "stopL",
    34: "stopJ", 35: "setWatchdog", 36: "isPoseWithinSafetyLimits",
    37: "isJointsWithinSafetyLimits", 38: "getJointTorques", 39: "poseTrans",
    40: "getTCPOffset", 41: "jogStart", 42: "jogStop", 43: "getForwardKinematics",
    44: "getForwardKinematics(q)", 45: "movePath", 46: "getInverseKinematics(default)",
    47: "isSteady", 51: "moveUntilContact", 52: "freedriveMode", 53: "endFreedriveMode",
    54: "getFreedriveStatus", 55: "setExternalForceTorque", 56: "ftRtdeInputEnable",
    57: "enableExternalFtSensor", 58: "getActualToolFlangePose", 59: "setGravity",
    60: "getInverseKinematicsHasSolution", 61: "getInverseKinematicsHasSolution(args)",
    62: "startContactDetection", 63: "stopContactDetection", 64: "readContactDetection",
    65: "setTargetPayload", 66: "directTorque", 67: "getMassMatrix", 68: "getCoriolis",
    69: "getTargetJointAccelerations", 70: "getJacobian", 71: "getJacobianTimeDerivative",
    255: "stopScript",
}

HISTORY_CYCLES = 1000
"""Joint-position history kept for getActualJointPositionsHistory (cycles)."""

MAX_GRAVITY_M_S2 = 100.0
"""Largest gravity vector setGravity accepts (about 10 g). The controller's gravity is what a
mounting angle turns Earth's 9.81 m/s^2 into; anything much larger is a bug in the caller, and
it would go straight into the payload compensation of ``actual_TCP_force`` for every client."""

MAX_PAYLOAD_KG = 100.0
"""Largest payload mass setPayload/setTargetPayload accept: ten times a UR10's rated 10 kg
(UR10e: 12.5 kg), so only absurd values are refused."""

MAX_OFFSET_M = 10.0
"""Largest TCP offset (setTcp) and payload centre of gravity, as a distance from the flange:
several times a UR10's 1.3 m reach, so only absurd values are refused."""


def pose_to_matrix(p: np.ndarray) -> np.ndarray:
    """UR pose ``[x, y, z, rx, ry, rz]`` (rotation vector) to a 4x4 matrix."""
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(p[3:6])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 matrix to a UR pose ``[x, y, z, rx, ry, rz]``."""
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


class ScriptError(PdlorError):
    """What a URScript runtime error would be: the script stops."""


def _finite(name: str, values: np.ndarray | float, *, max_norm: float = math.inf) -> np.ndarray:
    """``values`` as a float array if every one is finite and their norm at most ``max_norm``,
    else a :class:`ScriptError` naming the command: refusing stops the script with that reason
    instead of letting a NaN reach the controller state every client reads."""
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ScriptError(f"{name}: arguments must be finite, got {v}")
    if float(np.linalg.norm(v)) > max_norm:
        raise ScriptError(f"{name}: {v} is larger than {max_norm:g} in norm")
    return v


@dataclass
class _ForceMode:
    """Admittance along the selected axes of the task frame (type 2: frame used as given;
    types 1 and 3 are approximated as type 2).

    ``v_task`` evolves as a virtual mass with per-cycle damping: ``v += (e / m) * dt * gain``,
    ``v *= 1 - damping`` with ``e = wrench_target - wrench_applied`` where the applied wrench
    is minus the measured external wrench at the TCP. Compliant-axis speeds are clipped to the
    limits; non-selected axes do not move."""

    T_base_task: np.ndarray
    selection: np.ndarray
    wrench: np.ndarray
    limits: np.ndarray
    ftype: int
    v_task: np.ndarray
    mass: tuple[float, float] = (5.0, 0.1)
    """Virtual mass (kg) and inertia (kg m^2) of the admittance."""


class ControlScriptEmulator:
    """One running instance of the control script. ``cycle()`` runs once per controller cycle
    (2 ms) with the controller's state; it writes the output registers and commands the arm."""

    def __init__(self, ctrl: Ur10Controller, reg_offset: int = 0) -> None:
        self.ctrl = ctrl
        self.off = int(reg_offset)
        self.executing = False
        self.current_cmd = 0
        self._blocking: tuple[str, float] | None = None
        self._mode = "idle"  # idle | servo | speedj | twist | move
        self._servo_target = np.zeros(6)
        self._servo_filtered = np.zeros(6)
        self._servo_tau = 0.033
        self._speedj_args: tuple | None = None
        self._twist_target = np.zeros(6)
        self._twist = np.zeros(6)
        self._twist_accel = 1.0
        self._q_int = np.zeros(6)
        self._force: _ForceMode | None = None
        self._damping = 0.005
        self._gain_scaling = 1.0
        self._op_id = 0
        self._op_running = False
        self._op_progress = 0
        self._op_counter = 0
        self._op_started_t = 0.0
        self._history: deque[np.ndarray] = deque(maxlen=HISTORY_CYCLES)
        self.commands_seen: dict[int, int] = {}
        """How often each command id started (for tests and diagnostics)."""
        self.last_error = ""

    # ------------------------------------------------------------------ registers

    def _out_int(self, i: int, v: int) -> None:
        self.ctrl.out_int[self.off + i] = int(v)

    def _out_vec(self, v: np.ndarray, start: int = 0) -> None:
        od = self.ctrl.out_double
        for k, x in enumerate(v):
            od[self.off + start + k] = float(x)

    def _write_progress(self) -> None:
        self._op_counter = (self._op_counter + 1) & 0xFF
        word = ((self._op_id & 0x7F) << 24) | (self._op_counter << 16)
        if self._op_running:
            word |= 0x8000 | (self._op_progress & 0x7FFF)
        self._out_int(2, word)

    def start(self) -> None:
        """Script start-up: ready for commands, no async operation running."""
        self._out_int(0, READY)
        self._out_int(1, 0)
        self._write_progress()
        q = self.ctrl.q
        self._servo_target = q.copy()
        self._servo_filtered = q.copy()

    # ------------------------------------------------------------------ the loop

    def cycle(self, in_int: list[int], in_double: list[float]) -> None:
        """One script loop iteration (one controller cycle)."""
        ctrl = self.ctrl
        self._history.append(ctrl.q.copy())
        try:
            self._cycle(in_int, in_double)
        except (ScriptError, LimitViolation) as e:
            self.fail(str(e))
        except SafetyStop as e:
            self.fail(f"safety stop: {e}")
        except Exception as e:  # noqa: BLE001 - a bug in one command must not wedge the script
            # Escaping here would abort the controller cycle every 2 ms with the command
            # latched and never answered; a URScript runtime error stops the script instead.
            name = COMMAND_NAMES.get(self.current_cmd, "?")
            log.exception("control script: unexpected error in command %d (%s)", self.current_cmd, name)
            self.fail(f"internal error in command {self.current_cmd} ({name}): {type(e).__name__}: {e}")

    def fail(self, reason: str) -> None:
        self.last_error = reason
        log.warning("control script stopped: %s", reason)
        self.ctrl.stop_program(reason)

    def _cycle(self, in_int: list[int], in_double: list[float]) -> None:
        o = self.off
        self._update_async_op()
        if self._blocking is not None:
            if self._blocking_done():
                self._blocking = None
                self._out_int(0, DONE)
            self._run_motion()
            return
        cmd = in_int[o]
        args_i = in_int[o + 1: o + 8]
        args_d = np.asarray(in_double[o: o + 18], dtype=np.float64)
        if cmd == 0:
            self.executing = False
            self.current_cmd = 0
            self._out_int(0, READY)
        elif cmd == STOP_SCRIPT:
            self.ctrl.stop_program("stopScript (command 255)")
            return
        elif cmd in REALTIME_COMMANDS:
            self.current_cmd = cmd
            self._realtime(cmd, args_i, args_d)
            self._out_int(0, READY)
        elif not self.executing:
            self.executing = True
            self.current_cmd = cmd
            self.commands_seen[cmd] = self.commands_seen.get(cmd, 0) + 1
            if self._command(cmd, args_i, args_d):
                self._out_int(0, DONE)
        self._run_motion()

    # ------------------------------------------------------------------ async operations

    def _start_op(self) -> None:
        self._op_id = (self._op_id + 1) & 0x7F
        self._op_running = True
        self._op_progress = 0
        self._op_started_t = self.ctrl.t_s
        self._write_progress()

    def _end_op(self) -> None:
        if self._op_running:
            self._op_running = False
            self._write_progress()

    def _update_async_op(self) -> None:
        if self._op_running and self.ctrl.t_s - self._op_started_t > 0.01 and self.ctrl.arm_motion_done():
            self._end_op()

    def _blocking_done(self) -> bool:
        assert self._blocking is not None
        _, deadline = self._blocking
        return self.ctrl.arm_motion_done() or self.ctrl.t_s > deadline

    # ------------------------------------------------------------------ motion generators

    def _leave_streaming_modes(self) -> None:
        self._mode = "idle"
        self._force = None
        self._speedj_args = None
        self._twist[:] = 0.0
        self._twist_target[:] = 0.0

    def _enter_servo(self) -> None:
        if self._mode != "servo":
            q0 = self.ctrl.target_q
            self._servo_filtered = q0.copy()
            self._servo_target = q0.copy()
            self._force = None
            self._mode = "servo"

    def _enter_twist(self) -> None:
        if self._mode != "twist":
            self._q_int = self.ctrl.target_q
            self._twist = np.zeros(6)
            self._mode = "twist"

    def _run_motion(self) -> None:
        ctrl = self.ctrl
        dt = ctrl.dt_s
        if self._mode == "servo":
            k = dt / (self._servo_tau + dt)
            self._servo_filtered = self._servo_filtered + k * (self._servo_target - self._servo_filtered)
            ctrl.arm.servo_joint(self._servo_filtered)
        elif self._mode == "twist":
            xi = self._ramped_twist(dt)
            if self._force is not None:
                xi = xi + self._force_twist(dt)
            dq = ctrl.joint_velocity_for_twist(self._q_int, xi)
            self._q_int = self._q_int + dq * dt
            ctrl.arm.servo_joint(self._q_int)

    def _ramped_twist(self, dt: float) -> np.ndarray:
        d = self._twist_target - self._twist
        n = float(np.max(np.abs(d)))
        lim = self._twist_accel * dt
        if n <= lim:
            self._twist = self._twist_target.copy()
        else:
            self._twist = self._twist + d * (lim / n)
        return self._twist

    def _force_twist(self, dt: float) -> np.ndarray:
        fm = self._force
        assert fm is not None
        R = fm.T_base_task[:3, :3]
        w_ext_b = self.ctrl.tcp_force_b  # external wrench on the tool at the TCP, base frame
        w_ext_t = np.concatenate([R.T @ w_ext_b[:3], R.T @ w_ext_b[3:]])
        e = fm.wrench + w_ext_t  # target applied wrench minus applied (= -external)
        m = np.array([fm.mass[0]] * 3 + [fm.mass[1]] * 3)
        v = fm.v_task + (e / m) * dt * self._gain_scaling
        v *= 1.0 - self._damping
        v = np.where(fm.selection > 0, np.clip(v, -fm.limits, fm.limits), 0.0)
        fm.v_task = v
        return np.concatenate([R @ v[:3], R @ v[3:]])

    # ------------------------------------------------------------------ real-time commands

    def _realtime(self, cmd: int, ai: list[int], ad: np.ndarray) -> None:
        ctrl = self.ctrl
        if cmd == SERVOJ or cmd == SERVOL:
            self._end_op()
            if cmd == SERVOJ:
                q = ctrl.check_joints(ad[0:6])
            else:
                q = ctrl.ik_tcp(pose_to_matrix(ad[0:6]), self._servo_target if self._mode == "servo" else ctrl.q)
            lookahead = float(np.clip(ad[9], 0.03, 0.2))
            gain = float(np.clip(ad[10], 100.0, 2000.0))
            self._enter_servo()
            self._servo_target = q
            self._servo_tau = lookahead * 100.0 / gain
        elif cmd == SPEEDJ:
            self._end_op()
            args = tuple(ad[0:7])
            if self._mode != "speedj" or args != self._speedj_args:
                self._force = None
                self._mode = "speedj"
                self._speedj_args = args
                ctrl.arm.speed_joint(ad[0:6], max(float(ad[6]), 1e-3))
        elif cmd == SPEEDL:
            self._end_op()
            self._enter_twist()
            self._twist_target = ad[0:6].copy()
            self._twist_accel = max(float(ad[6]), 1e-3)
        elif cmd == FORCE_MODE:
            self._set_force_mode(ai, ad)
        elif cmd == GET_STEP_TIME:
            self.ctrl.out_double[self.off] = ctrl.dt_s
        elif cmd == GET_ACTUAL_JOINT_POSITIONS_HISTORY:
            steps = max(0, int(ai[0]))
            h = self._history
            q = h[max(0, len(h) - 1 - steps)] if h else ctrl.q
            self._out_vec(q)
        elif cmd == GET_JOINT_TORQUES:
            self._out_vec(ctrl.joint_torques)
        elif cmd == GET_TOOL_FLANGE_POSE:
            self._out_vec(matrix_to_pose(ctrl.T_base_tool0))
        elif cmd == GET_TARGET_JOINT_ACCELERATIONS:
            self._out_vec(np.zeros(6))
        elif cmd == TOOL_CONTACT:
            self._out_int(1, 0)  # no contact detection model: never reports contact
        else:
            raise ScriptError(f"real-time command {cmd} ({COMMAND_NAMES.get(cmd, '?')}) is not emulated")

    def _set_force_mode(self, ai: list[int], ad: np.ndarray) -> None:
        ftype = int(ai[0])
        sel = np.array(ai[1:7], dtype=np.float64)
        T_task = pose_to_matrix(ad[0:6])
        wrench = ad[6:12].copy()
        limits = np.abs(ad[12:18].copy())
        if ftype not in (1, 2, 3):
            raise ScriptError(f"forceMode: type must be 1, 2 or 3, got {ftype}")
        fm = self._force
        self._enter_twist()
        if fm is None:
            self._force = _ForceMode(T_task, sel, wrench, limits, ftype, np.zeros(6))
        else:
            fm.T_base_task, fm.selection, fm.wrench, fm.limits, fm.ftype = T_task, sel, wrench, limits, ftype

    # ------------------------------------------------------------------ latched commands

    def _command(self, cmd: int, ai: list[int], ad: np.ndarray) -> bool:
        """Start command ``cmd``; True when it is already done (write DONE now)."""
        ctrl = self.ctrl
        if cmd in (MOVEJ, MOVEJ_IK, MOVEL, MOVEL_FK):
            self._leave_streaming_modes()
            self._end_op()
            v, a, asynchronous = float(ad[6]), float(ad[7]), bool(ai[0])
            if cmd in (MOVEJ, MOVEJ_IK):
                q = ctrl.check_joints(ad[0:6]) if cmd == MOVEJ else ctrl.ik_tcp(pose_to_matrix(ad[0:6]), ctrl.q)
                duration = ctrl.move_joint(q, v, a)
            else:
                T = pose_to_matrix(ad[0:6]) if cmd == MOVEL else ctrl.fk_tcp(ctrl.check_joints(ad[0:6]))
                duration = ctrl.move_tcp(T, v, a)
            self._mode = "move"
            if asynchronous:
                self._start_op()
                return True
            self._blocking = ("move", ctrl.t_s + duration + 5.0)
            return False
        if cmd in (STOPJ, STOPL, SPEED_STOP, SERVO_STOP):
            self._leave_streaming_modes()
            self._end_op()
            decel = float(ad[0]) if ad[0] > 0 else 2.0
            ctrl.arm.stop(decel)
            if cmd in (STOPJ, STOPL) and ai[0]:
                return True
            self._blocking = ("stop", ctrl.t_s + 5.0)
            return False
        if cmd == FORCE_MODE_STOP:
            self._force = None
            if self._mode == "twist" and not np.any(self._twist_target):
                ctrl.arm.stop(10.0)
                self._mode = "idle"
            return True
        if cmd == ZERO_FT_SENSOR:
            ctrl.zero_ft_sensor()
            return True
        if cmd == FORCE_MODE_SET_DAMPING:
            self._damping = float(np.clip(ad[0], 0.0, 1.0))
            return True
        if cmd == FORCE_MODE_SET_GAIN_SCALING:
            self._gain_scaling = float(np.clip(ad[0], 0.0, 2.0))
            return True
        if cmd in (SET_PAYLOAD, SET_TARGET_PAYLOAD):
            name = COMMAND_NAMES[cmd]
            mass = float(_finite(name, ad[0]))
            if not 0.0 <= mass <= MAX_PAYLOAD_KG:
                raise ScriptError(f"{name}: mass must be in [0, {MAX_PAYLOAD_KG:g}] kg, got {mass}")
            cog = _finite(name, ad[1:4], max_norm=MAX_OFFSET_M)
            if cmd == SET_PAYLOAD:
                ctrl.set_payload(mass, cog)
            else:
                ctrl.set_payload(mass, cog, _finite(name, ad[4:10]))
            return True
        if cmd == SET_GRAVITY:
            ctrl.gravity_b = _finite("setGravity", ad[0:3], max_norm=MAX_GRAVITY_M_S2).copy()
            return True
        if cmd == SET_TCP:
            _finite("setTcp", ad[0:3], max_norm=MAX_OFFSET_M)
            ctrl.set_tcp(_finite("setTcp", ad[0:6]))
            return True
        if cmd == GET_TCP_OFFSET:
            self._out_vec(ctrl.tcp_offset)
            return True
        if cmd == GET_FORWARD_KINEMATICS_DEFAULT:
            self._out_vec(matrix_to_pose(ctrl.T_base_tcp))
            return True
        if cmd == GET_FORWARD_KINEMATICS_ARGS:
            self._out_vec(matrix_to_pose(ctrl.fk_tcp(ctrl.check_joints(ad[0:6]))))
            return True
        if cmd in (GET_INVERSE_KINEMATICS_DEFAULT, GET_INVERSE_KINEMATICS_ARGS):
            qnear = ctrl.q if cmd == GET_INVERSE_KINEMATICS_DEFAULT else ad[6:12]
            self._out_vec(ctrl.ik_tcp(pose_to_matrix(ad[0:6]), qnear))
            return True
        if cmd in (GET_IK_HAS_SOLUTION_DEFAULT, GET_IK_HAS_SOLUTION_ARGS):
            qnear = ctrl.q if cmd == GET_IK_HAS_SOLUTION_DEFAULT else ad[6:12]
            try:
                ctrl.ik_tcp(pose_to_matrix(ad[0:6]), qnear)
                self._out_int(1, 1)
            except ScriptError:
                self._out_int(1, 0)
            return True
        if cmd == IS_POSE_WITHIN_SAFETY_LIMITS:
            try:
                ctrl.ik_tcp(pose_to_matrix(ad[0:6]), ctrl.q)
                self._out_int(1, 1)
            except ScriptError:
                self._out_int(1, 0)
            return True
        if cmd == IS_JOINTS_WITHIN_SAFETY_LIMITS:
            self._out_int(1, 1 if ctrl.joints_within_limits(ad[0:6]) else 0)
            return True
        if cmd == POSE_TRANS:
            self._out_vec(matrix_to_pose(pose_to_matrix(ad[0:6]) @ pose_to_matrix(ad[6:12])))
            return True
        if cmd == GET_TARGET_WAYPOINT:
            self._out_vec(matrix_to_pose(ctrl.fk_tcp(ctrl.target_q)))
            return True
        if cmd == IS_STEADY:
            self._out_int(1, 1 if ctrl.arm_motion_done() else 0)
            return True
        if cmd == PROTECTIVE_STOP:
            ctrl.trigger_protective_stop("protective stop requested by the RTDE client")
            return True
        if cmd == SET_WATCHDOG:
            ctrl.set_watchdog(float(ad[0]), self.off)
            return True
        if cmd == JOG_START:
            # Checked before int(round(...)): a NaN/inf feature would raise ValueError or
            # OverflowError there, and a NaN speed or acceleration would reach the arm.
            speeds = _finite("jogStart", ad[0:6]).copy()
            feature = int(round(float(_finite("jogStart", ad[6]))))
            acc = max(float(_finite("jogStart", ad[7])), 1e-3)
            if feature == 1:
                R = ctrl.T_base_tcp[:3, :3]
            elif feature == 2:
                R = rotvec_to_matrix(_finite("jogStart", ad[8:14])[3:6])
            else:
                R = np.eye(3)
            self._end_op()
            self._force = None
            self._enter_twist()
            self._twist_target = np.concatenate([R @ speeds[:3], R @ speeds[3:]])
            self._twist_accel = acc
            return True
        if cmd == JOG_STOP:
            self._twist_target = np.zeros(6)
            return True
        raise ScriptError(f"command {cmd} ({COMMAND_NAMES.get(cmd, 'unknown')}) is not emulated")


# ----------------------------------------------------------------------------- script port


MAX_PROGRAM_BYTES = 1 << 20
"""Largest program the script port accepts (1 MiB). The control script ur_rtde 1.6.5 uploads
is 42 163 bytes (measured on this port), so this leaves about 25 times that as headroom, while
it bounds what one connection can make the port buffer. A connection whose program grows past
it is dropped and nothing of it is run."""

_TAIL_PEEK_BYTES = 256
"""A last line without its newline is read for completeness only if it is at most this long
(a closing ``end`` line is short). Longer ones wait for the newline or the quiet time, so a
client trickling one endless line is never re-scanned."""

_SEC_RE = re.compile(r"sec\s+\w+\s*\(\s*\)\s*:")


def program_kind(text: str) -> str:
    """``rtde_control`` for ur_rtde's control script, ``sec`` for a secondary program (first
    statement ``sec name():``), ``other`` for anything else."""
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if s.replace(" ", "").startswith("defrtde_control():"):
            return "rtde_control"
        return "sec" if _SEC_RE.match(s) else "other"
    return "other"


_BLOCK_OPENERS = ("def ", "thread ", "if ", "while ", "for ")


def _block_step(line: str) -> int:
    """+1 for a line that opens a block, -1 for ``end``, 0 otherwise (comments ignored)."""
    s = line.split("#", 1)[0].strip()
    if not s:
        return 0
    if s.endswith(":") and (s.startswith(_BLOCK_OPENERS) or s.startswith("sec ")):
        return 1
    return -1 if s == "end" else 0


def _looks_complete(text: str) -> bool:
    """True when the text is one or more complete top-level ``def``/``sec`` blocks: every block
    opener (``def``, ``thread``, ``if``, ``while``, ``for`` lines ending in ``:``) has its
    ``end``. This reads the block structure only; nothing is interpreted."""
    depth = 0
    opened = False
    for line in text.splitlines():
        step = _block_step(line)
        depth += step
        opened = opened or step > 0
    return opened and depth <= 0 and text.rstrip().endswith("end")


class _ProgramScanner:
    """:func:`_looks_complete` fed one received chunk at a time: each byte is decoded and
    scanned once (complete lines are folded into the block depth; the unfinished last line is
    only peeked at while short), so a program trickled in small pieces costs O(its size), not
    O(size^2) as re-checking the whole buffer on every read would."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._depth = 0
        self._opened = False
        self._ends_with_end = False  # last non-blank complete line ends in "end"
        self._lines_end = 0  # buf[:_lines_end] is folded into the state above
        self._searched = 0  # buf[_lines_end:_searched] holds no newline

    def feed(self, buf: bytearray) -> bool:
        """``buf`` grew (only appended to since the last call or :meth:`reset`); True when it
        now holds a complete program."""
        nl = buf.rfind(b"\n", self._searched)
        self._searched = len(buf)
        if nl >= 0:
            # A newline byte never occurs inside a multi-byte UTF-8 sequence: safe to cut here.
            for line in buf[self._lines_end:nl + 1].decode("utf-8", "replace").splitlines():
                self._fold(line)
            self._lines_end = nl + 1
        depth, opened, ends = self._depth, self._opened, self._ends_with_end
        tail_n = len(buf) - self._lines_end
        if 0 < tail_n <= _TAIL_PEEK_BYTES:
            tail = buf[self._lines_end:].decode("utf-8", "replace")
            for line in tail.splitlines():
                step = _block_step(line)
                depth += step
                opened = opened or step > 0
                if line.strip():
                    ends = line.rstrip().endswith("end")
        elif tail_n > _TAIL_PEEK_BYTES:
            return False  # a long unfinished line: not an "end"; wait for more
        return opened and depth <= 0 and ends

    def _fold(self, line: str) -> None:
        step = _block_step(line)
        self._depth += step
        self._opened = self._opened or step > 0
        if line.strip():
            self._ends_with_end = line.rstrip().endswith("end")


class ScriptServer(ThreadedTcpServer):
    """Port 30003: accepts programs as text. A program is complete as soon as its top-level
    block is closed (see :func:`_looks_complete`), otherwise after ``quiet_s`` without data.
    Nothing is sent back (UR's realtime state stream on this port is not emulated). A program
    larger than :data:`MAX_PROGRAM_BYTES` drops the connection and is not delivered."""

    thread_name = "urscript"

    def __init__(self, on_program: Callable[[str], None], host: str = "127.0.0.1", port: int = 30003,
                 *, quiet_s: float = 0.3, max_program_bytes: int = MAX_PROGRAM_BYTES) -> None:
        super().__init__(host, port)
        self.on_program = on_program
        self.quiet_s = quiet_s
        self.max_program_bytes = int(max_program_bytes)
        self.programs_received = 0
        self.programs_too_large = 0
        """Connections dropped for a program over ``max_program_bytes`` (for tests and diagnostics)."""

    def _deliver(self, buf: bytearray) -> None:
        if buf.strip():
            self.programs_received += 1
            text = buf.decode("utf-8", "replace")
            try:
                self.on_program(text)
            except Exception:  # noqa: BLE001 - never kill the port
                log.exception("script port: program handler failed")
        buf.clear()

    def _serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        buf = bytearray()
        scanner = _ProgramScanner()
        try:
            while self._running:
                sock.settimeout(self.quiet_s if buf else 1.0)
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    if buf:
                        self._deliver(buf)  # no block structure: take what came as one program
                        scanner.reset()
                    continue
                if not data:
                    break
                buf += data
                if len(buf) > self.max_program_bytes:
                    with self._lock:
                        self.programs_too_large += 1
                    log.warning("script port: %s:%d sent more than %d bytes without completing a program; "
                                "dropping the connection, nothing of it is run",
                                addr[0], addr[1], self.max_program_bytes)
                    buf.clear()  # a truncated program is not a program: never deliver it
                    return
                if scanner.feed(buf):
                    self._deliver(buf)
                    scanner.reset()
        except OSError:
            pass
        finally:
            if buf:
                self._deliver(buf)
