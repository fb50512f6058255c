"""Ruckig joint smoother: limits respected over random targets, braking, feed-forward, bad
input."""

from __future__ import annotations

import numpy as np
import pytest
from pdlor.control.smoothing import JointSmoother, SmootherConfig
from pdlor.errors import ConfigError, LimitViolation

CFG = SmootherConfig()
V, A, J = (np.asarray(x) for x in (CFG.v_max_rad_s, CFG.a_max_rad_s2, CFG.j_max_rad_s3))
DT = CFG.dt_s


def _check_limits(qs: np.ndarray, dqs: np.ndarray, ddqs: np.ndarray, a_lim: np.ndarray, j_lim: np.ndarray) -> None:
    tol = 1e-6
    assert np.all(np.abs(dqs) <= V * (1 + tol) + 1e-9)
    assert np.all(np.abs(ddqs) <= a_lim * (1 + tol) + 1e-9)
    jerk = np.diff(ddqs, axis=0) / DT
    assert np.all(np.abs(jerk) <= j_lim * (1 + 1e-3) + 1e-6)
    # the reported velocity is the derivative of the position (trapezoid rule, jerk-limited)
    dq_fd = np.diff(qs, axis=0) / DT
    assert np.allclose(dq_fd, 0.5 * (dqs[1:] + dqs[:-1]), atol=J.max() * DT**2)


def test_random_targets_respect_velocity_acceleration_jerk() -> None:
    rng = np.random.default_rng(7)
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    qs, dqs, ddqs = [sm.position], [sm.velocity], [sm.acceleration]
    target = np.zeros(6)
    for k in range(6000):
        if k % 250 == 0:  # a new random goal every 0.5 s, often mid-motion
            target = rng.uniform(-1.5, 1.5, 6)
        q, dq = sm.update(target)
        qs.append(q)
        dqs.append(dq)
        ddqs.append(sm.acceleration)
        assert sm.last_result is not None and int(sm.last_result) >= 0
    _check_limits(np.array(qs), np.array(dqs), np.array(ddqs), A, J)
    # and it does reach a goal it is given time for
    for _ in range(2000):
        q, dq = sm.update(target)
    assert np.allclose(q, target, atol=1e-9) and np.allclose(dq, 0.0, atol=1e-9)


def test_streamed_target_is_followed_exactly_within_limits() -> None:
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    t = np.arange(3000) * DT
    for tk in t:  # 0.2 rad, 0.5 Hz from rest: at most 0.63 rad/s and 2 rad/s^2
        tgt = 0.2 * (1 - np.cos(np.pi * tk)) * np.ones(6)
        q, dq = sm.track(tgt)
        assert np.array_equal(q, tgt)
        assert np.all(np.abs(dq) <= V)


def test_streamed_step_is_caught_up_within_velocity_and_acceleration_limits() -> None:
    sm = JointSmoother(CFG)
    sm.reset(np.zeros(6))
    qs, dqs, ddqs = [], [], []
    tgt = np.array([0.3, -0.2, 0.5, 0.05, -0.4, 0.0])
    for _ in range(1000):
        q, dq = sm.track(tgt)
        qs.append(q)
        dqs.append(dq)
        ddqs.append(sm.acceleration)
    qs, dqs, ddqs = np.array(qs), np.array(dqs), np.array(ddqs)
    assert np.all(np.abs(dqs) <= V * (1 + 1e-9)) and np.all(np.abs(ddqs) <= A * (1 + 1e-9))
    assert np.allclose(qs[-1], tgt, atol=1e-12) and np.allclose(dqs[-1], 0.0, atol=1e-12)
    overshoot = np.max((qs - tgt) * np.sign(tgt), axis=0)
    assert np.all(overshoot <= 0.01 * np.abs(tgt) + 1e-3)
    # ruckig continues smoothly from the tracked state
    q, dq = sm.update(tgt + 0.1)
    assert np.abs(q - tgt).max() < 1e-3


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
    sm.reset(np.zeros(6))
    for _ in range(100):
        sm.update(np.ones(6))
    a_before = sm.acceleration
    sm.update(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert np.all(sm.acceleration < a_before)  # this cycle brakes instead
    with pytest.raises(LimitViolation):
        sm.reset(np.zeros(5))
    with pytest.raises(ConfigError):
        SmootherConfig(v_max_rad_s=(0.0,) * 6)
