"""The control tick: wrench processing -> safety -> controller -> IK -> ruckig -> joint command.

:class:`ControlPipeline` is pure: the caller (the daemon's 500 Hz loop, or a Gymnasium env)
passes the measured arm state, the raw F/T wrench and the time, and sends the returned joint
command (``servoj``-style). It never sleeps, talks to a device or raises inside :meth:`tick`
for expected conditions; those come back in :class:`PipelineOutput` (``status``, ``ik_ok``,
``verdict``).

Modes (:class:`ControlMode`):

* ``POSITION``: ruckig toward a joint target (:meth:`set_joint_target`); no target = hold.
* ``ADMITTANCE``: the variable admittance controller around a reference pose of the
  controlled frame (:meth:`set_target_pose`, :meth:`set_pose_offset`); the reference moves
  toward the target at most ``reference_speed_m_s`` / ``reference_speed_rad_s``.
* ``PD_FORCE``: the PD force baseline (same reference handling).

In the Cartesian modes the commanded pose goes through the IK (warm-started) and ruckig
follows that joint stream (:meth:`JointSmoother.track`) within the UR10's joint speed,
acceleration and jerk limits before it is sent; in POSITION mode ruckig plans to the goal
(:meth:`JointSmoother.update`) within the same limits.

Frames: the controlled frame is ``controlled_frame`` (default ``"flange"``, the peg-carrying
face of the end flange, whose origin is the centre of the peg pattern; ``"peg0"`` or
``"tool0"`` also work). Poses are ``T_base_<controlled_frame>``; the wrench fed to the
controllers is the external wrench at that frame's origin, base-aligned by default
(``wrench.output_axes`` and ``admittance.offset_axes`` must agree).

Switching modes and recovering from the watchdog never make the command jump: the new
reference is the pose of the current *command* (ruckig's state), the controller's offset
starts at zero, and ruckig continues from its own position, velocity and acceleration. A
reset of a protective stop restarts ruckig at rest from what the arm's drives hold
(``target_q``, else the measured joints): an arm with its own protective stop halted by itself,
away from where our braking ended. On a protective stop or an expired watchdog the output is ruckig's braking
cycle (velocity interface, zero target speed), never the controller's; on an IK failure the
last good joint target is held and ``ik_ok`` is False.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from pdlor.config import check_finite_fields
from pdlor.control import _fast
from pdlor.control._fast import all_finite, as_f64
from pdlor.control.admittance import AdmittanceConfig, AdmittanceController
from pdlor.control.pd_force import PdForceConfig, PdForceController
from pdlor.control.safety import SafetyConfig, SafetySupervisor, SafetyVerdict
from pdlor.control.smoothing import (
    MIN_GOAL_ACCEL_RAD_S2,
    MIN_GOAL_SPEED_RAD_S,
    JointSmoother,
    SmootherConfig,
)
from pdlor.control.wrench import WrenchProcessor, WrenchProcessorConfig
from pdlor.errors import ConfigError, LifecycleError, LimitViolation, SafetyStop
from pdlor.geometry import (
    matrix_to_rotvec,
    rotation_angle_rad,
    rotvec_to_matrix,
)


class Kinematics(Protocol):
    def fk(self, q_rad: np.ndarray, frame: str = "tool0") -> np.ndarray: ...

    def ik(self, T_base_target: np.ndarray, q0_rad: np.ndarray, frame: str = "tool0", **kw: float): ...


class ControlMode(enum.Enum):
    POSITION = "position"
    ADMITTANCE = "admittance"
    PD_FORCE = "pd_force"


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the control tick needs (nested tables in TOML)."""

    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    """Variable admittance controller."""
    pd_force: PdForceConfig = field(default_factory=PdForceConfig)
    """PD force baseline."""
    wrench: WrenchProcessorConfig = field(default_factory=WrenchProcessorConfig)
    """Wrench processing (the control point is filled from controlled_frame)."""
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    """Ruckig limits (its dt_s is replaced by control_dt_s)."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    """Safety supervisor limits."""
    control_dt_s: float = 0.002
    """Control period (s)."""
    controlled_frame: str = "flange"
    """Kinematic frame the controllers move: 'flange' (default), 'tool0', 'peg0'..."""
    initial_mode: Literal["position", "admittance", "pd_force"] = "position"
    """Mode at start."""
    reference_speed_m_s: float = 0.05
    """Speed at which the reference follows a new target pose (m/s)."""
    reference_speed_rad_s: float = 0.3
    """Angular speed at which the reference follows a new target pose (rad/s)."""
    ik_max_iter: int = 30
    """IK iterations per tick (warm-started from the last solution; 1-3 are typical)."""
    ik_tol_m: float = 1e-6
    """IK position tolerance (m)."""
    ik_tol_rad: float = 1e-5
    """IK orientation tolerance (rad)."""
    ik_max_jump_rad: float = 0.1
    """An IK solution further than this from the last one (any joint) counts as a failure
    (branch flip near a singularity)."""
    linear_rot_speed_rad_s: float = 1.0
    """A straight-line move's angular speed limit (rad/s; its linear speed comes with each move)."""
    linear_rot_accel_rad_s2: float = 4.0
    """A straight-line move's angular acceleration limit (rad/s^2)."""
    linear_check_step_m: float = 0.005
    """A straight-line move's path is checked (IK, joint limits, workspace) before it starts at
    points this far apart, or :attr:`linear_check_step_rad` of rotation apart, at most
    :data:`LINEAR_CHECK_POINTS_MAX` points; between them each tick's IK checks it again."""
    linear_check_step_rad: float = 0.05
    """See :attr:`linear_check_step_m` (rad)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if not (np.isfinite(self.control_dt_s) and self.control_dt_s > 0):
            raise ConfigError(f"control_dt_s must be > 0, got {self.control_dt_s}")
        if self.admittance.offset_axes != self.wrench.output_axes:
            raise ConfigError("admittance.offset_axes must equal wrench.output_axes")
        if self.pd_force.wrench_axes != self.wrench.output_axes:
            raise ConfigError("pd_force.wrench_axes must equal wrench.output_axes")
        for name in ("reference_speed_m_s", "reference_speed_rad_s", "ik_max_jump_rad", "linear_rot_speed_rad_s",
                     "linear_rot_accel_rad_s2", "linear_check_step_m", "linear_check_step_rad"):
            if not (getattr(self, name) > 0):
                raise ConfigError(f"{name} must be > 0")
        if self.ik_max_iter < 1:
            raise ConfigError("ik_max_iter must be >= 1")


@dataclass(frozen=True)
class PipelineOutput:
    """Result of one tick."""

    q_cmd_rad: np.ndarray | None
    """Joint position command (6,) to send, None if nothing can be sent (no valid state)."""
    dq_cmd_rad_s: np.ndarray | None
    """Joint speed of the command (6,)."""
    mode: ControlMode
    verdict: SafetyVerdict
    T_cmd_b: np.ndarray | None
    """Controller's commanded pose T_base_ctrl (admittance/PD modes, when not stopping)."""
    ik_ok: bool
    """False when IK failed this tick (the last good target is held)."""
    status: str
    """'ok', 'stopping: ...', 'ik_failed: ...', 'target_rejected: ...', 'output_rejected: ...'
    or 'invalid_state: ...'."""
    stiffness: np.ndarray
    """Stiffness K in force (6,): N/m, N*m/rad."""
    wrench_ctrl: np.ndarray | None = None
    """Processed external wrench at the control point (6,)."""


