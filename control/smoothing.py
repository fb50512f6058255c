"""Jerk-limited joint smoothing with ruckig, one control cycle per call (online trajectory
generation, ruckig's real-time pattern: preallocated InputParameter/OutputParameter, the
output passed back to the input every cycle).

* :meth:`JointSmoother.update` moves toward a joint target (position interface). With
  ``feedforward_velocity`` the target's own rate, estimated from consecutive targets and
  clipped below ``v_max``, is passed as ruckig's target velocity, so a continuously moving
  target (the admittance controller's IK output) is tracked with little lag instead of being
  approached to a stop every cycle.
* :meth:`JointSmoother.stop_update` is one cycle of decelerating to zero velocity (velocity
  interface, no synchronisation: every joint brakes as fast as its limits allow), for the
  watchdog and protective stops.

The smoother's state is the command, not the measured arm: the arm is expected to track it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    Synchronization,
)

from pdlor.control._fast import all_finite
from pdlor.errors import ConfigError, LimitViolation

Vec6 = tuple[float, float, float, float, float, float]

# Defaults below the UR10's rated joint limits (120/120/180/180/180/180 deg/s).
UR10_SMOOTH_V_MAX_RAD_S = (1.0, 1.0, 1.5, 1.5, 1.5, 1.5)
UR10_SMOOTH_A_MAX_RAD_S2 = (4.0, 4.0, 6.0, 6.0, 6.0, 6.0)
UR10_SMOOTH_J_MAX_RAD_S3 = (40.0, 40.0, 60.0, 60.0, 60.0, 60.0)


@dataclass(frozen=True)
class SmootherConfig:
    """Ruckig limits per joint and the control period."""

    dt_s: float = 0.002
    """Control period (s); 500 Hz."""
    v_max_rad_s: Vec6 = UR10_SMOOTH_V_MAX_RAD_S
    """Joint speed limits (rad/s)."""
    a_max_rad_s2: Vec6 = UR10_SMOOTH_A_MAX_RAD_S2
    """Joint acceleration limits (rad/s^2)."""
    j_max_rad_s3: Vec6 = UR10_SMOOTH_J_MAX_RAD_S3
    """Joint jerk limits (rad/s^3)."""
    stop_a_max_rad_s2: Vec6 = (20.0, 20.0, 20.0, 20.0, 20.0, 20.0)
    """Deceleration limit of stop_update (rad/s^2): braking from speed v takes about
    v / stop_a + stop_a / stop_j seconds (35 ms from 0.3 rad/s with the defaults)."""
    stop_j_max_rad_s3: Vec6 = (1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 1000.0)
    """Jerk limit of stop_update (rad/s^3)."""
    feedforward_velocity: bool = True
    """Pass the target's finite-difference rate as ruckig's target velocity."""
    feedforward_fraction: float = 0.95
    """Clip of the feed-forward speed, as a fraction of v_max."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise ConfigError(f"dt_s must be > 0, got {self.dt_s}")
        for name in ("v_max_rad_s", "a_max_rad_s2", "j_max_rad_s3", "stop_a_max_rad_s2",
                     "stop_j_max_rad_s3"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (6,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ConfigError(f"{name}: expected 6 finite values > 0")
        if not (0.0 < self.feedforward_fraction < 1.0):
            raise ConfigError("feedforward_fraction must lie in (0, 1)")


class JointSmoother:
    """Ruckig-based 6-DoF jerk-limited smoother; see the module docstring."""

    def __init__(self, cfg: SmootherConfig | None = None) -> None:
        self.cfg = cfg or SmootherConfig()
        c = self.cfg
        self._otg = Ruckig(6, c.dt_s)
        self._inp = InputParameter(6)
        self._out = OutputParameter(6)
        self._vmax = np.asarray(c.v_max_rad_s, dtype=np.float64)
        self._amax = np.asarray(c.a_max_rad_s2, dtype=np.float64)
        self._inp.max_velocity = list(c.v_max_rad_s)
        self._inp.max_acceleration = list(c.a_max_rad_s2)
        self._inp.max_jerk = list(c.j_max_rad_s3)
        self._q = np.zeros(6)
        self._dq = np.zeros(6)
        self._ddq = np.zeros(6)
        self._prev_target: np.ndarray | None = None
        self._zeros = [0.0] * 6
        self.last_result: Result | None = None
        self.initialized = False
        self._mode_velocity = False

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
        return self._ddq.copy()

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
        self._q[:] = q
        self._dq[:] = np.clip(dq, -self._vmax, self._vmax)
        self._ddq[:] = ddq
        inp = self._inp
        inp.current_position = self._q.tolist()
        inp.current_velocity = self._dq.tolist()
        inp.current_acceleration = self._ddq.tolist()
        self._prev_target = None
        self.initialized = True

    def _finish(self, res: Result) -> tuple[np.ndarray, np.ndarray]:
        self.last_result = res
        if res in (Result.Working, Result.Finished):
            out = self._out
            self._q[:] = out.new_position
            self._dq[:] = out.new_velocity
            self._ddq[:] = out.new_acceleration
            out.pass_to_input(self._inp)
        return self._q.copy(), self._dq.copy()

    def update(self, q_target_rad: np.ndarray, feedforward: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One cycle toward ``q_target_rad``; returns (q_next, dq_next) in rad, rad/s.

        ``feedforward`` overrides ``cfg.feedforward_velocity`` for this call: use it for a
        streamed, continuously moving target; leave it off for discrete goals (a far goal
        with a feed-forward speed would be reached at speed and overshot).

        A non-finite target or a ruckig error makes this cycle a :meth:`stop_update`
        (``last_result`` tells which). Never raises in the loop.
        """
        if not self.initialized:
            raise LimitViolation("JointSmoother.update before reset()")
        tgt = np.asarray(q_target_rad, dtype=np.float64)
        if tgt.shape != (6,) or not all_finite(tgt):
            self._prev_target = None
            return self.stop_update()
        inp = self._inp
        if self._mode_velocity:
            inp.control_interface = ControlInterface.Position
            inp.synchronization = Synchronization.Time
            inp.max_acceleration = list(self.cfg.a_max_rad_s2)
            inp.max_jerk = list(self.cfg.j_max_rad_s3)
            self._mode_velocity = False
        use_ff = self.cfg.feedforward_velocity if feedforward is None else feedforward
        if use_ff and self._prev_target is not None:
            lim = self.cfg.feedforward_fraction * self._vmax
            v_ff = np.clip((tgt - self._prev_target) / self.cfg.dt_s, -lim, lim)
            inp.target_velocity = v_ff.tolist()
        else:
            inp.target_velocity = self._zeros
        self._prev_target = tgt.copy()
        inp.target_position = tgt.tolist()
        inp.target_acceleration = self._zeros
        res = self._otg.update(inp, self._out)
        if res not in (Result.Working, Result.Finished):
            q, dq = self.stop_update()
            self.last_result = res
            return q, dq
        return self._finish(res)

    def track(self, q_target_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One cycle of following a *streamed* target (a new sample every cycle, e.g. the
        admittance controller's IK solution); returns (q_next, dq_next).

        Ruckig re-planning toward a target that keeps moving lags it by tens of mrad (its
        plan assumes the target stops), which would add delay inside the force loop. So a
        stream is followed exactly whenever landing on the new sample needs no more than
        ``v_max`` and ``a_max`` from the current command; otherwise each joint catches up
        acceleration-limited (the time-optimal braking speed ``sqrt(2 a |e|)`` plus the
        stream's own speed), within ``v_max`` and ``a_max``. Jerk is not limited on this
        path: a force impact is a step in the admittance acceleration. The ruckig state is
        kept in step, so :meth:`update` and :meth:`stop_update` continue smoothly.
        """
        if not self.initialized:
            raise LimitViolation("JointSmoother.track before reset()")
        tgt = np.asarray(q_target_rad, dtype=np.float64)
        if tgt.shape != (6,) or not all_finite(tgt):
            self._prev_target = None
            return self.stop_update()
        dt = self.cfg.dt_s
        vmax, amax = self._vmax, self._amax
        v_land = (tgt - self._q) / dt
        dv = v_land - self._dq
        if (np.abs(v_land) <= vmax).all() and (np.abs(dv) <= amax * dt).all():
            v_new = v_land
            self.last_result = Result.Working
        else:
            lim = self.cfg.feedforward_fraction * vmax
            if self._prev_target is None:
                v_t = np.zeros(6)
            else:
                v_t = np.clip((tgt - self._prev_target) / dt, -lim, lim)
            e = tgt - self._q
            v_des = v_t + np.sign(e) * np.minimum(np.abs(e) / dt, np.sqrt(2.0 * amax * np.abs(e)))
            v_new = np.clip(np.clip(v_des, self._dq - amax * dt, self._dq + amax * dt), -vmax, vmax)
            self.last_result = Result.Working
        self._prev_target = tgt.copy()
        self._ddq[:] = (v_new - self._dq) / dt
        if v_new is v_land:
            self._q[:] = tgt
        else:
            self._q += 0.5 * (self._dq + v_new) * dt
        self._dq[:] = v_new
        inp = self._inp
        inp.current_position = self._q.tolist()
        inp.current_velocity = self._dq.tolist()
        inp.current_acceleration = self._ddq.tolist()
        return self._q.copy(), self._dq.copy()

    def stop_update(self) -> tuple[np.ndarray, np.ndarray]:
        """One cycle of braking to zero joint speed (velocity interface, no synchronisation)."""
        if not self.initialized:
            raise LimitViolation("JointSmoother.stop_update before reset()")
        inp = self._inp
        if not self._mode_velocity:
            inp.control_interface = ControlInterface.Velocity
            inp.synchronization = Synchronization.No
            inp.max_acceleration = list(self.cfg.stop_a_max_rad_s2)
            inp.max_jerk = list(self.cfg.stop_j_max_rad_s3)
            self._mode_velocity = True
        inp.target_velocity = self._zeros
        inp.target_acceleration = self._zeros
        self._prev_target = None
        return self._finish(self._otg.update(inp, self._out))
