"""Ruckig joint smoother: speed, acceleration and jerk limits over random goals, random moving
streams and steps (finite differences of the commanded positions, as the arm sees them), the
lag behind smooth streams, braking, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from ruckig import Result

from pdlor.control.safety import UR10_DQ_MAX_RAD_S
from pdlor.control.smoothing import JointSmoother, SmootherConfig
from pdlor.errors import ConfigError, LimitViolation

CFG = SmootherConfig()
V, A, J = (np.asarray(x) for x in (CFG.v_max_rad_s, CFG.a_max_rad_s2, CFG.j_max_rad_s3))
DT = CFG.dt_s


def check_command_limits(qs: np.ndarray, v_lim: np.ndarray = V, a_lim: np.ndarray = A,
                         j_lim: np.ndarray = J) -> None:
    """|dq| <= v, |ddq| <= a, |dddq| <= j for the finite differences of a commanded joint
    stream (rows = cycles). The differences of samples of a jerk-limited trajectory are
    averages of its derivatives, so they obey the same bounds; 1e-6 relative tolerance
    covers rounding."""
    for order, lim in ((1, v_lim), (2, a_lim), (3, j_lim)):
        d = np.diff(qs, n=order, axis=0) / DT**order
        ratio = float(np.max(np.abs(d) / lim))
        assert ratio <= 1.0 + 1e-6, f"order {order}: {ratio:.6f} x limit"


def _check_states(dqs: np.ndarray, ddqs: np.ndarray, a_lim: np.ndarray = A, j_lim: np.ndarray = J) -> None:
    assert np.all(np.abs(dqs) <= V * (1 + 1e-9))
    assert np.all(np.abs(ddqs) <= a_lim * (1 + 1e-9))
    assert np.all(np.abs(np.diff(ddqs, axis=0)) / DT <= j_lim * (1 + 1e-6))


def test_default_limits_are_below_the_ur10_rated_speeds() -> None:
    assert np.all(V < np.asarray(UR10_DQ_MAX_RAD_S)) and np.all(V >= 0.9 * np.asarray(UR10_DQ_MAX_RAD_S))
    assert np.all(J / A >= 50.0)  # full acceleration within 20 ms: contacts are not smeared


def test_random_goals_respect_velocity_acceleration_jerk() -> None:
    rng = np.random.default_rng(7)
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    qs, dqs, ddqs = [sm.position], [sm.velocity], [sm.acceleration]
    target = np.zeros(6)
    for k in range(3000):
        if k % 150 == 0:  # a new random goal every 0.3 s, often mid-motion
            target = rng.uniform(-1.5, 1.5, 6)
        q, dq = sm.update(target)
        qs.append(q)
        dqs.append(dq)
        ddqs.append(sm.acceleration)
        assert sm.last_result in (Result.Working, Result.Finished)
    qs, dqs, ddqs = np.array(qs), np.array(dqs), np.array(ddqs)
    check_command_limits(qs)
    _check_states(dqs, ddqs)
    assert np.max(np.abs(dqs) / V) > 0.99  # the limits were actually reached
    for _ in range(1000):
        q, dq = sm.update(target)
    assert np.allclose(q, target, atol=1e-9) and np.allclose(dq, 0.0, atol=1e-9)


def _random_stream(rng: np.random.Generator, n: int) -> np.ndarray:
    """Sum of random sinusoids per joint (0.2-3 Hz, up to 0.05 rad) plus random jumps of up to
    0.05 rad: partly within the limits, partly (the jumps, the fast components) far beyond."""
    t = np.arange(n)[:, None] * DT
    s = np.zeros((n, 6))
    for _ in range(4):
        f = rng.uniform(0.2, 3.0, 6)
        s += rng.uniform(0.0, 0.0125, 6) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi, 6))
    jumps = np.zeros((n, 6))
    for k in rng.choice(n, 6, replace=False):
        jumps[k:] += rng.uniform(-0.05, 0.05, 6)
    return s + jumps


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_moving_streams_respect_velocity_acceleration_jerk(seed: int) -> None:
    rng = np.random.default_rng(seed)
    stream = _random_stream(rng, 2500) + rng.uniform(-2, 2, 6)
    sm = JointSmoother(CFG)
    sm.reset(stream[0])
    qs, dqs, ddqs = [sm.position], [sm.velocity], [sm.acceleration]
    for p in stream:
        q, dq = sm.track(p)
        qs.append(q)
        dqs.append(dq)
        ddqs.append(sm.acceleration)
        assert sm.last_result in (Result.Working, Result.Finished)
    qs, dqs, ddqs = np.array(qs), np.array(dqs), np.array(ddqs)
    check_command_limits(qs)
    _check_states(dqs, ddqs)
    # the raw stream is far outside the limits (so the smoother really shaped it) ...
    assert np.max(np.abs(np.diff(stream, 3, axis=0)) / DT**3 / J) > 10
    # ... and it is followed: never far behind, and on it once it holds still
    assert np.abs(qs[1:] - stream).max() < 0.1
    for _ in range(300):
        q, dq = sm.track(stream[-1])
    assert np.allclose(q, stream[-1], atol=1e-9) and np.allclose(dq, 0.0, atol=1e-9)


def _joint_sine(amp_rad: np.ndarray, f_hz: float, n: int, q0: np.ndarray) -> np.ndarray:
    t = np.arange(n)[:, None] * DT
    return q0 + amp_rad * np.sin(2 * np.pi * f_hz * t)


AMP = np.array([3e-3, -2.5e-3, 2e-3, 3e-3, 1e-3, 3e-3])  # ~3 mm at the flange, per joint


@pytest.mark.parametrize(("amp_scale", "f_hz", "lag_bound_rad"), [
    (1.0, 0.5, 0.005e-3),  # measured 0.00006 mrad
    (1.0, 1.0, 0.005e-3),  # measured 0.0005 mrad
    (1.0, 2.0, 0.03e-3),   # measured 0.0034 mrad
    (3.3, 2.0, 0.1e-3),    # 10 mrad amplitude: measured 0.014 mrad
])
def test_smooth_stream_is_tracked_with_small_lag(amp_scale: float, f_hz: float, lag_bound_rad: float) -> None:
    q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    n = 2500
    stream = _joint_sine(amp_scale * AMP, f_hz, n, q0)
    sm = JointSmoother(CFG)
    # start on the stream's state (a sine starting at rest would be a velocity step)
    sm.reset(stream[0], 2 * np.pi * f_hz * amp_scale * AMP)
    qs = np.array([sm.track(p)[0] for p in stream])
    lag = np.abs(qs - stream)[100:]  # after the 0.2 s the speed estimate needs to settle
    assert lag.max() < lag_bound_rad, f"lag {lag.max() * 1e3:.3f} mrad"
    check_command_limits(np.vstack([stream[:1], qs]))


def test_streamed_step_is_caught_up_within_limits_without_overshoot() -> None:
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    tgt = np.array([0.3, -0.2, 0.5, 0.05, -0.4, 0.0])
    qs = [sm.position]
    for _ in range(1000):
        qs.append(sm.track(tgt)[0])
    qs = np.array(qs)
    check_command_limits(qs)
    assert np.allclose(qs[-1], tgt, atol=1e-9) and np.allclose(sm.velocity, 0.0, atol=1e-9)
    overshoot = np.max((qs - tgt) * np.sign(tgt), axis=0)
    assert np.all(overshoot <= 1e-9)
    # time synchronisation: the joints arrive together, so the path is a straight line in q
    mid = qs[len(qs) // 8]
    frac = mid[tgt != 0] / tgt[tgt != 0]
    assert np.ptp(frac) < 1e-6 and 0.05 < frac[0] < 0.95


def test_stream_that_stops_is_not_overshot() -> None:
    """A ramp at 0.5 rad/s that stops dead: the speed estimate drops to zero at once, the
    command brakes jerk-limited and stays within a small overshoot."""
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6), np.full(6, 0.5))
    qs = [sm.position]
    for k in range(1, 400):
        qs.append(sm.track(np.full(6, 0.5 * min(k, 200) * DT))[0])
    qs = np.array(qs)
    check_command_limits(qs)
    end = 0.5 * 200 * DT
    # no more than the jerk-limited braking distance from 0.5 rad/s (v^2/2a + v a/2j)
    brake = float(np.max(0.5**2 / (2 * A) + 0.5 * A / (2 * J)))
    assert qs.max() - end < 1.05 * brake + 0.5 * DT
    assert np.allclose(qs[-1], end, atol=1e-9)


def test_switching_between_goal_stream_and_stop_is_smooth() -> None:
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    qs = [sm.position]
    for _ in range(300):
        qs.append(sm.update(np.full(6, 0.5))[0])
    for _ in range(300):
        qs.append(sm.track(qs[-1] + 0.2 * DT)[0])
    for _ in range(100):
        qs.append(sm.stop_update()[0])
    for _ in range(300):
        qs.append(sm.update(np.full(6, -0.2))[0])
    qs = np.array(qs)
    a_lim = np.maximum(A, CFG.stop_a_max_rad_s2)
    check_command_limits(qs, V, a_lim, np.maximum(J, CFG.stop_j_max_rad_s3))


@pytest.mark.parametrize("v0", [0.1, 0.3, 0.8])
def test_stop_update_brakes_to_zero_within_the_analytic_time(v0: float) -> None:
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    for k in range(1500):  # follow a ramp until the speed is v0 on every joint
        q, dq = sm.track(np.full(6, v0 * k * DT))
    assert np.allclose(np.abs(dq), v0, rtol=0.05)
    a_s, j_s = np.asarray(CFG.stop_a_max_rad_s2), np.asarray(CFG.stop_j_max_rad_s3)
    t_bound = float(np.max(v0 / a_s + a_s / j_s)) + 2 * DT
    dqs, ddqs = [], []
    n = 0
    while np.abs(dq).max() > 1e-9 and n < 1000:
        q, dq = sm.stop_update()
        dqs.append(dq)
        ddqs.append(sm.acceleration)
        n += 1
    assert n * DT <= t_bound
    assert np.all(np.abs(np.array(ddqs)) <= a_s * (1 + 1e-6))
    # speed magnitude never increases while braking
    assert np.all(np.diff(np.abs(np.array(dqs)), axis=0) <= 1e-9)
    # standing still afterwards, and position updates resume from the stop
    q_stop = q.copy()
    for _ in range(10):
        q, dq = sm.stop_update()
    assert np.allclose(q, q_stop) and np.allclose(dq, 0.0)
    q, dq = sm.update(q_stop + 0.1)
    assert np.abs(q - q_stop).max() < 1e-3


def test_bad_target_brakes_and_bad_config_raises() -> None:
    sm = JointSmoother(CFG)
    with pytest.raises(LimitViolation):
        sm.update(np.zeros(6))  # before reset
    with pytest.raises(LimitViolation):
        sm.track(np.zeros(6))
    sm.reset(np.zeros(6))
    for _ in range(100):
        sm.update(np.ones(6))
    a_before = sm.acceleration
    sm.update(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert sm.last_result == Result.ErrorInvalidInput
    assert np.all(sm.acceleration < a_before)  # this cycle brakes instead
    a_before = sm.acceleration
    sm.track(np.array([0, 0, np.inf, 0, 0, 0]))
    assert sm.last_result == Result.ErrorInvalidInput and np.all(sm.acceleration < a_before)
    with pytest.raises(LimitViolation):
        sm.reset(np.zeros(5))
    with pytest.raises(ConfigError):
        SmootherConfig(v_max_rad_s=(0.0,) * 6)
    with pytest.raises(ConfigError):
        SmootherConfig(stream_horizon_s=0.001)


def test_a_goal_ruckig_cannot_plan_from_a_moving_arm_brakes_sanely():
    """New caps of 1e-3 rad/s and rad/s^2 while a joint turns at 0.4 rad/s: ruckig finds no
    profile. Its output trajectory was then left half-written and the brake that followed ran
    along it, decelerating at the failed goal's 1e-3 rad/s^2 while the position ran off by tens
    of radians (and, in the daemon, past the joint speed limit). Now every cycle stays within
    the speed limits and the position moves by no more than its speed allows."""
    from pdlor.control.smoothing import JointSmoother

    s = JointSmoother()
    q0 = np.array([-2.9586, -1.8456, 2.1917, -1.9169, -1.5708, -1.3878])
    s.reset(q0)
    goal = q0 + np.array([0.5, 0, 0, 0, 0, 0])
    s.set_goal_limits(1.0, 1.4)
    for _ in range(150):
        q_prev, _ = s.update(goal)
    s.set_goal_limits(1e-3, 1e-3)
    vmax = np.asarray(s.cfg.v_max_rad_s)
    for _ in range(1500):
        q, dq = s.update(goal)
        assert np.all(np.isfinite(q)) and np.all(np.abs(dq) <= vmax + 1e-9)
        assert np.all(np.abs(q - q_prev) <= vmax * 0.002 + 1e-9)
        q_prev = q
    assert abs(q[0] - q0[0]) < 1.5  # it slowed down near the goal instead of running away


def test_goal_caps_below_the_minimum_are_refused():
    from pdlor.control.smoothing import MIN_GOAL_ACCEL_RAD_S2, MIN_GOAL_SPEED_RAD_S, JointSmoother

    s = JointSmoother()
    for v, a in ((5e-324, None), (None, 1e-300), (0.5 * MIN_GOAL_SPEED_RAD_S, None), (None, 0.0)):
        with pytest.raises(LimitViolation, match=">="):
            s.set_goal_limits(v, a)
    s.set_goal_limits(MIN_GOAL_SPEED_RAD_S, MIN_GOAL_ACCEL_RAD_S2)
