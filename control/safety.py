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
latch when the cause is gone in the latest :meth:`check` (NORMAL). The watchdog is armed by
the first :meth:`feed_watchdog` and clears by itself on a fresh command.

Recovery (UR-like): a :meth:`reset` while the cause persists would otherwise deadlock an arm
stopped in contact (the force stays, the stop stays, motion is refused). For the *geometric*
causes (force limit, torque limit, joint limit, workspace box) the reset instead enters
RECOVERY (``recovery`` True, UR safety mode 4): the latch is released, but

* only motions that reduce the violation are accepted (:meth:`recovery_violation` for a joint
  target: back inside the joint limits / the box, or, for a force or torque, a displacement of
  the sensor along the external force / a rotation along the external torque, i.e. away from
  the contact), and the pipeline runs them at ``recovery_speed_scale`` of its speed limits;
* every check compares the violation with the lowest level seen since the reset (force and
  torque norms, which recover together; distance outside the joint limits or the box): a level
  over its limit rising more than its ``recovery_*_margin`` above that, or any other
  violation, latches the stop again;
* when the violation is gone the supervisor is back to NORMAL by itself.

The other causes (emergency stop, robot stop/fault mode, non-finite state, joint speed) keep
the plain latch: :meth:`reset` returns False while they persist.

The wrench given to ``check`` should be the gravity-compensated external wrench at the sensor
(``WrenchProcessor.external_ft``): the limits protect the sensor and the tool, not the payload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

try:
    import cython
except ImportError:  # only the wheel's build needs Cython (pdlor._native)
    from pdlor._native import cython_shim as cython

from pdlor.control._fast import all_finite, as_f64, finite_list6, matrix_to_rotvec
from pdlor.drivers.base import check_vector
from pdlor.errors import ConfigError, LimitViolation

# UR10 (CB3/e-series) joint limits: +-360 deg on every joint; speed 120 deg/s on base and
# shoulder, 180 deg/s on elbow and wrists (UR10 technical specifications).
UR10_Q_MIN_RAD = (-2 * np.pi,) * 6
UR10_Q_MAX_RAD = (2 * np.pi,) * 6
UR10_DQ_MAX_RAD_S = (2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416)

_STOP_SAFETY_MODES = {3, 5, 6, 7, 8, 9}  # PROTECTIVE/SAFEGUARD/SYSTEM_E/ROBOT_E stop, VIOLATION, FAULT

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


