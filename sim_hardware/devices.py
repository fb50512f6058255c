"""Simulated devices over one :class:`~pdlor.sim_hardware.world.SimWorld`.

:class:`SimArm`, :class:`SimForceTorque` and :class:`SimCamera` implement the interfaces of
:mod:`pdlor.drivers.base` (lifecycle, SI units, frames named). Timestamps are simulated time
(``world.clock``). Commands never advance time: they set what the arm does during the following
``world.step`` calls, like a real controller that executes motions on its own clock.

Every public method takes ``world.lock``, so an RTDE server thread may call them while another
thread steps the world.

Arm motion model (one active "motion generator" at a time, evaluated once per physics step):

* ``servo_joint(q)``: the drive target jumps to ``q`` (rate-limited to the joint speed limits)
  with a velocity feed-forward estimated from consecutive servo targets (like UR ``servoj``);
* ``speed_joint(dq, a)``: the commanded velocity ramps to ``dq`` at ``a`` (leading joint), the
  target integrates it; a joint that would run into its position limit starts a protective
  stop in time to stop at the limit;
* ``move_joint(q, v, a)``: synchronised trapezoidal profile (the leading joint reaches ``v``/``a``);
* ``move_pose(pose, v, a)``: straight line of the pose's frame in Cartesian space (trapezoidal
  in path length, slerp of orientation), IK waypoints computed up front (unreachable -> error);
* ``stop(a)``: ramps the commanded velocity down to zero and holds;
* ``protective_stop(reason)``: a stop at ``protective_stop_decel_rad_s2``; safety mode
  PROTECTIVE_STOP; motion commands raise :class:`~pdlor.errors.SafetyStop` until
  :meth:`SimArm.reset_protective_stop`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

try:
    import cython
except ImportError:  # only the wheel's build needs Cython (pdlor._native)
    from pdlor._native import cython_shim as cython

from pdlor.drivers.base import (
    Arm,
    ArmLimits,
    ArmState,
    CameraIntrinsics,
    ForceTorqueSensor,
    Lifecycle,
    RgbdCamera,
    RgbdFrame,
    RobotMode,
    SafetyMode,
    Wrench,
    check_positive,
    check_vector,
)
from pdlor.errors import LimitViolation, SafetyStop
from pdlor.geometry import (
    Pose,
    matrix_to_quat,
    quat_to_matrix,
    rotation_angle_rad,
    slerp_quat,
    trapezoid_duration,
    trapezoid_sample,
)

if TYPE_CHECKING:
    from pdlor.sim_hardware.world import LabelledBox, SimWorld

_SETTLED_DQ_RAD_S = 2e-3
"""Joint speed below which the arm counts as at rest (motion_done)."""
_SERVO_FF_TIMEOUT_S = 0.05
"""Servo velocity feed-forward is dropped if no new target comes within this time."""


# ----------------------------------------------------------------------------- motion generators


@cython.locals(i=cython.Py_ssize_t, x=cython.double)
def _outside(q: list[float] | np.ndarray, lo: list[float], hi: list[float]) -> bool:
    """Whether a joint of ``q`` lies below ``lo`` or above ``hi`` (a NaN does not)."""
    for i in range(6):
        x = q[i]
        if x < lo[i] or x > hi[i]:
            return True
    return False


class _Hold:
    kind = "hold"

    def __init__(self, q: np.ndarray) -> None:
        self.q = q.copy()
        self.finished = True

    def sample(self, k: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self.q, np.zeros(6)


class _Servo:
    """Servo target tracking (UR ``servoj``-like). The drive set-point moves from the previous
    target to the new one over one command period (reaching ``q`` when the next command is
    due), using the target's velocity estimated from consecutive commands, plus a
    braking-distance-limited correction under the joint speed limits and an acceleration limit,
    so a jump in the target never asks the joint motors for more than they can do.

    The braking speed is that of the discrete drive: the largest speed ``v`` from which steps of
    ``accel * dt`` less speed each stop within the gap ``e``, ``e >= dt * (v + (v - a dt) + ...)``
    (the continuous ``sqrt(2 a e)`` overestimates it by about ``a dt / 2``: the drive came in
    at 0.2 rad/s and stopped in one step, 15 times the limit). A step target is therefore met
    at the acceleration limit, not above it. The one exception: a new target nearer than the
    braking distance of the motion under way; the set-point stops at it rather than overshoot,
    faster than the limit.

    Evaluated every physics step, so it is written in plain floats (6 joints: several times
    faster than small numpy arrays). Times are whole physics steps (``k``, the world's step
    count) times ``dt``: the same command stream gives the same drive bit for bit, however long
    the world ran before (differences of large clock readings round differently)."""

    kind = "servo"
    finished = True

    def __init__(self, q_now: np.ndarray, v_now: np.ndarray, dq_max: np.ndarray, accel: float,
                 blend_s: float, dt: float) -> None:
        self.q_drive = [float(x) for x in q_now]
        self.v_drive = [float(x) for x in v_now]
        self.q_target = list(self.q_drive)
        self.v_ff = [0.0] * 6
        self.dt = float(dt)
        self.k_cmd: int | None = None
        self.ff_timeout = _SERVO_FF_TIMEOUT_S
        self.period = 0.0
        self.dq_max = [float(x) for x in dq_max]
        self.accel = float(accel)
        self.blend_s = float(blend_s)

    @cython.locals(gap=cython.double, i=cython.Py_ssize_t, vi=cython.double)
    def command(self, q: np.ndarray, k: int) -> None:
        """A new target ``q`` before physics step ``k``."""
        gap = math.inf if self.k_cmd is None else (k - self.k_cmd) * self.dt
        qn = np.asarray(q, dtype=np.float64).tolist()
        if 0.0 < gap <= _SERVO_FF_TIMEOUT_S:
            qt, dq_max = self.q_target, self.dq_max
            v = [0.0] * 6
            ok = True
            for i in range(6):
                vi = (qn[i] - qt[i]) / gap
                v[i] = vi
                # A target that jumps faster than the joints can move is a step, not a trajectory.
                if not abs(vi) <= dq_max[i]:
                    ok = False
            self.v_ff = v if ok else [0.0] * 6
            self.ff_timeout = min(_SERVO_FF_TIMEOUT_S, 1.5 * gap)
            self.period = gap
        elif gap > 0.0:
            self.v_ff = [0.0] * 6
            self.period = 0.0
        self.q_target = qn
        self.k_cmd = k

    @cython.locals(dt=cython.double, since=cython.double, lead=cython.double, blend=cython.double,
                   amax_dt=cython.double, two_a=cython.double, half_amax_dt=cython.double,
                   k_brake=cython.double, i=cython.Py_ssize_t, vff=cython.double, target=cython.double,
                   q_i=cython.double, e=cython.double, ae=cython.double, corr=cython.double,
                   n=cython.long, vb=cython.double, v_des=cython.double, m=cython.double,
                   dv=cython.double, v=cython.double, step=cython.double, e_now=cython.double)
    def sample(self, k: int, dt: float) -> tuple[list[float], list[float]]:
        since = math.inf if self.k_cmd is None else (k - self.k_cmd) * dt
        if since > self.ff_timeout:
            self.v_ff = [0.0] * 6
        lead = min(0.0, since - self.period)
        blend, amax_dt = self.blend_s, self.accel * dt
        two_a, half_amax_dt, k_brake = 2.0 * self.accel, 0.5 * amax_dt, 8.0 / (amax_dt * dt)
        qd, vd = self.q_drive, self.v_drive
        q_out, v_out = [0.0] * 6, [0.0] * 6
        v_ff, q_target, dq_max = self.v_ff, self.q_target, self.dq_max
        for i in range(6):
            vff = v_ff[i]
            q_i = qd[i]
            target = q_target[i] + vff * lead
            e = target - (q_i + vff * dt)  # gap left after the feed-forward step
            ae = abs(e)
            corr = ae / blend
            if corr * (corr + amax_dt) > two_a * ae:  # not inside the braking curve's lower bound
                # n whole braking steps fit (a dt^2 n (n + 1) / 2 <= |e|); the speed that brakes
                # in n + 1 steps, the last one shorter, over exactly |e|
                n = int(0.5 * (math.sqrt(1.0 + k_brake * ae) - 1.0))
                vb = (ae / dt + half_amax_dt * n * (n + 1)) / (n + 1)
                corr = vb if vb < corr else corr
            v_des = vff + (corr if e >= 0.0 else -corr)
            m = dq_max[i]
            v_des = m if v_des > m else (-m if v_des < -m else v_des)
            v = vd[i]
            dv = v_des - v
            dv = amax_dt if dv > amax_dt else (-amax_dt if dv < -amax_dt else dv)
            v = v + dv
            step = v * dt
            e_now = target - q_i
            if vff == 0.0 and abs(step) > abs(e_now) and step * e_now > 0.0:
                # never step past a still target; the speed stays that of the step (0 only on
                # the next one), as every other step's
                step = e_now
                v = e_now / dt
            q_out[i] = q_i + step
            v_out[i] = v
        self.q_drive, self.v_drive = q_out, v_out
        return q_out, v_out


class _Speed:
    """Commanded velocity ramps to ``v_target`` (synchronised, leading joint at ``accel``)."""

    kind = "speed"

    def __init__(self, q_now: np.ndarray, v_now: np.ndarray, v_target: np.ndarray, accel: float,
                 stopping: bool = False) -> None:
        self.q = q_now.copy()
        self.v = np.asarray(v_now, dtype=np.float64).copy()
        self.v_target = v_target.copy()
        self.accel = accel
        self.stopping = stopping
        self._next: tuple[float, np.ndarray, np.ndarray] | None = None

    @property
    def finished(self) -> bool:
        return self.stopping and not np.any(self.v)

    def next_state(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(q, v) after the next step, without taking it (the joint-limit look-ahead; kept for
        :meth:`sample`, which then takes it)."""
        dv = self.v_target - self.v
        m = float(np.max(np.abs(dv)))
        lim = self.accel * dt
        v = self.v_target.copy() if m <= lim else self.v + dv * (lim / m)
        self._next = (dt, self.q + v * dt, v)
        return self._next[1], v

    def sample(self, k: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self._next is None or self._next[0] != dt:
            self.next_state(dt)
        _, self.q, self.v = self._next  # type: ignore[misc]
        self._next = None
        return self.q, self.v


class _JointPath:
    """Time-parametrised joint path: a synchronised trapezoid between two configurations, or a
    piecewise-linear interpolation of waypoints under a trapezoidal path parameter. It starts
    at physics step ``k0``; its time is whole steps since then."""

    kind = "move"

    def __init__(self, k0: int, waypoints: np.ndarray, T: float, ta: float, vp: float, length: float) -> None:
        self.k0 = k0
        self.w = waypoints  # (N, 6), N >= 2, equally spaced in path parameter
        self.T, self.ta, self.vp, self.length = T, ta, vp, length
        self.finished = False
        self.q_end = waypoints[-1].copy()

    def sample(self, k: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        t = (k - self.k0) * dt
        s, ds = trapezoid_sample(t, self.T, self.ta, self.vp, self.length)
        if t >= self.T:
            self.finished = True
            return self.q_end, np.zeros(6)
        n = len(self.w) - 1
        x = 0.0 if self.length <= 0.0 else s / self.length * n
        i = min(int(x), n - 1)
        f = x - i
        seg = self.w[i + 1] - self.w[i]
        q = self.w[i] + f * seg
        dq = seg * (ds / self.length * n) if self.length > 0.0 else np.zeros(6)
        return q, dq


# ----------------------------------------------------------------------------- arm


class SimArm(Arm):
    """The UR10 in the simulated world. ``tcp_pose_b`` is ``T_base_tool0`` from the kinematics."""

    def __init__(self, world: SimWorld, name: str = "sim_arm") -> None:
        super().__init__(name)
        self.world = world
        kin = world.kinematics
        self.limits = ArmLimits(q_min_rad=tuple(kin.q_min_rad), q_max_rad=tuple(kin.q_max_rad),
                                dq_max_rad_s=tuple(kin.dq_max_rad_s))
        self._q_min = np.asarray(kin.q_min_rad, dtype=np.float64)
        self._q_max = np.asarray(kin.q_max_rad, dtype=np.float64)
        self._dq_max = np.asarray(kin.dq_max_rad_s, dtype=np.float64)
        self._q_min_l = self._q_min.tolist()
        self._q_max_l = self._q_max.tolist()
        q, _ = world.joint_state()
        self._gen: _Hold | _Servo | _Speed | _JointPath = _Hold(q)
        self._v_cmd = np.zeros(6)
        self._q_cmd = q.copy()
        self._safety = SafetyMode.NORMAL
        self.protective_stop_reason = ""
        self._read_cache: tuple | None = None
        """(key, stamp, q, dq, pose, safety mode, target q) of the latest read: q and dq are the
        world's per-step arrays (never written), target q a private copy."""

    # -------------------------------------------------------------- lifecycle hooks

    def _on_activate(self) -> None:
        with self.world.lock:
            self._hold_here()

    def _on_deactivate(self) -> None:
        with self.world.lock:
            self._hold_here()

    def _on_shutdown(self) -> None:
        if not self.world.closed:
            with self.world.lock:
                self._hold_here()

    def _hold_here(self) -> None:
        q, _ = self.world.joint_state()
        self._gen = _Hold(q)
        self._v_cmd = np.zeros(6)

    def _on_world_reset(self, q: np.ndarray) -> None:
        self._read_cache = None
        self._gen = _Hold(q)
        self._v_cmd = np.zeros(6)
        self._q_cmd = q.copy()
        self._safety = SafetyMode.NORMAL
        self.protective_stop_reason = ""

    # -------------------------------------------------------------- called by the world

    def _pre_step(self, k: int, dt_s: float) -> None:
        """Evaluate the motion generator for the start of physics step ``k`` (the world's step
        count) and set the joint drives."""
        gen = self._gen
        if gen.kind == "hold" and self._q_cmd is gen.q:  # type: ignore[union-attr]
            return  # drive already holding this target
        if isinstance(gen, _Speed) and self._stop_would_pass_a_limit(gen, dt_s):
            # Only speed_joint (and a stop from it) can run into a limit: other targets are
            # checked up front. Stop now, from the state before this step, which still fits.
            self._enter_protective_stop("joint position limit reached", None)
            gen = self._gen
        q, dq = gen.sample(k, dt_s)
        if _outside(q, self._q_min_l, self._q_max_l):
            # A speed command that began too fast, too near a limit to stop before it.
            q = np.clip(np.asarray(q, dtype=np.float64), self._q_min, self._q_max)
            self._enter_protective_stop("joint position limit reached", q)
            return
        self._v_cmd = dq
        if isinstance(gen, _Speed) and gen.finished:
            self._gen = _Hold(q)
            self._q_cmd = self._gen.q
            self.world._apply_drive(self._q_cmd, np.zeros(6))
            return
        if isinstance(gen, _Hold):
            self._q_cmd = gen.q
        else:
            self._q_cmd = q
        self.world._apply_drive(q, dq)

    def _stop_would_pass_a_limit(self, gen: _Speed, dt: float) -> bool:
        """Whether a protective stop begun after ``gen``'s next step would end past a joint
        limit. Checked every step, it starts the stop at the last step from which the joints
        still stop at (not past) their limits, at the protective-stop deceleration (noticing the
        limit once crossed, the drive stopped in one step: thousands of rad/s^2 and a jolt in
        the F/T reading).

        The stop is :class:`_Speed`'s synchronised ramp: the fastest joint (speed ``m``) loses
        ``a dt`` per step, every joint the same fraction of its speed, so joint i moves
        ``v_i dt (N - (a dt / m) N (N + 1) / 2)`` further, ``N = ceil(m / (a dt)) - 1``."""
        a_stop = self.world.config.protective_stop_decel_rad_s2
        if gen.stopping and gen.accel >= a_stop:
            return False  # stops no later than a protective stop would
        q1, v1 = gen.next_state(dt)
        v = v1.tolist()  # plain floats: this runs every physics step of a speed command
        m = max(abs(x) for x in v)
        if m == 0.0:
            return False
        lim = a_stop * dt
        n = math.ceil(m / lim) - 1
        f = dt * (n - lim / m * n * (n + 1) / 2)
        lo, hi = self._q_min_l, self._q_max_l
        return any(not lo[i] <= x + v[i] * f <= hi[i] for i, x in enumerate(q1.tolist()))

    # -------------------------------------------------------------- state

    @property
    def safety_mode(self) -> SafetyMode:
        return self._safety

    @property
    def robot_mode(self) -> RobotMode:
        lc = self.lifecycle
        if lc is Lifecycle.ACTIVE:
            return RobotMode.RUNNING
        if lc is Lifecycle.INACTIVE:
            return RobotMode.IDLE
        return RobotMode.POWER_OFF

    @property
    def motion_done(self) -> bool:
        """True when no move/stop profile is running and the joints are at rest."""
        with self.world.lock:
            if not self._gen.finished:
                return False
            if isinstance(self._gen, _Speed) and np.any(self._gen.v):
                return False
            _, dq = self.world.joint_state()
            return bool(np.max(np.abs(dq)) < _SETTLED_DQ_RAD_S)

    @property
    def is_moving(self) -> bool:
        """Opposite of :attr:`motion_done`."""
        return not self.motion_done

    @property
    def mode(self) -> str:
        """Active motion generator: ``hold``, ``servo``, ``speed`` or ``move``."""
        return self._gen.kind

    @property
    def target_q_rad(self) -> np.ndarray:
        """Joint target the drives are tracking now (UR ``target_q``)."""
        return np.asarray(self._q_cmd, dtype=np.float64).copy()

    @property
    def target_dq_rad_s(self) -> np.ndarray:
        """Commanded joint velocity now (UR ``target_qd``)."""
        return np.asarray(self._v_cmd, dtype=np.float64).copy()

    def read(self) -> ArmState:
        """State now. The pose is cached per physics step, so several readers in one control
        tick (daemon, RTDE emulator) pay for the kinematics once; arrays are fresh copies."""
        with self.world.lock:
            self._require_readable()
            w = self.world
            rm = self.robot_mode
            key = (w.steps, rm, self._safety)
            c = self._read_cache
            if c is not None and c[0] == key:
                _, stamp, q, dq, pose, sm, tq = c
                return ArmState.trusted(stamp, q.copy(), dq.copy(), pose, rm, sm, tq.copy())
            w._check_open()
            _, q, dq, _ = w._joint_readings()  # the world's own arrays, finite (PyBullet state)
            # The pose comes from our own kinematics: no re-validation (Pose.from_matrix_trusted).
            pose = Pose.from_matrix_trusted(w.kinematics.fk(q, "tool0"), "base", "tool0")
            tq = np.array(self._q_cmd, dtype=np.float64)
            stamp, sm = w.clock.now_s(), self._safety
            # The cache keeps the world's arrays (never written: each step replaces them), the
            # caller gets copies.
            self._read_cache = (key, stamp, q, dq, pose, sm, tq)
            return ArmState.trusted(stamp, q.copy(), dq.copy(), pose, rm, sm, tq.copy())

    # -------------------------------------------------------------- commands

    def _require_motion(self, op: str) -> None:
        self._require_active(op)
        if self._safety is not SafetyMode.NORMAL:
            raise SafetyStop(f"{self.name}: {op} refused: {self._safety.name} ({self.protective_stop_reason})")

    def _check_q(self, name: str, q: object) -> np.ndarray:
        if type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (6,):
            # Fast path (the 500 Hz servo stream): one finite check and the limits in floats.
            a = q.copy()
            lo, hi = self._q_min_l, self._q_max_l
            vals = a.tolist()
            if not math.isfinite(sum(vals)) and not all(math.isfinite(x) for x in vals):
                raise LimitViolation(f"{name}: contains NaN or inf: {a}")
            if not _outside(vals, lo, hi):
                return a
        else:
            a = check_vector(name, q)
        if np.any(a < self._q_min) or np.any(a > self._q_max):
            bad = np.nonzero((a < self._q_min) | (a > self._q_max))[0].tolist()
            raise LimitViolation(f"{self.name}: {name} outside the joint limits at joints {bad}: {a}")
        return a

    def servo_joint(self, q_rad: np.ndarray) -> None:
        with self.world.lock:
            self._require_motion("servo_joint")
            q = self._check_q("q_rad", q_rad)
            if not isinstance(self._gen, _Servo):
                cfg = self.world.config
                self._gen = _Servo(np.asarray(self._q_cmd, dtype=np.float64), self._v_cmd, self._dq_max,
                                   cfg.servo_accel_limit_rad_s2, cfg.servo_blend_s, self.world.physics_dt_s)
            self._gen.command(q, self.world.steps)

    def speed_joint(self, dq_rad_s: np.ndarray, accel_rad_s2: float = 1.4) -> None:
        with self.world.lock:
            self._require_motion("speed_joint")
            v = check_vector("dq_rad_s", dq_rad_s)
            a = check_positive("accel_rad_s2", accel_rad_s2)
            if np.any(np.abs(v) > self._dq_max):
                raise LimitViolation(f"{self.name}: dq_rad_s exceeds the joint speed limits {self._dq_max}: {v}")
            self._gen = _Speed(np.asarray(self._q_cmd, dtype=np.float64), self._v_cmd, v, a)

    def move_joint(self, q_rad: np.ndarray, speed_rad_s: float = 1.05, accel_rad_s2: float = 1.4) -> None:
        with self.world.lock:
            self._require_motion("move_joint")
            q1 = self._check_q("q_rad", q_rad)
            v = check_positive("speed_rad_s", speed_rad_s)
            a = check_positive("accel_rad_s2", accel_rad_s2)
            q0, _ = self.world.joint_state()
            d = q1 - q0
            D = float(np.max(np.abs(d)))
            if D > 0.0:
                peak = v * np.abs(d) / D
                if np.any(peak > self._dq_max + 1e-12):
                    raise LimitViolation(f"{self.name}: speed_rad_s={v} exceeds a joint speed limit {self._dq_max}")
            T, ta, vp = trapezoid_duration(D, v, a)
            self._gen = _JointPath(self.world.steps, np.stack([q0, q1]), T, ta, vp, D)

    def move_pose(self, pose_b: Pose, speed_m_s: float = 0.25, accel_m_s2: float = 1.2) -> None:
        """Straight-line move of frame ``pose_b.child`` (``tool0`` or any kinematics frame such as
        ``flange``/``peg0``) to ``pose_b`` (in ``base``). IK waypoints every
        ``move_pose_waypoint_dt_s`` are solved before anything moves: an unreachable pose or path
        raises LimitViolation and the arm keeps doing what it did."""
        with self.world.lock:
            self._require_motion("move_pose")
            if not isinstance(pose_b, Pose):
                raise LimitViolation(f"{self.name}: move_pose needs a Pose, got {type(pose_b).__name__}")
            if pose_b.frame != "base":
                raise LimitViolation(f"{self.name}: move_pose target must be in 'base', got {pose_b.frame!r}")
            kin = self.world.kinematics
            frame = pose_b.child
            if frame not in kin.frame_names or frame in ("base", "camera_color_optical"):
                raise LimitViolation(f"{self.name}: cannot move frame {frame!r}")
            v = check_positive("speed_m_s", speed_m_s)
            a = check_positive("accel_m_s2", accel_m_s2)
            cfg = self.world.config
            q0, _ = self.world.joint_state()
            T0 = kin.fk(q0, frame)
            T1 = pose_b.matrix()
            L = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
            th = rotation_angle_rad(T0[:3, :3], T1[:3, :3])
            if L <= 0.0 and th <= 0.0:
                self._gen = _Hold(q0)
                return
            # One trapezoid on the normalised path parameter s in [0, 1] (position and angle
            # both proportional to s), under the tighter of the linear and the angular caps in
            # s units: neither the speed nor the angular rate exceeds its own cap. (The profile
            # of the slower of the two, rescaled, took the other's speed up to twice its cap.)
            inf = math.inf
            v_s = min(v / L if L > 0.0 else inf, cfg.move_pose_rot_speed_rad_s / th if th > 0.0 else inf)
            a_s = min(a / L if L > 0.0 else inf, cfg.move_pose_rot_accel_rad_s2 / th if th > 0.0 else inf)
            T, ta, vp_s = trapezoid_duration(1.0, v_s, a_s)
            n = max(2, int(math.ceil(T / cfg.move_pose_waypoint_dt_s)))
            q0_r, q1_r = matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3])
            wps = [q0]
            qk = q0
            for k in range(1, n + 1):
                s = k / n
                Tk = np.eye(4)
                Tk[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
                Tk[:3, :3] = quat_to_matrix(slerp_quat(q0_r, q1_r, s))
                r = kin.ik(Tk, qk, frame, tol_m=1e-7, tol_rad=1e-6)
                if not r.success:
                    raise LimitViolation(f"{self.name}: move_pose unreachable at {100 * s:.0f}% of the path "
                                         f"({r.message}; position error {r.position_error_m:.2e} m)")
                if float(np.max(np.abs(r.q_rad - qk))) > 0.25:
                    raise LimitViolation(f"{self.name}: move_pose path passes a singularity or a joint flip "
                                         f"at {100 * s:.0f}% of the path")
                wps.append(r.q_rad)
                qk = r.q_rad
            W = np.stack(wps)
            # Joint speed check at the trapezoid's peak path speed; stretch time if needed.
            joint_peak = np.max(np.abs(np.diff(W, axis=0)), axis=0) * n * vp_s
            stretch = float(np.max(joint_peak / self._dq_max))
            if stretch > 1.0:
                T *= stretch
                ta *= stretch
                vp_s = 1.0 / (T - ta)
            self._gen = _JointPath(self.world.steps, W, T, ta, vp_s, 1.0)

    def stop(self, decel_rad_s2: float = 2.0) -> None:
        with self.world.lock:
            self._require_active("stop")
            a = check_positive("decel_rad_s2", decel_rad_s2)
            self._start_stop(a)

    def _start_stop(self, decel: float) -> None:
        if isinstance(self._gen, _Hold):
            return
        self._gen = _Speed(np.asarray(self._q_cmd, dtype=np.float64), self._v_cmd, np.zeros(6), decel, stopping=True)

    # -------------------------------------------------------------- safety

    def protective_stop(self, reason: str = "protective stop") -> None:
        """Stop (at ``protective_stop_decel_rad_s2``) and refuse motion until reset. Works in any
        lifecycle state where the world is open."""
        with self.world.lock:
            self._enter_protective_stop(reason, None)

    def _enter_protective_stop(self, reason: str, q_hold: np.ndarray | None) -> None:
        self._safety = SafetyMode.PROTECTIVE_STOP
        self.protective_stop_reason = reason
        if q_hold is not None:
            self._gen = _Hold(q_hold)
            self._q_cmd = self._gen.q
            self._v_cmd = np.zeros(6)
            self.world._apply_drive(self._q_cmd, np.zeros(6))
        else:
            self._start_stop(self.world.config.protective_stop_decel_rad_s2)

    def reset_protective_stop(self) -> None:
        """Unlock after a protective stop (UR: 'unlock protective stop'); the arm holds where it is."""
        with self.world.lock:
            if self._safety is SafetyMode.PROTECTIVE_STOP:
                self._safety = SafetyMode.NORMAL
                self.protective_stop_reason = ""


# ----------------------------------------------------------------------------- F/T sensor


class SimForceTorque(ForceTorqueSensor):
    """F/T sensor between tool0 and the end flange, ``ft_sensor`` frame: the wrench the tool
    (flange, pegs and whatever touches them) exerts on the sensor, bias removed."""

    def __init__(self, world: SimWorld, name: str = "sim_ft") -> None:
        super().__init__(name)
        self.world = world
        self._bias = np.zeros(6)

    def raw(self) -> np.ndarray:
        """Reading without bias removal (with noise): ``[fx, fy, fz, tx, ty, tz]``."""
        with self.world.lock:
            self._require_readable()
            w = self.world.ft_raw_ft()
            cfg = self.world.config
            if cfg.ft_noise_force_std_n > 0.0:
                w[:3] += self.world.ft_rng.normal(0.0, cfg.ft_noise_force_std_n, 3)
            if cfg.ft_noise_torque_std_nm > 0.0:
                w[3:] += self.world.ft_rng.normal(0.0, cfg.ft_noise_torque_std_nm, 3)
            return w

    def read(self) -> Wrench:
        with self.world.lock:
            w = self.raw()
            w -= self._bias
            return Wrench(self.world.clock.now_s(), w[:3], w[3:], "ft_sensor")

    def read_array(self) -> np.ndarray:
        with self.world.lock:
            w = self.raw()
            w -= self._bias
            return w

    def zero(self) -> None:
        with self.world.lock:
            self._require_readable()
            self._bias = self.world.ft_raw_ft()

    @property
    def bias(self) -> np.ndarray:
        return self._bias.copy()


# ----------------------------------------------------------------------------- camera


class SimCamera(RgbdCamera):
    """The D435i-like camera fixed to the base: renders on :meth:`read` (slow: 8-50 fps)."""

    def __init__(self, world: SimWorld, name: str = "sim_camera", width: int | None = None,
                 height: int | None = None) -> None:
        super().__init__(name)
        self.world = world
        self._K = world.camera_intrinsics(width, height)
        self._seq = 0
        self.last_segmentation: np.ndarray | None = None
        """Segmentation of the latest frame when read with ``labels=True``."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._K

    def read(self) -> RgbdFrame:
        return self._read(False)[0]

    def read_labelled(self) -> tuple[RgbdFrame, list[LabelledBox]]:
        """A frame plus the ground-truth 2-D boxes of every visible flange/peg/hole/rack."""
        frame, seg = self._read(True)
        assert seg is not None
        return frame, self.world.boxes_from_segmentation(seg)

    def _read(self, labels: bool) -> tuple[RgbdFrame, np.ndarray | None]:
        w = self.world
        with w.lock:
            self._require_readable()
            stamp = w.clock.now_s()
            rgb, z, seg = w.render(self._K.width, self._K.height, segmentation=labels)
            self._seq += 1
            seq = self._seq
        cfg = w.config
        invalid = (z < cfg.depth_min_m) | (z > cfg.depth_max_m)
        if cfg.depth_noise_z2_1_m > 0.0:
            z = z + (cfg.depth_noise_z2_1_m * z * z * w.camera_rng.standard_normal(z.shape)).astype(np.float32)
        if cfg.depth_unit_m > 0.0:
            z = (np.round(z / cfg.depth_unit_m) * cfg.depth_unit_m).astype(np.float32)
        if cfg.depth_hole_fraction > 0.0:
            invalid |= w.camera_rng.random(z.shape) < cfg.depth_hole_fraction
        z = np.where(invalid, np.float32(0.0), z).astype(np.float32)
        self.last_segmentation = seg
        return RgbdFrame(stamp, seq, rgb, z, self._K, "camera_color_optical", 0), seg