_NAN6 = np.full(6, np.nan)
_NAN6.flags.writeable = False


def _step_toward(T_from: np.ndarray, T_to: np.ndarray, max_m: float, max_rad: float) -> np.ndarray:
    """T_from moved toward T_to by at most max_m and max_rad (base frame)."""
    out = T_to.copy()
    d = T_to[:3, 3] - T_from[:3, 3]
    dx, dy, dz = d.tolist()
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n > max_m:
        out[:3, 3] = T_from[:3, 3] + d * (max_m / n)
    rv = _fast.matrix_to_rotvec(T_to[:3, :3] @ T_from[:3, :3].T)
    rx, ry, rz = rv.tolist()
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th > max_rad:
        out[:3, :3] = _fast.rotvec_to_matrix(rv * (max_rad / th)) @ T_from[:3, :3]
    return out


LINEAR_CHECK_POINTS_MAX = 30
"""At most this many points of a straight-line move are checked before it starts (~60 us each,
in the control loop's thread: a long line's check costs ~2 ms there once; each tick's IK checks
the rest on the way)."""
LINEAR_ACCEL_RAMP_S = 0.02
"""A straight-line move's acceleration ramps up and down in this time (its jerk limit is the
acceleration over it)."""
LINEAR_JOINT_SPEED_FRACTION = 0.8
"""A straight-line move is slowed down where a joint would need more than this fraction of its
speed or acceleration limit, so that ruckig can follow the line."""
MIN_LINEAR_SPEED_M_S = 1e-4
"""Smallest speed a straight-line move may ask for (m/s): 0.1 mm/s. Near the float minimum
ruckig finds no profile for the path parameter."""
MIN_LINEAR_ACCEL_M_S2 = 1e-4
"""Smallest acceleration a straight-line move may ask for (m/s^2)."""
LINEAR_MAX_JUMP_RAD = 0.25
"""Between two checked points of a straight-line move no joint's step may differ from the
step before it by more than this (the first step: from the start), rad: a branch flip or a
singularity on the way."""