_NAN6 = np.full(6, np.nan)
_NAN6.flags.writeable = False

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
    recovery_enabled: bool = True
    """A reset while a force/torque/joint-limit/workspace violation persists enters RECOVERY
    (only motions that reduce it); False keeps the plain latch (reset refused)."""
    recovery_speed_scale: float = 0.1
    """Fraction of the smoother's joint speed limits used while in RECOVERY (0, 1]."""
    recovery_force_margin_n: float = 5.0
    """RECOVERY re-trips when the force norm (over its limit) rises more than this plus
    ``recovery_wrench_margin_fraction`` of its lowest value since the reset above that value (N)."""
    recovery_torque_margin_nm: float = 0.05
    """Same for the torque norm (N*m)."""
    recovery_wrench_margin_fraction: float = 0.2
    """Relative part of the force/torque margins: contact forces jitter, and a position-controlled
    arm released in contact settles to a somewhat different force (20 % of the level)."""
    recovery_joint_margin_rad: float = 0.002
    """Same for the distance beyond the joint limits (rad, summed over the joints)."""
    recovery_position_margin_m: float = 0.002
    """Same for the distance of the workspace frames outside the box (m, summed per axis)."""

    def __post_init__(self) -> None:
        for name in ("force_limit_n", "torque_limit_nm", "watchdog_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"{name} must be > 0, got {v}")
        # Every limit finite: an inf or NaN limit would switch its check off (inf) or trip on
        # every tick (NaN) without a word at start-up.
        lo, hi = np.asarray(self.workspace_min_b_m, float), np.asarray(self.workspace_max_b_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) \
                or np.any(hi <= lo):
            raise ConfigError(f"workspace_min_b_m must be below workspace_max_b_m on every axis, both finite; "
                              f"got {self.workspace_min_b_m}, {self.workspace_max_b_m}")
        if not self.workspace_frames or not all(isinstance(f, str) and f for f in self.workspace_frames):
            raise ConfigError(f"workspace_frames must name at least one frame (e.g. 'flange'), got "
                              f"{self.workspace_frames!r}: an empty list would switch the workspace check off")
        qlo, qhi = np.asarray(self.q_min_rad, float), np.asarray(self.q_max_rad, float)
        if qlo.shape != (6,) or qhi.shape != (6,) or not (np.all(np.isfinite(qlo)) and np.all(np.isfinite(qhi))) \
                or np.any(qhi <= qlo):
            raise ConfigError(f"q_min_rad must be below q_max_rad on every joint, both finite; got "
                              f"{self.q_min_rad}, {self.q_max_rad}")
        dq = np.asarray(self.dq_max_rad_s, float)
        if dq.shape != (6,) or not np.all(np.isfinite(dq)) or np.any(~(dq > 0)):
            raise ConfigError(f"dq_max_rad_s must be 6 finite values > 0, got {self.dq_max_rad_s}")
        k = np.asarray(self.stiffness_max, float)
        if k.shape != (6,) or not np.all(np.isfinite(k)) or np.any(~(k > 0)):
            raise ConfigError(f"stiffness_max must be 6 finite values > 0, got {self.stiffness_max}: a NaN cap "
                              "would accept any stiffness")
        if not (0.0 < self.recovery_speed_scale <= 1.0):
            raise ConfigError(f"recovery_speed_scale must be in (0, 1], got {self.recovery_speed_scale}")
        for name in ("recovery_force_margin_n", "recovery_torque_margin_nm", "recovery_joint_margin_rad",
                     "recovery_position_margin_m", "recovery_wrench_margin_fraction"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"{name} must be >= 0, got {v}")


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
    """Why, when not ok (in RECOVERY: the violation being recovered from)."""
    recovery: bool = False
    """RECOVERY: the output may be sent, at reduced speed (``recovery_speed_scale``)."""


OK = SafetyVerdict(True, False, False, None)
_RECOVERY_CLASS = {"force": "wrench", "torque": "wrench", "joint": "joint", "workspace": "workspace"}
"""Violations a reset may recover from, and the recovery they start (force and torque are one:
backing out of a contact changes both)."""
_RECOVERABLE = tuple(_RECOVERY_CLASS)
_RECOVERY_SIGNIFICANT = 0.05
"""In RECOVERY, a force or torque gives a direction to move along (or not against) when it is
over this fraction of its limit (5 N, 0.05 N*m by default; below, its direction is noise)."""
_RECOVERY_INTO_M = 1e-4
_RECOVERY_INTO_RAD = 1e-3
"""Tolerances of "into the contact": a target this far (m along the force, rad about the
torque) against the load is refused (IK and rounding leave smaller components)."""
_WRENCH_EMA = 0.3
"""Weight of the newest sample in RECOVERY's force/torque average (about 3 ticks)."""


_as6 = check_vector  # float64 (n,), NaN/inf/shape -> LimitViolation (the drivers' own check)


@cython.locals(j=cython.Py_ssize_t, x=cython.double)
def _within(ql: list[float], lo: tuple[float, ...], hi: tuple[float, ...]) -> bool:
    """``lo[j] <= ql[j] <= hi[j]`` for the six joints (False for a NaN)."""
    for j in range(6):
        x = ql[j]
        if not lo[j] <= x <= hi[j]:
            return False
    return True


@cython.locals(j=cython.Py_ssize_t, dt=cython.double, t=cython.double)
def _steps_within(ql: list[float], qn: list[float], dt_s: float, m: tuple[float, ...], tol: float) -> bool:
    """``|ql[j] - qn[j]| / dt_s <= m[j] * tol`` for the six joints (False for a NaN)."""
    dt, t = dt_s, tol
    for j in range(6):
        if not abs(ql[j] - qn[j]) / dt <= m[j] * t:
            return False
    return True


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
        self.reset_refusal: str | None = None
        """Why the latest :meth:`reset` was refused (None after one that released the stop)."""
        self._kind: str | None = None  # its rule: mode, state, force, torque, joint, speed, workspace
        self._recovery = False
        self._rec_kind: str | None = None
        self._rec_best: tuple[float, ...] = ()  # lowest violation levels seen since the reset
        self._rec_ema: tuple[float, ...] = ()  # force/torque levels, moving average
        self._rec_reason: str | None = None
        self._last_q: np.ndarray | None = None
        self._last_wrench: np.ndarray | None = None
        self._last_feed: float | None = None
        self._watchdog_expired = False

    # ---------------------------------------------------------------- state
    @property
    def latched(self) -> bool:
        return self._latched

    @property
    def recovery(self) -> bool:
        """In RECOVERY: released by a reset while a recoverable violation persists."""
        return self._recovery

    @property
    def reason(self) -> str | None:
        """Reason of the latched stop (or ``recovery: <violation>``, or the expired watchdog),
        None when all is well."""
        if self._latched:
            return self._reason
        if self._recovery:
            return f"recovery: {self._rec_reason}"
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
        self._recovery = False
        if not self._latched:
            self._latched = True
            self._reason = reason

    def reset(self, allow_recovery: bool = True) -> bool:
        """Clear a latched stop. Returns True when the latch is released: to NORMAL when the
        latest check saw no cause, or to RECOVERY (see the module docstring) when a force,
        torque, joint-limit or workspace violation persists (``recovery_enabled`` and
        ``allow_recovery``). False, and still latched, while any other cause persists."""
        self.reset_refusal = self._active  # why a refused reset was refused (None: released)
        if self._active is not None:
            if not (allow_recovery and self.cfg.recovery_enabled and self._kind in _RECOVERABLE):
                return False
            kind = _RECOVERY_CLASS[self._kind]
            levels = self._levels(kind, self._last_q, self._last_wrench)
            if not all(math.isfinite(v) for v in levels):
                return False  # nothing to compare a recovery with
            first = self._kind
            other = self._state_violation(self._last_q, None, self._last_wrench, None, skip=kind)
            self._kind = first
            if other is not None:
                # RECOVERY judges one violation; the other would latch again on the next tick
                # (a reset accepted, then re-tripped, for ever). Refused, saying why.
                self.reset_refusal = f"{self._active}, and {other}: RECOVERY backs out of one violation at a time"
                return False
            self._recovery = True
            self._rec_kind = kind
            self._rec_reason = self._active
            self._rec_best = levels
            self._rec_ema = levels
        else:
            self._recovery = False
        self.reset_refusal = None
        self._latched = False
        self._estop = False
        self._reason = None
        return True

    # ---------------------------------------------------------------- recovery
    def _joint_excess(self, q: np.ndarray) -> float:
        lo, hi = self._qlo_l, self._qhi_l
        return sum(max(0.0, lo[j] - x, x - hi[j]) for j, x in enumerate(q.tolist()))

    def _box_excess(self, q: np.ndarray) -> float:
        if self.kin is None:
            return 0.0
        lo, hi = self._lo_l, self._hi_l
        e = 0.0
        for frame in self.cfg.workspace_frames:
            p = self.kin.fk(q, frame)[:3, 3].tolist()
            e += sum(max(0.0, lo[i] - p[i], p[i] - hi[i]) for i in range(3))
        return e

    def _levels(self, kind: str | None, q: np.ndarray | None, wrench: np.ndarray | None) -> tuple[float, ...]:
        """Violation levels of recovery class ``kind``: (force norm N, torque norm N*m) for
        ``wrench``, (rad beyond the joint limits,) or (m outside the box,); inf if unknown."""
        if kind == "wrench":
            return (math.inf, math.inf) if wrench is None else self._force_torque_norms(wrench)
        if q is None:
            return (math.inf,)
        return (self._joint_excess(q),) if kind == "joint" else (self._box_excess(q),)

    def _rose(self, levels: tuple[float, ...]) -> bool:
        """In RECOVERY: a level over its limit rose more than its margin above its best.
        Force and torque are judged on a short moving average (``_WRENCH_EMA``: contact forces
        jitter tick to tick), which a real rise pushes over the margin within a tick or two."""
        c, best = self.cfg, self._rec_best
        if self._rec_kind == "wrench":
            a = _WRENCH_EMA
            levels = tuple((1.0 - a) * e + a * x for e, x in zip(self._rec_ema, levels, strict=True))
            self._rec_ema = levels
            fn, tn = levels
            k = 1.0 + c.recovery_wrench_margin_fraction
            return ((fn > c.force_limit_n and fn > k * best[0] + c.recovery_force_margin_n)
                    or (tn > c.torque_limit_nm and tn > k * best[1] + c.recovery_torque_margin_nm))
        m = c.recovery_joint_margin_rad if self._rec_kind == "joint" else c.recovery_position_margin_m
        return levels[0] > best[0] + m

    def recovery_violation(self, q_target: np.ndarray) -> str | None:
        """In RECOVERY: why a joint target (rad) must be refused, None if it reduces the
        violation. Joint limits / workspace: the target must lie closer to (or inside) the
        limits or the box than the arm is now. Force / torque: the ``ft_sensor`` frame must move
        along the external force (within 60 degrees; the environment pushes the tool away from
        the contact) or, for the torque, turn along the external torque. Not in RECOVERY: None."""
        if not self._recovery:
            return None
        q_now, w = self._last_q, self._last_wrench
        kind = self._rec_kind
        qt = np.asarray(q_target, dtype=np.float64)
        if q_now is None:
            return "recovery: no arm state yet"
        if kind in ("joint", "workspace"):
            now, then = self._levels(kind, q_now, None)[0], self._levels(kind, qt, None)[0]
            if then < now or then == 0.0:
                return None
            what = "inside the joint limits" if kind == "joint" else "back into the workspace box"
            return f"recovery from '{self._rec_reason}': the target does not move {what}"
        if self.kin is None or w is None:
            return "recovery: no kinematics or wrench to judge the direction"
        T0, T1 = self.kin.fk(q_now, "ft_sensor"), self.kin.fk(qt, "ft_sensor")
        R0 = T0[:3, :3]
        # external force and torque in base axes (what the contact does to the tool)
        d, f = T1[:3, 3] - T0[:3, 3], R0 @ w[:3]
        rv, t = matrix_to_rotvec(T1[:3, :3] @ R0.T), R0 @ w[3:]
        dn, fn = float(np.linalg.norm(d)), float(np.linalg.norm(f))
        rn, tn = float(np.linalg.norm(rv)), float(np.linalg.norm(t))
        # Directions count where the load is significant (a torque at noise level has none).
        # Accepted: within 60 degrees of the force (translation) or of the torque (rotation),
        # and no component into either: a retreat that also pushes or turns into the contact
        # is refused (it used to pass when either test passed).
        c = self.cfg
        sig_f = fn > _RECOVERY_SIGNIFICANT * c.force_limit_n
        sig_t = tn > _RECOVERY_SIGNIFICANT * c.torque_limit_nm
        df, rt = float(d @ f), float(rv @ t)
        away = ((sig_f and dn > 1e-9 and df >= 0.5 * dn * fn)
                or (sig_t and rn > 1e-9 and rt >= 0.5 * rn * tn))
        into_f = sig_f and df < -_RECOVERY_INTO_M * fn
        into_t = sig_t and rt < -_RECOVERY_INTO_RAD * tn
        if away and not into_f and not into_t:
            return None
        why = (": it pushes further into the contact" if into_f else ": it turns against the external torque"
               if into_t else "")
        return (f"recovery from '{self._rec_reason}': the target does not move the tool away from the "
                f"contact{why}; move along the external force "
                f"{np.round(f / max(fn, 1e-12), 3).tolist()} or turn along the external torque "
                f"{np.round(t / max(tn, 1e-12), 3).tolist()} (base axes), and not against either")

    # ---------------------------------------------------------------- checks
    def _workspace_violation(self, q: np.ndarray) -> str | None:
        if self.kin is None:
            return None
        (lx, ly, lz), (hx, hy, hz) = self._lo_l, self._hi_l
        for frame in self.cfg.workspace_frames:
            T = self.kin.fk(q, frame)
            x, y, z = T[:3, 3].tolist()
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

    @cython.locals(j=cython.Py_ssize_t, v=cython.double, lim=cython.double)
    def _speed_violation(self, dql: list[float]) -> str | None:
        m = self._dqmax_l
        for j in range(6):
            v, lim = dql[j], m[j]
            if not -lim <= v <= lim:
                break
        else:
            return None
        j = max(range(6), key=lambda i: abs(dql[i]) - m[i])  # the worst joint, as np.argmax
        return f"joint {j} speed {dql[j]:.3f} rad/s over the limit {m[j]:.3f}"

    def _state_violation(self, q: np.ndarray, dq: np.ndarray | None, wrench: np.ndarray | None,
                         safety_mode: int | None, skip: str | None = None) -> str | None:
        """The first violated rule's reason (None: all fine); its kind goes to ``_kind``.
        ``skip``: a recovery class whose rules are left out (the other rules in RECOVERY)."""
        self._kind = "mode"
        if safety_mode is not None and int(safety_mode) in _STOP_SAFETY_MODES:
            return f"robot safety mode {int(safety_mode)} (stop/fault)"
        self._kind = "state"
        # Each array goes to a list once, for the check and for the rules after it.
        ql = finite_list6(q)
        if ql is None:
            return "joint position not finite or not 6 values"
        dql = None
        if dq is not None:
            dql = finite_list6(dq)
            if dql is None:
                return "joint speed not finite or not 6 values"
        if wrench is not None:
            wl = finite_list6(wrench)
            if wl is None:
                return "wrench not finite or not 6 values"
            why = self._wrench_violation(wl) if skip != "wrench" else None
            if why is not None:
                return why
        self._kind = "joint"
        why = self._joint_violation(ql) if skip != "joint" else None
        if why is None and dql is not None:
            self._kind = "speed"
            why = self._speed_violation(dql)
        if why is None and skip != "workspace":
            self._kind = "workspace"
            why = self._workspace_violation(q)
        if why is None:
            self._kind = None
        return why

    def _force_torque_norms(self, wrench: np.ndarray | list[float]) -> tuple[float, float]:
        w0, w1, w2, w3, w4, w5 = wrench.tolist() if isinstance(wrench, np.ndarray) else wrench
        return math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), math.sqrt(w3 * w3 + w4 * w4 + w5 * w5)

    def _wrench_violation(self, wrench: np.ndarray | list[float]) -> str | None:
        fn, tn = self._force_torque_norms(wrench)
        if fn > self.cfg.force_limit_n:
            self._kind = "force"
            return f"force {fn:.1f} N over the limit {self.cfg.force_limit_n:.1f} N"
        if tn > self.cfg.torque_limit_nm:
            self._kind = "torque"
            return f"torque {tn:.3f} N*m over the limit {self.cfg.torque_limit_nm:.3f} N*m"
        return None

    def check(self, arm_state: object, wrench: np.ndarray | None, now_s: float) -> SafetyVerdict:
        """Evaluate every rule for this tick. ``arm_state`` needs ``q_rad`` and ``dq_rad_s``
        (and optionally ``safety_mode``); ``wrench`` is the compensated external wrench
        [N; N*m] (None skips the force rules). Never raises for bad values: they stop."""
        q = getattr(arm_state, "q_rad", None)
        q = _NAN6 if q is None else as_f64(q)
        dq_raw = getattr(arm_state, "dq_rad_s", None)
        dq = None if dq_raw is None else as_f64(dq_raw)
        w = None if wrench is None else as_f64(wrench)
        mode = getattr(arm_state, "safety_mode", None)
        cause = self._state_violation(q, dq, w, mode)
        self._active = cause
        self._last_q, self._last_wrench = q, w
        recovering = False
        if cause is not None:
            if self._recovery and _RECOVERY_CLASS.get(self._kind or "") == self._rec_kind:
                levels = self._levels(self._rec_kind, q, w)
                kind = self._kind
                other = self._state_violation(q, dq, w, mode, skip=self._rec_kind)
                if other is None:
                    self._kind = kind
                if other is not None:
                    self._active = other
                    self._latch(other)
                elif self._rose(levels):
                    self._latch(f"{cause} (rose during recovery)")
                else:
                    cur = self._rec_ema if self._rec_kind == "wrench" else levels
                    self._rec_best = tuple(min(a, b) for a, b in zip(self._rec_best, cur, strict=True))
                    recovering = True
            else:
                self._latch(cause)
        elif self._recovery:
            self._recovery = False  # the violation is gone: NORMAL
        if self._latched:
            return SafetyVerdict(False, True, True, self._reason)
        self._watchdog_expired = (self._last_feed is not None
                                  and now_s - self._last_feed > self.cfg.watchdog_timeout_s)
        if self._watchdog_expired:
            return SafetyVerdict(False, False, True, "watchdog expired", recovering)
        if recovering:
            return SafetyVerdict(True, False, False, f"recovery: {self._rec_reason}", True)
        return OK

    # ---------------------------------------------------------------- validation
    def joint_command_violation(self, q_cmd: np.ndarray, q_now: np.ndarray | None,
                                dt_s: float | None, workspace: bool = True) -> str | None:
        """Why ``q_cmd`` must not be sent, or None. Non-raising form for the control loop.
        In RECOVERY from a joint-limit or workspace violation, a command beyond the limits or
        outside the box is accepted when it is no further out than ``q_now`` (None: the arm at
        the latest check), i.e. on the way back."""
        q = as_f64(q_cmd)
        if q.shape != (6,) or not all_finite(q):
            return "joint command not finite or not 6 values"
        ql = q.tolist()
        if not _within(ql, self._qlo_l, self._qhi_l) and not self._no_further_out("joint", q, q_now):
            return "joint command beyond the joint limits"
        if q_now is not None and dt_s is not None and dt_s > 0.0:
            qn = as_f64(q_now).tolist()
            m = self._dqmax_l
            tol = 1.0 + 1e-6
            if not _steps_within(ql, qn, dt_s, m, tol):
                speed = [abs(ql[j] - qn[j]) / dt_s for j in range(6)]
                j = max(range(6), key=lambda i: speed[i] - m[i])
                return f"joint command implies {speed[j]:.3f} rad/s on joint {j} (limit {m[j]:.3f})"
        if not workspace:
            return None
        why = self._workspace_violation(q)
        return None if why is not None and self._no_further_out("workspace", q, q_now) else why

    def _no_further_out(self, kind: str, q: np.ndarray, q_now: object) -> bool:
        """In RECOVERY from a joint-limit or workspace violation (``kind``): ``q`` lies no
        further beyond the limits / outside the box than ``q_now`` (None: the arm at the latest
        check), so it may be commanded on the way back: every point of a move back into the box
        starts outside it."""
        if not (self._recovery and self._rec_kind == kind):
            return False
        ref = q_now if q_now is not None else self._last_q
        if ref is None:
            return False
        excess = self._joint_excess if kind == "joint" else self._box_excess
        return excess(q) <= excess(np.asarray(ref, dtype=np.float64)) + 1e-12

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
