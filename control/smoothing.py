"""Jerk-limited joint smoothing with ruckig, one control cycle per call (online trajectory
generation, ruckig's real-time pattern: preallocated InputParameter/OutputParameter, the
output passed back to the input every cycle). Every output of every method lies within the
configured joint speed, acceleration and jerk limits.

* :meth:`JointSmoother.update` moves toward a discrete joint goal (POSITION mode): ruckig,
  position interface, time synchronisation, zero target speed.
* :meth:`JointSmoother.track` follows a *stream* of joint targets, one new sample per cycle
  (the IK solution of the admittance / PD-force command). Ruckig re-planning toward a bare
  position that moves every cycle lags it (its plan assumes the target stops there) and,
  given a target speed and acceleration estimated from the stream, re-plans a time-optimal
  profile that flips between solutions when the command is within a few micro-radians of a
  moving target (bursts of several mrad). So the stream's state is estimated and given to
  ruckig as a target a short horizon ahead: with ``H = stream_horizon_s``,

      v_k      = clip((p_k - p_{k-1}) / dt, +-stream_velocity_fraction * v_max)
      target   = (p_k + v_k (H - dt),  v_k,  0)   reached in no less than H
                 (InputParameter.minimum_duration = H, Synchronization.Phase)

  and ruckig's first cycle of that plan is the command (the plan starts at the previous
  command, one period before p_k is due, hence H - dt: a ramp is followed with zero lag). The plan is then a short, smooth
  connection between two states of the same stream (no solution flips), v/a/j-limited by
  construction. Measured lag on admittance streams (UR10 limits below, dt 2 ms):
  ~0.04 mrad for a 3 mm, 1 Hz sinusoid, ~0.3 mrad for 10 mm at 2 Hz, ~0.2 mrad after a
  20 N force step through the admittance (whose acceleration steps: infinite jerk), see
  ``tests/unit/test_smoothing.py`` and the README (Compliant control).
* :meth:`JointSmoother.stop_update` is one cycle of decelerating to zero velocity (velocity
  interface, no synchronisation: every joint brakes as fast as its stop limits allow), for
  the watchdog and protective stops.

The smoother's state is the command, not the measured arm: the arm is expected to track it.
A non-finite target or a ruckig error never raises in the loop: that cycle brakes instead
(:attr:`JointSmoother.last_result` tells which).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
)

from pdlor.config import check_finite_fields
from pdlor.control._fast import all_finite, as_f64
from pdlor.control.safety import UR10_DQ_MAX_RAD_S
from pdlor.errors import ConfigError, LimitViolation

Vec6 = tuple[float, float, float, float, float, float]

# UR10 (CB3) rated joint speeds are 120/120/180/180/180/180 deg/s (UR10_DQ_MAX_RAD_S, also the
# safety supervisor's protective-stop limit); the smoother commands at most 95 % of them so
# that the arm's own tracking error cannot trip the protective stop.
UR10_SMOOTH_V_MAX_RAD_S: Vec6 = tuple(round(0.95 * v, 4) for v in UR10_DQ_MAX_RAD_S)  # type: ignore[assignment]
# UR publishes no joint acceleration or jerk limits (the joints are torque-limited). 10 rad/s^2
# for base/shoulder/elbow (size 4/4/3 joints carrying the arm) and 15 rad/s^2 for the wrists
# match UR's own MoveIt configuration (10 rad/s^2) and stay below what the UR10 reaches with
# its 10 kg payload. The jerk limits ramp to full acceleration in 10 ms (a/j = 0.01 s), well
# below e.g. Franka's published 7500 rad/s^3, and high enough that the admittance's response
# to a contact (an acceleration step) is delayed by only a fraction of a millimetre.
UR10_SMOOTH_A_MAX_RAD_S2: Vec6 = (10.0, 10.0, 10.0, 15.0, 15.0, 15.0)
UR10_SMOOTH_J_MAX_RAD_S3: Vec6 = (1000.0, 1000.0, 1000.0, 1500.0, 1500.0, 1500.0)

_OK = (Result.Working, Result.Finished)

MIN_GOAL_SPEED_RAD_S = 1e-3
"""Smallest speed cap a joint move may ask for (rad/s). Below it a move takes hours, and caps
near the float minimum (5e-324) made ruckig plan NaN or 1e28 rad targets from a moving arm."""
MIN_GOAL_ACCEL_RAD_S2 = 1e-3
"""Smallest acceleration cap a joint move may ask for (rad/s^2), for the same reason."""


@dataclass(frozen=True)
class SmootherConfig:
    """Ruckig limits per joint and the control period."""

    dt_s: float = 0.002
    """Control period (s); 500 Hz."""
    v_max_rad_s: Vec6 = UR10_SMOOTH_V_MAX_RAD_S
    """Joint speed limits (rad/s); default 95 % of the UR10's rated 120/180 deg/s."""
    a_max_rad_s2: Vec6 = UR10_SMOOTH_A_MAX_RAD_S2
    """Joint acceleration limits (rad/s^2)."""
    j_max_rad_s3: Vec6 = UR10_SMOOTH_J_MAX_RAD_S3
    """Joint jerk limits (rad/s^3)."""
    stop_a_max_rad_s2: Vec6 = (20.0, 20.0, 20.0, 20.0, 20.0, 20.0)
    """Deceleration limit of stop_update (rad/s^2): braking from speed v takes about
    v / stop_a + stop_a / stop_j seconds (35 ms from 0.3 rad/s with the defaults)."""
    stop_j_max_rad_s3: Vec6 = (1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 1000.0)
    """Jerk limit of stop_update (rad/s^3)."""
    stream_horizon_s: float = 0.010
    """track(): ruckig plans to the stream's linear extrapolation this far ahead, in no less
    than this time (s). 10-20 ms gave the smallest lag; below ~6 ms the plans flip between
    solutions again."""
    stream_velocity_fraction: float = 0.95
    """track(): clip of the stream speed estimate, as a fraction of v_max."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise ConfigError(f"dt_s must be > 0, got {self.dt_s}")
        for name in ("v_max_rad_s", "a_max_rad_s2", "j_max_rad_s3", "stop_a_max_rad_s2",
                     "stop_j_max_rad_s3"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (6,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ConfigError(f"{name}: expected 6 finite values > 0")
        if not (np.isfinite(self.stream_horizon_s) and self.stream_horizon_s >= self.dt_s):
            raise ConfigError(f"stream_horizon_s must be >= dt_s, got {self.stream_horizon_s}")
        if not (0.0 < self.stream_velocity_fraction <= 1.0):
            raise ConfigError("stream_velocity_fraction must lie in (0, 1]")


class JointSmoother:
    """Ruckig-based 6-DoF jerk-limited smoother; see the module docstring."""

    _GOAL, _STREAM, _STOP = 0, 1, 2

    def __init__(self, cfg: SmootherConfig | None = None) -> None:
        self.cfg = cfg or SmootherConfig()
        c = self.cfg
        self._otg = Ruckig(6, c.dt_s)
        self._inp = InputParameter(6)
        self._out = OutputParameter(6)
        self._vmax_cfg = np.asarray(c.v_max_rad_s, dtype=np.float64)
        self._vmax = self._vmax_cfg.copy()
        self._speed_scale = 1.0
        self._v_stream = c.stream_velocity_fraction * self._vmax
        self._lead_s = c.stream_horizon_s - c.dt_s
        self._inv_dt = 1.0 / c.dt_s
        self._amax_cfg = np.asarray(c.a_max_rad_s2, dtype=np.float64)
        self._jmax_cfg = np.asarray(c.j_max_rad_s3, dtype=np.float64)
        self._goal_v_cap: float | None = None
        self._goal_a_cap: float | None = None
        self._inp.max_velocity = list(c.v_max_rad_s)
        self._q = np.zeros(6)
        self._dq = np.zeros(6)
        self._ddq = np.zeros(6)
        self._prev_target: np.ndarray | None = None
        self._zeros = [0.0] * 6
        self.last_result: Result | None = None
        """Ruckig's result of the last cycle (Result.Error... when it braked instead)."""
        self.initialized = False
        self._mode = -1
        self._set_mode(self._GOAL)

    @property
    def speed_scale(self) -> float:
        """Fraction of ``v_max_rad_s`` in use (1 unless :meth:`set_speed_scale` lowered it)."""
        return self._speed_scale

    def set_speed_scale(self, scale: float) -> None:
        """Use ``scale`` x ``v_max_rad_s`` as the speed limits from the next cycle, (0, 1]
        (the safety supervisor's RECOVERY runs at reduced speed); 1 restores the configured
        limits. A current speed above a lowered limit is braked down by ruckig."""
        s = float(scale)
        if not (0.0 < s <= 1.0):
            raise LimitViolation(f"speed scale must be in (0, 1], got {scale!r}")
        if s == self._speed_scale:
            return
        self._speed_scale = s
        self._vmax = self._vmax_cfg * s
        self._v_stream = self.cfg.stream_velocity_fraction * self._vmax
        self._apply_limits()

    @property
    def goal_limits(self) -> tuple[float | None, float | None]:
        """The caps :meth:`set_goal_limits` set (rad/s, rad/s^2); None: the configured limits."""
        return self._goal_v_cap, self._goal_a_cap

    def set_goal_limits(self, v_rad_s: float | None = None, a_rad_s2: float | None = None) -> None:
        """Caps on every joint's speed and acceleration for :meth:`update` (a joint move's
        ``v`` and ``a``, as UR's ``movej``: with time synchronisation the leading joint reaches
        them, the others move slower), under the configured limits (and the speed scale);
        None: no cap. :meth:`track` and :meth:`stop_update` keep the configured limits."""
        caps = []
        for name, v, lo in (("v_rad_s", v_rad_s, MIN_GOAL_SPEED_RAD_S), ("a_rad_s2", a_rad_s2, MIN_GOAL_ACCEL_RAD_S2)):
            if v is not None:
                v = float(v)
                if not (math.isfinite(v) and v >= lo):
                    raise LimitViolation(f"{name} must be finite and >= {lo:g}, got {v!r}")
            caps.append(v)
        self._goal_v_cap, self._goal_a_cap = caps
        self._apply_limits()

    def _apply_limits(self) -> None:
        """Ruckig's speed and acceleration limits for the current mode."""
        inp, c = self._inp, self.cfg
        if self._mode == self._GOAL:
            v, a = self._vmax, self._amax_cfg
            if self._goal_v_cap is not None:
                v = np.minimum(v, self._goal_v_cap)
            if self._goal_a_cap is not None:
                a = np.minimum(a, self._goal_a_cap)
            inp.max_velocity = v.tolist()
            inp.max_acceleration = a.tolist()
        elif self._mode == self._STREAM:
            inp.max_velocity = self._vmax.tolist()
            inp.max_acceleration = list(c.a_max_rad_s2)
        else:
            inp.max_velocity = self._vmax.tolist()
            inp.max_acceleration = list(c.stop_a_max_rad_s2)

    @property
    def position(self) -> np.ndarray:
        """Commanded joint positions (rad) after the last cycle."""
        return self._q.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Commanded joint speeds (rad/s) after the last cycle."""
        return self._dq.copy()

    @property
    def acceleration(self) -> np.ndarray:
        """Commanded joint accelerations (rad/s^2) after the last cycle."""
        return self._ddq.copy()

    def _set_mode(self, mode: int) -> None:
        if mode == self._mode:
            return
        c, inp = self.cfg, self._inp
        if mode == self._STOP:
            inp.control_interface = ControlInterface.Velocity
            inp.synchronization = Synchronization.No
            inp.max_jerk = list(c.stop_j_max_rad_s3)
            inp.minimum_duration = None
        else:
            inp.control_interface = ControlInterface.Position
            inp.synchronization = Synchronization.Phase
            inp.max_jerk = list(c.j_max_rad_s3)
            inp.minimum_duration = c.stream_horizon_s if mode == self._STREAM else None
        inp.target_acceleration = self._zeros
        if mode != self._STREAM:
            self._prev_target = None
        self._mode = mode
        self._apply_limits()

    def reset(self, q_rad: np.ndarray, dq_rad_s: np.ndarray | None = None,
              ddq_rad_s2: np.ndarray | None = None) -> None:
        """Start from joint state ``q_rad`` (and speed, acceleration; default zero)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise LimitViolation(f"q_rad: expected 6 finite values, got {q_rad!r}")
        dq = np.zeros(6) if dq_rad_s is None else np.asarray(dq_rad_s, dtype=np.float64)
        ddq = np.zeros(6) if ddq_rad_s2 is None else np.asarray(ddq_rad_s2, dtype=np.float64)
        if dq.shape != (6,) or ddq.shape != (6,) or not (np.all(np.isfinite(dq)) and np.all(np.isfinite(ddq))):
            raise LimitViolation("dq_rad_s / ddq_rad_s2: expected 6 finite values")
        amax = np.asarray(self.cfg.a_max_rad_s2)
        self._q[:] = q
        self._dq[:] = np.clip(dq, -self._vmax, self._vmax)
        self._ddq[:] = np.clip(ddq, -amax, amax)
        inp = self._inp
        inp.current_position = self._q.tolist()
        inp.current_velocity = self._dq.tolist()
        inp.current_acceleration = self._ddq.tolist()
        self._prev_target = None
        self.initialized = True

    def _run(self) -> Result:
        """One ruckig cycle from the current input; the state advances only on success.

        After a failed calculation ruckig's output trajectory is left half-written while its
        cached input still matches the last good one, so the next cycle with that input would
        continue along the wreck (a brake that decelerated at the failed goal's 1e-3 rad/s^2
        while the position ran off by tens of radians). ``reset`` forces a fresh calculation."""
        try:
            res = self._otg.update(self._inp, self._out)
        except (RuckigError, RuntimeError, ValueError):
            self._otg.reset()
            return Result.Error
        if res not in _OK:
            self._otg.reset()
        if res in _OK:
            out = self._out
            self._q[:] = out.new_position
            self._dq[:] = out.new_velocity
            self._ddq[:] = out.new_acceleration
            out.pass_to_input(self._inp)
        return res

    def _brake_instead(self, res: Result) -> tuple[np.ndarray, np.ndarray]:
        q, dq = self.stop_update()
        self.last_result = res
        return q, dq

    def _check_target(self, q_target_rad: np.ndarray, op: str) -> np.ndarray | None:
        if not self.initialized:
            raise LimitViolation(f"JointSmoother.{op} before reset()")
        tgt = as_f64(q_target_rad)
        if tgt.shape != (6,) or not all_finite(tgt):
            return None
        return tgt

    def update(self, q_target_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One cycle toward the discrete joint goal ``q_target_rad`` (reached at rest);
        returns (q_next, dq_next) in rad, rad/s. For a target that moves every cycle use
        :meth:`track`."""
        tgt = self._check_target(q_target_rad, "update")
        if tgt is None:
            return self._brake_instead(Result.ErrorInvalidInput)
        self._set_mode(self._GOAL)
        inp = self._inp
        inp.target_position = tgt.tolist()
        inp.target_velocity = self._zeros
        res = self._run()
        if res not in _OK:
            return self._brake_instead(res)
        self.last_result = res
        return self._q.copy(), self._dq.copy()

    def track(self, q_target_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One cycle of following a *streamed* target (a new sample every cycle, e.g. the
        admittance controller's IK solution); returns (q_next, dq_next) in rad, rad/s.

        Ruckig plans, within v/a/j, to ``(p + v H, v, 0)`` in no less than ``H``, with ``v``
        the stream's finite-difference speed (see the module docstring). A held target
        (v = 0) is reached at rest. :meth:`update` and :meth:`stop_update` continue smoothly
        from the state this leaves.
        """
        tgt = self._check_target(q_target_rad, "track")
        if tgt is None:
            self._prev_target = None
            return self._brake_instead(Result.ErrorInvalidInput)
        self._set_mode(self._STREAM)
        inp = self._inp
        prev = self._prev_target
        if prev is None:
            inp.target_position = tgt.tolist()
            inp.target_velocity = self._zeros
        else:
            lim = self._v_stream  # np.minimum/maximum: np.clip costs ~5 us on a 6-vector
            v = np.minimum(np.maximum((tgt - prev) * self._inv_dt, -lim), lim)
            inp.target_position = (tgt + v * self._lead_s).tolist()
            inp.target_velocity = v.tolist()
        self._prev_target = tgt
        res = self._run()
        if res not in _OK and prev is not None:
            # the speed estimate made the target state infeasible: plan to the bare sample
            inp.target_position = tgt.tolist()
            inp.target_velocity = self._zeros
            res = self._run()
        if res not in _OK:
            self._prev_target = None
            return self._brake_instead(res)
        self.last_result = res
        return self._q.copy(), self._dq.copy()

    def take_exact(self, q_target_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """One cycle that lands exactly on ``q_target_rad`` if that stays within the speed
        (scaled), acceleration and jerk limits, by finite differences from the current state
        (for a stream that is smooth and feasible by construction, such as a planned
        straight-line move, which ruckig's stream follower would only distort); returns
        (q, dq), or None (nothing changed) when it would not: then use :meth:`track`."""
        tgt = self._check_target(q_target_rad, "take_exact")
        if tgt is None:
            return None
        inv = self._inv_dt
        v = (tgt - self._q) * inv
        a = (v - self._dq) * inv
        j = (a - self._ddq) * inv
        if (np.any(np.abs(v) > self._vmax) or np.any(np.abs(a) > self._amax_cfg)
                or np.any(np.abs(j) > self._jmax_cfg)):
            return None
        self._set_mode(self._STREAM)
        self._q[:] = tgt
        self._dq[:] = v
        self._ddq[:] = a
        inp = self._inp
        inp.current_position = self._q.tolist()
        inp.current_velocity = self._dq.tolist()
        inp.current_acceleration = self._ddq.tolist()
        self._prev_target = tgt
        self.last_result = Result.Working
        return self._q.copy(), self._dq.copy()

    def stop_update(self) -> tuple[np.ndarray, np.ndarray]:
        """One cycle of braking to zero joint speed (velocity interface, no synchronisation)."""
        if not self.initialized:
            raise LimitViolation("JointSmoother.stop_update before reset()")
        self._set_mode(self._STOP)
        self._inp.target_velocity = self._zeros
        res = self._run()
        if res not in _OK:  # cannot happen with a state ruckig produced itself; hold still
            self._dq[:] = 0.0
            self._ddq[:] = 0.0
            inp = self._inp
            inp.current_velocity = self._zeros
            inp.current_acceleration = self._zeros
        self.last_result = res
        return self._q.copy(), self._dq.copy()