class _LinearPath:
    """A straight line of frame ``frame`` from ``T0`` to ``T1`` (base): position interpolated,
    orientation turned about one axis (slerp), one path parameter s in [0, 1] on a jerk-limited rest-to-rest profile
    (ruckig, 1 DoF, computed once): its acceleration ramps in :data:`LINEAR_ACCEL_RAMP_S`, so
    the joint stream ruckig follows has no acceleration steps (a trapezoid's make the follower
    overshoot the speed). Time advances one control period per tick."""

    def __init__(self, T0: np.ndarray, T1: np.ndarray, frame: str) -> None:
        self.frame = frame
        self._p0, self._dp = T0[:3, 3].copy(), T1[:3, 3] - T0[:3, 3]
        self._R0 = T0[:3, :3].copy()
        self._rv = _fast.matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3])  # the turn, in T0's axes
        self._turns = bool(np.any(self._rv != 0.0))
        self.t = 0.0
        self.T = 0.0
        self._traj: Trajectory | None = None

    def set_timing(self, sdot_max: float, sddot_max: float) -> None:
        """Peak ds/dt and d2s/dt2 of the profile (1/s, 1/s^2)."""
        otg, inp, traj = Ruckig(1), InputParameter(1), Trajectory(1)
        inp.current_position, inp.target_position = [0.0], [1.0]
        inp.max_velocity, inp.max_acceleration = [sdot_max], [sddot_max]
        inp.max_jerk = [sddot_max / LINEAR_ACCEL_RAMP_S]
        try:
            ok = otg.calculate(inp, traj) in (Result.Working, Result.Finished)
        except RuckigError:  # limits it cannot plan with
            ok = False
        if not ok or not math.isfinite(traj.duration):
            raise LimitViolation(f"linear move: no profile for ds/dt {sdot_max:g}, d2s/dt2 {sddot_max:g}")
        self._traj, self.T = traj, float(traj.duration)

    def pose_at(self, s: float) -> np.ndarray:
        """The pose at path parameter ``s``: the position interpolated, the orientation turned
        by ``s`` of the turn about its fixed axis (the geodesic, as a slerp)."""
        out = np.eye(4)
        out[:3, 3] = self._p0 + s * self._dp
        out[:3, :3] = self._R0 @ _fast.rotvec_to_matrix(s * self._rv) if self._turns else self._R0
        return out

    def advance(self, dt: float) -> tuple[np.ndarray, bool]:
        """The pose ``dt`` later, and whether that is the end."""
        self.t += dt
        if self._traj is None or self.t >= self.T:
            return self.pose_at(1.0), True
        return self.pose_at(min(1.0, max(0.0, self._traj.at_time(self.t)[0][0]))), False


