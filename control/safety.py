"""Safety supervisor: limits checked every control tick, latched protective stops, watchdog.

Rules evaluated by :meth:`SafetySupervisor.check` (first match gives the reason):

========================================  =============================  ============
condition                                 verdict                        latched
========================================  =============================  ============
emergency_stop() called                   protective stop                yes
robot reports a stop/fault safety mode    protective stop                yes
non-finite joint state or wrench          protective stop                yes
|force| > force_limit_n (vector norm)     protective stop                yes
|torque| > torque_limit_nm (vector norm)  protective stop                yes
q outside [q_min, q_max]                  protective stop                yes
|dq_i| > dq_max_i                         protective stop                yes
a workspace frame outside the base box    protective stop                yes
watchdog: no command for > timeout        decelerate                     no
========================================  =============================  ============

``SafetyVerdict.decelerate`` is True whenever the caller must output the decelerating
command instead of the controller's (a latched stop or an expired watchdog);
``protective_stop`` is True while a stop is latched. :meth:`SafetySupervisor.reset` clears a
latch only if the cause is gone in the latest :meth:`check` (the force is back under the
limit, the arm back in its box...), else it returns False. The watchdog is armed by the first
:meth:`feed_watchdog` and clears by itself on a fresh command.

The wrench given to ``check`` should be the gravity-compensated external wrench at the sensor
(``WrenchProcessor.external_ft``): the limits protect the sensor and the tool, not the payload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pdlor.control._fast import all_finite
from pdlor.errors import ConfigError, LimitViolation

# UR10 (CB3/e-series) joint limits: +-360 deg on every joint; speed 120 deg/s on base and
# shoulder, 180 deg/s on elbow and wrists (UR10 technical specifications).
UR10_Q_MIN_RAD = (-2 * np.pi,) * 6
UR10_Q_MAX_RAD = (2 * np.pi,) * 6
UR10_DQ_MAX_RAD_S = (2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416)

_STOP_SAFETY_MODES = {3, 5, 6, 7, 8, 9}  # PROTECTIVE/SAFEGUARD/SYSTEM_E/ROBOT_E stop, VIOLATION, FAULT

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


class ForwardKinematics(Protocol):
    def fk(self, q_rad: np.ndarray, frame: str = "tool0") -> np.ndarray: ...


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety supervisor (SI units, base frame)."""

    force_limit_n: float = 100.0
    """Protective stop above this external force norm (N)."""
    torque_limit_nm: float = 1.0
    """Protective stop above this external torque norm (N*m); paper: 100 N*cm."""
    watchdog_timeout_s: float = 0.1
    """Decelerate when no command arrived for this long (s)."""
    workspace_min_b_m: Vec3 = (-1.3, -1.3, -0.1)
    """Lower corner of the allowed box for the workspace frames, base frame (m)."""
    workspace_max_b_m: Vec3 = (1.3, 1.3, 1.5)
    """Upper corner of the allowed box for the workspace frames, base frame (m)."""
    workspace_frames: tuple[str, ...] = ("flange",)
    """Kinematic frames whose origins must stay inside the box."""
    q_min_rad: Vec6 = UR10_Q_MIN_RAD
    """Joint position lower limits (rad); UR10 default +-2 pi."""
    q_max_rad: Vec6 = UR10_Q_MAX_RAD
    """Joint position upper limits (rad)."""
    dq_max_rad_s: Vec6 = UR10_DQ_MAX_RAD_S
    """Joint speed limits (rad/s); UR10 default 120/120/180/180/180/180 deg/s."""
    stiffness_max: Vec6 = (10000.0, 10000.0, 10000.0, 200.0, 200.0, 200.0)
    """Highest admittance stiffness accepted: N/m (translation), N*m/rad (rotation)."""

    def __post_init__(self) -> None:
        for name in ("force_limit_n", "torque_limit_nm", "watchdog_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"{name} must be > 0, got {v}")
        lo, hi = np.asarray(self.workspace_min_b_m, float), np.asarray(self.workspace_max_b_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ConfigError("workspace_min_b_m must be below workspace_max_b_m on every axis")
        qlo, qhi = np.asarray(self.q_min_rad, float), np.asarray(self.q_max_rad, float)
        if qlo.shape != (6,) or qhi.shape != (6,) or np.any(qhi <= qlo):
            raise ConfigError("q_min_rad must be below q_max_rad on every joint")
        dq = np.asarray(self.dq_max_rad_s, float)
        if dq.shape != (6,) or np.any(~(dq > 0)):
            raise ConfigError("dq_max_rad_s must be 6 values > 0")


@dataclass(frozen=True)
class SafetyVerdict:
    """Result of one safety check."""

    ok: bool
    """The controller's output may be sent."""
    protective_stop: bool
    """A protective/emergency stop is latched (reset() needed)."""
    decelerate: bool
    """Send the decelerating command (latched stop or expired watchdog)."""
    reason: str | None = None
    """Why, when not ok."""


OK = SafetyVerdict(True, False, False, None)


def _as6(name: str, v: object, n: int = 6) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LimitViolation(f"{name}: not numeric: {v!r}") from e
    if a.shape != (n,):
        raise LimitViolation(f"{name}: expected {n} values, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LimitViolation(f"{name}: contains NaN or inf: {a}")
    return a


class SafetySupervisor:
    """See the module docstring for the rules. Not thread-safe (one control loop)."""

    def __init__(self, cfg: SafetyConfig | None = None, kinematics: ForwardKinematics | None = None) -> None:
        self.cfg = cfg or SafetyConfig()
        self.kin = kinematics
        c = self.cfg
        self._lo = np.asarray(c.workspace_min_b_m, float)
        self._hi = np.asarray(c.workspace_max_b_m, float)
        self._qlo = np.asarray(c.q_min_rad, float)
        self._qhi = np.asarray(c.q_max_rad, float)
        self._dqmax = np.asarray(c.dq_max_rad_s, float)
        self._kmax = np.asarray(c.stiffness_max, float)
        # float tuples for the per-tick checks (scalar comparisons beat numpy on 3/6-vectors)
        self._lo_l = tuple(self._lo.tolist())
        self._hi_l = tuple(self._hi.tolist())
        self._qlo_l = tuple(self._qlo.tolist())
        self._qhi_l = tuple(self._qhi.tolist())
        self._dqmax_l = tuple(self._dqmax.tolist())
        self._latched = False
        self._reason: str | None = None
        self._estop = False
        self._active: str | None = None  # cause seen in the latest check
        self._last_feed: float | None = None
        self._watchdog_expired = False

    # ---------------------------------------------------------------- state
    @property
    def latched(self) -> bool:
        return self._latched

    @property
    def reason(self) -> str | None:
        """Reason of the latched stop (or of the expired watchdog), None when all is well."""
        if self._latched:
            return self._reason
        return "watchdog expired" if self._watchdog_expired else None

    def feed_watchdog(self, now_s: float) -> None:
        """A fresh command arrived at ``now_s`` (arms the watchdog on the first call)."""
        self._last_feed = float(now_s)

    def disarm_watchdog(self) -> None:
        """Stop watching for commands (e.g. the client disconnected on purpose)."""
        self._last_feed = None
        self._watchdog_expired = False

    def watchdog_age_s(self, now_s: float) -> float | None:
        return None if self._last_feed is None else now_s - self._last_feed

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Latch a stop now; reset() clears it (unless another cause is active)."""
        self._estop = True
        self._latch(reason)

    def _latch(self, reason: str) -> None:
        if not self._latched:
            self._latched = True
            self._reason = reason

    def reset(self) -> bool:
        """Clear a latched stop; False (and still latched) while the cause persists in the
        latest check."""
        if self._active is not None:
            return False
        self._latched = False
        self._estop = False
        self._reason = None
        return True

    # ---------------------------------------------------------------- checks
    def _workspace_violation(self, q: np.ndarray) -> str | None:
        if self.kin is None:
            return None
        (lx, ly, lz), (hx, hy, hz) = self._lo_l, self._hi_l
        for frame in self.cfg.workspace_frames:
            T = self.kin.fk(q, frame)
            x, y, z = T[0, 3], T[1, 3], T[2, 3]
            if not (lx <= x <= hx and ly <= y <= hy and lz <= z <= hz):
                p = T[:3, 3]
                return f"{frame} at {np.round(p, 4).tolist()} m outside the workspace box"
        return None

    def _joint_violation(self, ql: list[float]) -> str | None:
        lo, hi = self._qlo_l, self._qhi_l
        for j in range(6):
            if not lo[j] <= ql[j] <= hi[j]:
                return f"joint {j} at {ql[j]:.4f} rad outside [{lo[j]:.4f}, {hi[j]:.4f}]"
        return None

    def _speed_violation(self, dql: list[float]) -> str | None:
        m = self._dqmax_l
        if all(-m[j] <= dql[j] <= m[j] for j in range(6)):
            return None
        j = max(range(6), key=lambda i: abs(dql[i]) - m[i])  # the worst joint, as np.argmax
        return f"joint {j} speed {dql[j]:.3f} rad/s over the limit {m[j]:.3f}"

    def _state_violation(self, q: np.ndarray, dq: np.ndarray | None, wrench: np.ndarray | None,
                         safety_mode: int | None) -> str | None:
        if safety_mode is not None and int(safety_mode) in _STOP_SAFETY_MODES:
            return f"robot safety mode {int(safety_mode)} (stop/fault)"
        if q.shape != (6,) or not all_finite(q):
            return "joint position not finite or not 6 values"
        if dq is not None and (dq.shape != (6,) or not all_finite(dq)):
            return "joint speed not finite or not 6 values"
        if wrench is not None:
            if wrench.shape != (6,) or not all_finite(wrench):
                return "wrench not finite or not 6 values"
            why = self._wrench_violation(wrench)
            if why is not None:
                return why
        why = self._joint_violation(q.tolist())
        if why is None and dq is not None:
            why = self._speed_violation(dq.tolist())
        return why if why is not None else self._workspace_violation(q)

    def _force_torque_norms(self, wrench: np.ndarray) -> tuple[float, float]:
        w0, w1, w2, w3, w4, w5 = wrench.tolist()
        return math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), math.sqrt(w3 * w3 + w4 * w4 + w5 * w5)

    def _wrench_violation(self, wrench: np.ndarray) -> str | None:
        fn, tn = self._force_torque_norms(wrench)
        if fn > self.cfg.force_limit_n:
            return f"force {fn:.1f} N over the limit {self.cfg.force_limit_n:.1f} N"
        if tn > self.cfg.torque_limit_nm:
            return f"torque {tn:.3f} N*m over the limit {self.cfg.torque_limit_nm:.3f} N*m"
        return None

    def check(self, arm_state: object, wrench: np.ndarray | None, now_s: float) -> SafetyVerdict:
        """Evaluate every rule for this tick. ``arm_state`` needs ``q_rad`` and ``dq_rad_s``
        (and optionally ``safety_mode``); ``wrench`` is the compensated external wrench
        [N; N*m] (None skips the force rules). Never raises for bad values: they stop."""
        q = np.asarray(getattr(arm_state, "q_rad", np.full(6, np.nan)), dtype=np.float64)
        dq_raw = getattr(arm_state, "dq_rad_s", None)
        dq = None if dq_raw is None else np.asarray(dq_raw, dtype=np.float64)
        w = None if wrench is None else np.asarray(wrench, dtype=np.float64)
        mode = getattr(arm_state, "safety_mode", None)
        cause = self._state_violation(q, dq, w, mode)
        self._active = cause
        if cause is not None:
            self._latch(cause)
        if self._latched:
            return SafetyVerdict(False, True, True, self._reason)
        self._watchdog_expired = (self._last_feed is not None
                                  and now_s - self._last_feed > self.cfg.watchdog_timeout_s)
        if self._watchdog_expired:
            return SafetyVerdict(False, False, True, "watchdog expired")
        return OK

    # ---------------------------------------------------------------- validation
    def joint_command_violation(self, q_cmd: np.ndarray, q_now: np.ndarray | None,
                                dt_s: float | None, workspace: bool = True) -> str | None:
        """Why ``q_cmd`` must not be sent, or None. Non-raising form for the control loop."""
        q = np.asarray(q_cmd, dtype=np.float64)
        if q.shape != (6,) or not all_finite(q):
            return "joint command not finite or not 6 values"
        ql = q.tolist()
        lo, hi = self._qlo_l, self._qhi_l
        if not all(lo[j] <= ql[j] <= hi[j] for j in range(6)):
            return "joint command beyond the joint limits"
        if q_now is not None and dt_s is not None and dt_s > 0.0:
            qn = np.asarray(q_now, dtype=np.float64).tolist()
            m = self._dqmax_l
            tol = 1.0 + 1e-6
            if not all(abs(ql[j] - qn[j]) / dt_s <= m[j] * tol for j in range(6)):
                speed = [abs(ql[j] - qn[j]) / dt_s for j in range(6)]
                j = max(range(6), key=lambda i: speed[i] - m[i])
                return f"joint command implies {speed[j]:.3f} rad/s on joint {j} (limit {m[j]:.3f})"
        return self._workspace_violation(q) if workspace else None

    def validate_joint_command(self, q_cmd: np.ndarray, arm_state: object | None = None,
                               dt_s: float | None = None) -> np.ndarray:
        """Raise :class:`LimitViolation` if ``q_cmd`` is NaN/inf/not 6 values, beyond the joint
        limits, implies a speed over dq_max from ``arm_state.q_rad`` in ``dt_s``, or puts a
        workspace frame outside the box. Returns q_cmd as an array."""
        q = _as6("q_cmd_rad", q_cmd)
        q_now = None if arm_state is None else getattr(arm_state, "q_rad", None)
        why = self.joint_command_violation(q, q_now, dt_s)
        if why is not None:
            raise LimitViolation(why)
        return q

    def validate_stiffness_action(self, a: object) -> np.ndarray:
        """Raise :class:`LimitViolation` unless ``a`` is 6 finite values in [0, 1]."""
        arr = _as6("stiffness action", a)
        if np.any(arr < 0.0) or np.any(arr > 1.0):
            raise LimitViolation(f"stiffness action: values must lie in [0, 1], got {arr}")
        return arr

    def validate_stiffness(self, k: object) -> np.ndarray:
        """Raise :class:`LimitViolation` unless ``k`` is 6 finite values in (0, stiffness_max]."""
        arr = _as6("stiffness", k)
        if np.any(arr <= 0.0) or np.any(arr > self._kmax):
            raise LimitViolation(f"stiffness {arr} outside (0, {self._kmax}]")
        return arr

    def validate_pose(self, T: object) -> np.ndarray:
        """Raise :class:`LimitViolation` unless ``T`` is a finite 4x4 rigid transform whose
        position lies inside the workspace box (base frame)."""
        try:
            M = np.asarray(T, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise LimitViolation("pose: not numeric") from e
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise LimitViolation(f"pose: expected a finite 4x4 matrix, got shape {M.shape}")
        R = M[:3, :3]
        if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0.0:
            raise LimitViolation("pose: rotation part is not a proper rotation matrix")
        if np.max(np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0]))) > 1e-9:
            raise LimitViolation("pose: last row must be [0, 0, 0, 1]")
        p = M[:3, 3]
        if np.any(p < self._lo) or np.any(p > self._hi):
            raise LimitViolation(f"pose: position {p.tolist()} m outside the workspace box")
        return M