class ControlPipeline:
    """One control tick per :meth:`tick`; see the module docstring. Not thread-safe."""

    def __init__(self, cfg: PipelineConfig | None, kinematics: Kinematics) -> None:
        self.cfg = cfg or PipelineConfig()
        c = self.cfg
        self.kin = kinematics
        self.frame = c.controlled_frame
        q0 = np.zeros(6)
        try:
            T_b_ft0 = kinematics.fk(q0, "ft_sensor")
            T_b_ctrl0 = kinematics.fk(q0, self.frame)
            T_b_tool0 = kinematics.fk(q0, "tool0")
        except Exception as e:  # unknown frame names
            raise ConfigError(f"controlled_frame {self.frame!r}: {e}") from e
        for f in c.safety.workspace_frames:  # checked here, not on the first tick (which raised)
            try:
                kinematics.fk(q0, f)
            except Exception as e:  # noqa: BLE001 - unknown frame names
                raise ConfigError(f"safety.workspace_frames: {f!r} is not a frame of the arm: {e}") from e
        kcap = np.asarray(c.safety.stiffness_max, dtype=np.float64)
        for name, ac in (("admittance", c.admittance), ("pd_force.lateral", c.pd_force.lateral)):
            # Any action in [0, 1] (the initial one included) maps into [k_min, k_max]: a k_max
            # over the cap would let a policy or the config apply what safety forbids.
            if np.any(np.asarray(ac.k_max, dtype=np.float64) > kcap):
                raise ConfigError(f"{name}.k_max {list(ac.k_max)} exceeds safety.stiffness_max {kcap.tolist()}")
        T_ft_ctrl = np.linalg.inv(T_b_ft0) @ T_b_ctrl0
        self._T_tool0_ctrl = np.linalg.inv(T_b_tool0) @ T_b_ctrl0
        wcfg = dataclasses.replace(
            c.wrench,
            ctrl_position_ft_m=tuple(float(v) for v in T_ft_ctrl[:3, 3]),
            ctrl_rotvec_ft_rad=tuple(float(v) for v in matrix_to_rotvec(T_ft_ctrl[:3, :3])),
        )
        self.wrench = WrenchProcessor(wcfg)
        self.admittance = AdmittanceController(c.admittance)
        self.pd_force = PdForceController(c.pd_force)
        self.smoother = JointSmoother(dataclasses.replace(c.smoother, dt_s=c.control_dt_s))
        self.safety = SafetySupervisor(c.safety, kinematics)
        self._mode = ControlMode(c.initial_mode)
        self._initialized = False
        self._stopping = False
        self._keep_goal = False
        self._q_ik = np.zeros(6)
        self._q_joint_target: np.ndarray | None = None
        self._path: _LinearPath | None = None
        self._q_path = np.zeros(6)
        self._goal = np.eye(4)
        self._last_T_cmd: np.ndarray | None = None
        self._ik_kw = {"tol_m": c.ik_tol_m, "tol_rad": c.ik_tol_rad, "max_iter": c.ik_max_iter}
        # a linear move's joints are taken as they are (finite differences within the limits):
        # a tighter IK keeps its solver noise out of the acceleration and jerk
        self._path_ik_kw = {"tol_m": 1e-9, "tol_rad": 1e-8, "max_iter": c.ik_max_iter}
        # its check before it starts runs in the control loop's thread: reachability, limits
        # and joint rates need no more than 0.1 mm
        self._check_ik_kw = {"tol_m": 1e-4, "tol_rad": 1e-3, "max_iter": c.ik_max_iter}

    # ------------------------------------------------------------------ helpers
    @property
    def mode(self) -> ControlMode:
        return self._mode

    @property
    def controller(self) -> AdmittanceController | PdForceController:
        """The Cartesian controller of the current mode (the admittance one in POSITION)."""
        return self.pd_force if self._mode is ControlMode.PD_FORCE else self.admittance

    @property
    def initialized(self) -> bool:
        return self._initialized

    def _commanded_pose(self) -> np.ndarray:
        return self.kin.fk(self.smoother.position, self.frame)

    def _rereference_from_command(self, keep_goal: bool) -> None:
        """Reference = pose of the current command; offsets zero; ruckig untouched."""
        T = self._commanded_pose()
        self.admittance.reset(T)
        self.pd_force.reset(T)
        self._q_ik = self.smoother.position
        if not keep_goal:
            self._goal = T.copy()

    def feed_watchdog(self, now_s: float) -> None:
        """A fresh client command arrived at now_s."""
        self.safety.feed_watchdog(now_s)

    def _feed(self, now_s: float | None) -> None:
        if now_s is not None:
            self.safety.feed_watchdog(now_s)

    # ------------------------------------------------------------------ commands
    def reset_reference(self, arm_state: object) -> None:
        """(Re)start from the measured arm: ruckig at q (and dq), reference = FK(q), offsets
        zero, no joint target (hold). Raises LimitViolation for a non-finite state."""
        q = np.asarray(arm_state.q_rad, dtype=np.float64)  # type: ignore[attr-defined]
        dq = getattr(arm_state, "dq_rad_s", None)
        dq = np.zeros(6) if dq is None else np.asarray(dq, dtype=np.float64)
        self.smoother.reset(q, dq)
        T = self.kin.fk(q, self.frame)
        self.admittance.reset(T)
        self.pd_force.reset(T)
        self._goal = T.copy()
        self._q_ik = q.copy()
        self._q_joint_target = None
        self._path = None
        self.smoother.set_goal_limits(None, None)
        self.wrench.reset_filter()
        self._initialized = True
        self._stopping = False

    def restore_initial_parameters(self) -> None:
        """The controllers' per-episode parameters back to their configured values: the
        stiffness action (``admittance.initial_action``, ``pd_force.lateral.initial_action``)
        and the PD force set point. An episode reset (``ControlLoop.reset_world``) calls it, so
        that an episode does not run on what the last one set. The mode stays as selected."""
        c = self.cfg
        self.admittance.set_stiffness_action(np.asarray(c.admittance.initial_action, dtype=np.float64))
        self.pd_force.set_stiffness_action(np.asarray(c.pd_force.lateral.initial_action, dtype=np.float64))
        self.pd_force.set_force_setpoint(c.pd_force.force_setpoint_n)

    def select(self, mode: ControlMode | str) -> None:
        """Switch mode without a jump: the new reference is the current commanded pose."""
        mode = ControlMode(mode)
        if mode is self._mode:
            return
        self._mode = mode
        self._q_joint_target = None
        self._path = None
        self.smoother.set_goal_limits(None, None)  # a move's caps end with it (the hold is planned at the limits)
        if self._initialized:
            self._rereference_from_command(keep_goal=False)

    def set_joint_target(self, q_rad: np.ndarray, now_s: float | None = None, speed_rad_s: float | None = None,
                         accel_rad_s2: float | None = None) -> None:
        """POSITION mode target (rad), reached at rest by a jerk-limited, time-synchronised
        joint move. ``speed_rad_s`` / ``accel_rad_s2``: caps on every joint's speed and
        acceleration for this move (UR ``movej``'s v and a: the leading joint reaches them),
        under the smoother's limits; None: those limits (a servo stream). Raises
        LimitViolation (NaN/inf/len/limits/workspace, a cap not > 0) or LifecycleError (other
        mode); nothing is applied then."""
        if self._mode is not ControlMode.POSITION:
            raise LifecycleError(f"set_joint_target needs POSITION mode (now {self._mode.value})")
        q = self.safety.validate_joint_command(q_rad)
        for name, v, lo in (("speed_rad_s", speed_rad_s, MIN_GOAL_SPEED_RAD_S),
                            ("accel_rad_s2", accel_rad_s2, MIN_GOAL_ACCEL_RAD_S2)):
            if v is not None and not (math.isfinite(v) and v >= lo):
                raise LimitViolation(f"{name} must be finite and >= {lo:g}, got {v!r}")
        if self.safety.recovery:
            why = self.safety.recovery_violation(q)
            if why is not None:
                raise SafetyStop(f"joint target refused: {why}")
        self.smoother.set_goal_limits(speed_rad_s, accel_rad_s2)
        self._q_joint_target = q.copy()
        self._path = None
        self._feed(now_s)

    def move_linear(self, T_base_goal: np.ndarray, frame: str, speed_m_s: float, accel_m_s2: float,
                    now_s: float | None = None) -> np.ndarray:
        """POSITION mode: move frame ``frame`` (``tool0``, ``flange``, ``peg0``...) in a straight
        line from the pose of the current command to ``T_base_goal`` (T_base_<frame>), at most
        ``speed_m_s`` / ``accel_m_s2`` along the line and ``linear_rot_speed_rad_s`` /
        ``linear_rot_accel_rad_s2`` in rotation (UR ``movel``), reached at rest, on a
        jerk-limited profile that also keeps every joint under 80 % of its speed and
        acceleration limits. Each tick solves the IK of the next pose on the line and takes it
        exactly where that stays within the smoother's limits (ruckig's stream follower
        otherwise, e.g. while a motion under way is braked into the line).

        Before anything moves the path is checked at points ``linear_check_step_m`` /
        ``linear_check_step_rad`` apart (at most :data:`LINEAR_CHECK_POINTS_MAX`): IK, joint
        limits, the workspace box, no branch flip. A path that fails raises LimitViolation and
        nothing changes; in RECOVERY the goal must reduce the violation (SafetyStop otherwise).
        If a tick's IK fails on the way (between the checked points) the arm brakes and goes
        back to the last good point (the tick's status says ``ik_failed: linear move ...``).
        Returns the joints at the goal."""
        if self._mode is not ControlMode.POSITION:
            raise LifecycleError(f"a linear move needs POSITION mode (now {self._mode.value})")
        if not self._initialized:
            raise LifecycleError("a linear move needs a first tick (no joint state yet)")
        for name, v, lo in (("speed_m_s", speed_m_s, MIN_LINEAR_SPEED_M_S), ("accel_m_s2", accel_m_s2, MIN_LINEAR_ACCEL_M_S2)):
            if not (math.isfinite(v) and v >= lo):
                raise LimitViolation(f"{name} must be finite and >= {lo:g}, got {v!r}")
        T1 = np.asarray(T_base_goal, dtype=np.float64)
        if T1.shape != (4, 4) or not all_finite(T1.ravel()):
            raise LimitViolation("linear move: the goal must be a finite 4x4 matrix")
        names = getattr(self.kin, "frame_names", None)
        if frame in ("base", "camera_color_optical") or (names is not None and frame not in names):
            raise LimitViolation(f"linear move: cannot move frame {frame!r} (an arm frame: tool0, flange, peg0...)")
        c = self.cfg
        q = self.smoother.position
        T0 = self.kin.fk(q, frame)
        L = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        th = rotation_angle_rad(T0[:3, :3], T1[:3, :3])
        n = max(2, math.ceil(max(L / c.linear_check_step_m, th / c.linear_check_step_rad)))
        n = min(n, LINEAR_CHECK_POINTS_MAX)
        path = _LinearPath(T0, T1, frame)
        q_k = q
        steps = []  # joint steps between consecutive checked points
        for k in range(1, n + 1):
            s = k / n
            r = self.kin.ik(path.pose_at(s), q_k, frame, **self._check_ik_kw)
            if not r.success:
                raise LimitViolation(f"linear move unreachable at {100 * s:.0f}% of the path ({r.message})")
            step = r.q_rad - q_k
            # a branch flip or a singularity: the joints' step changes abruptly between points
            turn = step if not steps else step - steps[-1]
            if float(np.max(np.abs(turn))) > LINEAR_MAX_JUMP_RAD:
                raise LimitViolation(f"linear move passes a singularity or a joint flip at {100 * s:.0f}% of the path")
            why = self.safety.joint_command_violation(r.q_rad, None, None)
            if why is not None:
                raise LimitViolation(f"linear move at {100 * s:.0f}% of the path: {why}")
            steps.append(step)
            q_k = r.q_rad
        # the goal's joints to the per-tick IK's tolerance (the check's are within 0.1 mm)
        r = self.kin.ik(T1, q_k, frame, **self._path_ik_kw)
        if not r.success:
            raise LimitViolation(f"linear move: the goal's IK does not converge ({r.message})")
        q_k = r.q_rad
        # Timing: one path parameter s in [0, 1] on a rest-to-rest profile whose peak ds/dt
        # and d2s/dt2 keep the line within speed_m_s / accel_m_s2, the rotation within its
        # limits and every joint within LINEAR_JOINT_SPEED_FRACTION of its speed limit (a
        # fraction of it again in RECOVERY) and of its acceleration limit, from the joint steps
        # between the checked points (near a singularity the joints turn fast: the line slows
        # down there).
        scale = c.safety.recovery_speed_scale if self.safety.recovery else 1.0
        v_lim = LINEAR_JOINT_SPEED_FRACTION * scale * np.asarray(self.smoother.cfg.v_max_rad_s)
        sdot, sddot = math.inf, math.inf
        if L > 0.0:
            sdot, sddot = speed_m_s / L, accel_m_s2 / L
        if th > 0.0:
            sdot = min(sdot, c.linear_rot_speed_rad_s / th)
            sddot = min(sddot, c.linear_rot_accel_rad_s2 / th)
        # A joint's acceleration along the line is q'' sdot^2 + q' sddot (q' = dq/ds, q'' = its
        # change along s): half of the acceleration limit is left to each term.
        a_half = 0.5 * LINEAR_JOINT_SPEED_FRACTION * np.asarray(self.smoother.cfg.a_max_rad_s2)
        d1 = np.asarray(steps) * n  # q' per segment
        rate = np.max(np.abs(d1), axis=0)
        bend = np.max(np.abs(np.diff(d1, axis=0)), axis=0) * n if n > 1 else np.zeros(6)
        k = rate > 0.0
        if np.any(k):
            sdot = min(sdot, float(np.min(v_lim[k] / rate[k])))
            sddot = min(sddot, float(np.min(a_half[k] / rate[k])))
        k = bend > 0.0
        if np.any(k):
            sdot = min(sdot, float(np.sqrt(np.min(a_half[k] / bend[k]))))
        if math.isfinite(sdot):
            path.set_timing(sdot, sddot)
        if self.safety.recovery:
            why = self.safety.recovery_violation(q_k)
            if why is not None:
                raise SafetyStop(f"linear move refused: {why}")
        self.smoother.set_goal_limits(None, None)
        self._q_joint_target = None
        self._path = path
        self._q_path = q.copy()
        self._feed(now_s)
        return q_k.copy()

    @property
    def moving_linear(self) -> bool:
        """A straight-line move is under way."""
        return self._path is not None

    def hold(self, arm_state: object, decel_rad_s2: float | None = None) -> None:
        """Stop where the arm is and hold, in any mode and in RECOVERY too (holding moves
        nothing toward a violation). POSITION: ruckig restarts at the measured state with no
        target and brakes, each joint at most ``decel_rad_s2`` (at least
        MIN_GOAL_ACCEL_RAD_S2; at most the smoother's limits; None: those limits) until the
        next move. ADMITTANCE / PD_FORCE: the reference stops where it is (the compliant
        controller keeps yielding to contact). Joint target and linear path are dropped."""
        if decel_rad_s2 is not None:
            d = float(decel_rad_s2)
            if not math.isfinite(d) or d <= 0.0:
                raise LimitViolation(f"stop: deceleration must be finite and > 0, got {decel_rad_s2!r}")
            decel_rad_s2 = max(d, MIN_GOAL_ACCEL_RAD_S2)
        if self._mode is ControlMode.POSITION:
            self.reset_reference(arm_state)
            self.smoother.set_goal_limits(None, decel_rad_s2)
        else:
            self._q_joint_target = None
            self._path = None
            self._goal = self.controller.reference.copy()

    def set_target_pose(self, T_base: np.ndarray, now_s: float | None = None,
                        frame: str | None = None) -> None:
        """Target of the reference pose for ADMITTANCE/PD_FORCE. ``T_base`` is
        T_base_<controlled_frame>, or T_base_tool0 with ``frame='tool0'``. Raises
        LimitViolation (not a rigid transform, outside the workspace) or LifecycleError."""
        if self._mode is ControlMode.POSITION:
            raise LifecycleError("set_target_pose needs ADMITTANCE or PD_FORCE mode")
        self._refuse_in_recovery("set_target_pose")
        T = np.asarray(T_base, dtype=np.float64)
        if frame is not None and frame != self.frame:
            if frame != "tool0":
                raise LimitViolation(f"set_target_pose: frame must be {self.frame!r} or 'tool0'")
            if T.shape != (4, 4):
                raise LimitViolation("set_target_pose: expected a 4x4 matrix")
            T = T @ self._T_tool0_ctrl
        self._goal = self.safety.validate_pose(T).copy()
        self._feed(now_s)

    def set_pose_offset(self, offset6: np.ndarray, now_s: float | None = None) -> None:
        """Target = current reference displaced by [dp (m); dtheta (rad)] in the admittance's
        offset axes (base-aligned by default)."""
        if self._mode is ControlMode.POSITION:
            raise LifecycleError("set_pose_offset needs ADMITTANCE or PD_FORCE mode")
        self._refuse_in_recovery("set_pose_offset")
        o = np.asarray(offset6, dtype=np.float64)
        if o.shape != (6,) or not np.all(np.isfinite(o)):
            raise LimitViolation(f"pose offset: expected 6 finite values, got {offset6!r}")
        ref = self.controller.reference
        T = np.eye(4)
        dR = rotvec_to_matrix(o[3:])
        if self.cfg.admittance.offset_axes == "base":
            T[:3, :3] = dR @ ref[:3, :3]
            T[:3, 3] = ref[:3, 3] + o[:3]
        else:
            T[:3, :3] = ref[:3, :3] @ dR
            T[:3, 3] = ref[:3, 3] + ref[:3, :3] @ o[:3]
        self._goal = self.safety.validate_pose(T).copy()
        self._feed(now_s)

    def set_stiffness_action(self, a6: np.ndarray, now_s: float | None = None) -> None:
        """Stiffness action in [0, 1]^6 for both Cartesian controllers. Raises LimitViolation
        (NaN/inf/len/range, or a resulting K over safety.stiffness_max); never applied then."""
        a = self.safety.validate_stiffness_action(a6)
        for ac in (self.cfg.admittance, self.cfg.pd_force.lateral):  # each from its own range
            self.safety.validate_stiffness(np.asarray(ac.k_min) + a * (np.asarray(ac.k_max) - np.asarray(ac.k_min)))
        self.admittance.set_stiffness_action(a)
        self.pd_force.set_stiffness_action(a)
        self._feed(now_s)

    def zero_wrench(self, wrench_ft: object, q_rad: np.ndarray) -> None:
        """Take the F/T bias now (no contact!) at joint positions q_rad."""
        w = wrench_ft.as_array() if hasattr(wrench_ft, "as_array") else np.asarray(wrench_ft, float)
        self.wrench.zero(w, self.kin.fk(q_rad, "ft_sensor")[:3, :3])

    def _refuse_in_recovery(self, what: str) -> None:
        if self.safety.recovery:
            raise SafetyStop(f"{what} refused in recovery ({self.safety.reason}): back away with a joint "
                             "or pose move in POSITION mode (the compliant controller keeps yielding to "
                             "the contact meanwhile)")

    def reset_safety(self, allow_recovery: bool = True) -> bool:
        """Clear a latched stop: True when released, to NORMAL or (a force, torque, joint-limit
        or workspace violation persisting, ``allow_recovery``) to RECOVERY; False while another
        cause persists. The next tick re-references from the current command, holding
        position."""
        return self.safety.reset(allow_recovery)

    def _path_target(self) -> tuple[bool, str]:
        """The next point of the linear move: (stream it, status). At the end, or when the IK
        fails, the move becomes a joint goal (reached at rest): the end, or the last good point."""
        path = self._path
        assert path is not None
        T_next, done = path.advance(self.cfg.control_dt_s)
        r = self.kin.ik(T_next, self._q_path, path.frame, **self._path_ik_kw)
        why = None
        if not r.success:
            why = f"ik_failed: linear move at t={path.t:.3f} s of {path.T:.3f} s: {r.message}"
        elif float(np.max(np.abs(r.q_rad - self._q_path))) > self.cfg.ik_max_jump_rad:
            why = "ik_failed: linear move: solution jumped (branch flip or singularity)"
        else:
            v = self.safety.joint_command_violation(r.q_rad, None, None)
            if v is not None:
                why = f"target_rejected: linear move: {v}"
        if why is not None:
            self._path = None
            self._q_joint_target = self._q_path.copy()  # stop on the line, at the last good point
            return False, why
        self._q_path = r.q_rad
        if done:
            self._path = None
            self._q_joint_target = r.q_rad.copy()  # settle at rest on the goal
            return False, "ok"
        return True, "ok"

    # ------------------------------------------------------------------ the tick
    def _out(self, q, dq, verdict, T, ik_ok, status, w) -> PipelineOutput:
        # PipelineOutput(q, dq, mode, verdict, T, ik_ok, status, stiffness, w), without the
        # frozen dataclass's per-field object.__setattr__ (about 1 us a tick)
        out = object.__new__(PipelineOutput)
        d = out.__dict__
        d["q_cmd_rad"] = q
        d["dq_cmd_rad_s"] = dq
        d["mode"] = self._mode
        d["verdict"] = verdict
        d["T_cmd_b"] = T
        d["ik_ok"] = ik_ok
        d["status"] = status
        d["stiffness"] = self.controller.stiffness
        d["wrench_ctrl"] = w
        return out

    def _restart_from_hold(self, arm_state: object, q_meas: np.ndarray) -> None:
        """Released from a protective stop (into NORMAL or RECOVERY, or into the watchdog's
        braking): restart ruckig, at rest, from what the arm's drives hold now (UR target_q;
        the measured q without it), not from our braked command. An arm with its own
        protective stop (a UR) halted by itself and never ran our braking, which ends
        elsewhere: sending it would make the arm jump there, and when a contact stopped the arm
        it lies inside the obstacle (as would the measured, load-sagged q: it would press
        harder). After a watchdog stop the arm ran our braking, so ruckig goes on from it. A
        joint target given since the reset is kept."""
        q_hold = getattr(arm_state, "target_q_rad", None)
        q_hold = None if q_hold is None else np.asarray(q_hold, dtype=np.float64)
        if q_hold is None or q_hold.shape != (6,) or not all_finite(q_hold):
            q_hold = q_meas
        self.smoother.reset(q_hold, np.zeros(6))

    def tick(self, arm_state: object, wrench_ft: object, now_s: float) -> PipelineOutput:
        """One control period. ``arm_state``: an ArmState (q_rad, dq_rad_s, safety_mode);
        ``wrench_ft``: the raw sensor Wrench (or a (6,) array) in the ft_sensor frame."""
        dt = self.cfg.control_dt_s
        q_meas = getattr(arm_state, "q_rad", None)
        q_meas = _NAN6 if q_meas is None else as_f64(q_meas)
        state_ok = q_meas.shape == (6,) and all_finite(q_meas)
        if not self._initialized:
            if not state_ok:
                v = self.safety.check(arm_state, None, now_s)
                return self._out(None, None, v, None, False, "invalid_state: no finite joint state", None)
            self.reset_reference(arm_state)
        # 1. wrench processing
        try:
            w_raw = wrench_ft.as_array() if hasattr(wrench_ft, "as_array") else np.asarray(wrench_ft, float)
        except (TypeError, ValueError):
            w_raw = np.full(6, np.nan)
        w_raw = as_f64(w_raw)
        w_ok = w_raw.shape == (6,) and all_finite(w_raw)
        w_ctrl = None
        if state_ok and w_ok:
            R_base_ft = self.kin.fk(q_meas, "ft_sensor")[:3, :3]
            w_ctrl = self.wrench.process(w_raw, R_base_ft, dt)
            w_check = self.wrench.external_ft
        else:
            w_check = _NAN6
        # 2. safety
        verdict = self.safety.check(arm_state, w_check, now_s)
        if verdict.decelerate:
            if verdict.protective_stop:
                # Never resume an old target after a stop: cleared on every stopped tick (a stop
                # that latches while the watchdog already brakes too), and the goal goes with it.
                self._q_joint_target = None
                self.smoother.set_goal_limits(None, None)
                self._keep_goal = False
            elif not self._stopping:
                self._keep_goal = True  # a watchdog stop from motion: our braking, goal kept
            elif not self._keep_goal and state_ok:
                # Released from a protective stop while the watchdog still brakes (nothing fed
                # it during the stop): restart at rest from what the arm holds, so the braking
                # below holds it there instead of sending it to where our own braking ended.
                self._restart_from_hold(arm_state, q_meas)
            self._path = None  # a line cannot be resumed from where the braking ends
            self._stopping = True
            q, dq = self.smoother.stop_update()
            return self._out(q, dq, verdict, None, True, f"stopping: {verdict.reason}", w_ctrl)
        if self._stopping:
            if (verdict.recovery or not self._keep_goal) and state_ok:
                self._restart_from_hold(arm_state, q_meas)
            self._rereference_from_command(keep_goal=self._keep_goal)
            self._stopping = False
        # RECOVERY runs at reduced joint speed; NORMAL at the configured limits
        self.smoother.set_speed_scale(self.cfg.safety.recovery_speed_scale if verdict.recovery else 1.0)
        # 3. controller + IK
        ik_ok = True
        status = "ok"
        T_cmd = None
        if self._mode is ControlMode.POSITION:
            stream = False
            if self._path is not None:
                stream, status = self._path_target()
                ik_ok = not status.startswith("ik_failed")
            target = self.smoother.position if self._q_joint_target is None else self._q_joint_target
            if stream:
                target = self._q_path
        else:
            ctrl = self.controller
            ref = ctrl.reference
            if not np.array_equal(ref, self._goal):
                ctrl.set_reference(_step_toward(ref, self._goal, self.cfg.reference_speed_m_s * dt,
                                                self.cfg.reference_speed_rad_s * dt))
            T_cmd = ctrl.update(w_ctrl if w_ctrl is not None else np.zeros(6), dt)
            ik = self.kin.ik(T_cmd, self._q_ik, self.frame, **self._ik_kw)
            if not ik.success:
                ik_ok = False
                status = f"ik_failed: {ik.message}"
            elif float(np.max(np.abs(ik.q_rad - self._q_ik))) > self.cfg.ik_max_jump_rad:
                ik_ok = False
                status = "ik_failed: solution jumped (branch flip or singularity)"
            else:
                why = self.safety.joint_command_violation(ik.q_rad, None, None)
                if why is not None:
                    status = f"target_rejected: {why}"
                else:
                    self._q_ik = ik.q_rad
            target = self._q_ik
            stream = True
        # 4. ruckig: v/a/j-limited, a stream follower for the IK output, a goal otherwise; a
        # linear move's point exactly where that stays within the limits
        q_prev = self.smoother.position
        exact = self.smoother.take_exact(target) if stream and self._path is not None else None
        if exact is not None:
            q, dq = exact
        else:
            q, dq = self.smoother.track(target) if stream else self.smoother.update(target)
        why = self.safety.joint_command_violation(q, q_prev, dt, workspace=False)
        if why is not None:
            q, dq = self.smoother.stop_update()
            status = f"output_rejected: {why}"
        self._last_T_cmd = T_cmd
        return self._out(q, dq, verdict, T_cmd, ik_ok, status, w_ctrl)
