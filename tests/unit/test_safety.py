"""Safety supervisor: every rule trips, latching and reset semantics, watchdog, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pdlor.control.safety import SafetyConfig, SafetySupervisor
from pdlor.drivers.base import ArmState, SafetyMode
from pdlor.errors import ConfigError, LimitViolation
from pdlor.geometry import Pose

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
ZERO_W = np.zeros(6)


def _state(q=Q0, dq=None, mode=SafetyMode.NORMAL) -> ArmState:
    dq = np.zeros(6) if dq is None else dq
    return ArmState(0.0, np.asarray(q, float), np.asarray(dq, float), Pose.identity(), safety_mode=mode)


@pytest.fixture
def sup(ur10) -> SafetySupervisor:
    return SafetySupervisor(SafetyConfig(), ur10)


def test_nominal_state_is_ok(sup: SafetySupervisor) -> None:
    v = sup.check(_state(), ZERO_W, 0.0)
    assert v.ok and not v.protective_stop and not v.decelerate and v.reason is None


@pytest.mark.parametrize("wrench,word", [
    (np.array([80.0, 70.0, 0, 0, 0, 0]), "force"),  # norm 106 N > 100 N
    (np.array([0, 0, -100.5, 0, 0, 0]), "force"),
    (np.array([0, 0, 0, 0.8, 0.7, 0.0]), "torque"),  # norm 1.06 N*m > 1 N*m
    (np.array([np.nan, 0, 0, 0, 0, 0]), "wrench"),
])
def test_wrench_limits_latch_until_reset_and_cause_gone(sup, wrench, word) -> None:
    v = sup.check(_state(), wrench, 0.0)
    assert not v.ok and v.protective_stop and v.decelerate and word in v.reason
    assert sup.latched
    assert sup.reset() is False  # still over the limit
    assert sup.check(_state(), ZERO_W, 0.01).protective_stop  # latched although fine now
    assert sup.reason is not None and word in sup.reason
    assert sup.reset() is True
    assert sup.check(_state(), ZERO_W, 0.02).ok


def test_just_under_limits_is_ok(sup) -> None:
    assert sup.check(_state(), np.array([0, 0, -99.9, 0.0, 0.0, 0.99]), 0.0).ok


def test_joint_position_and_speed_limits(sup) -> None:
    q = Q0.copy()
    q[5] = 2 * np.pi + 0.01
    v = sup.check(_state(q=q), ZERO_W, 0.0)
    assert v.protective_stop and "joint 5" in v.reason
    assert sup.reset() is False
    sup.check(_state(), ZERO_W, 0.0)
    assert sup.reset() is True
    dq = np.zeros(6)
    dq[0] = 2.2  # > 120 deg/s
    v = sup.check(_state(dq=dq), ZERO_W, 0.0)
    assert v.protective_stop and "speed" in v.reason


def test_workspace_box(ur10) -> None:
    p = ur10.fk(Q0, "flange")[:3, 3]
    cfg = SafetyConfig(workspace_min_b_m=tuple(p - 0.1), workspace_max_b_m=(p[0] + 0.1, p[1] + 0.1, p[2] - 0.001))
    sup = SafetySupervisor(cfg, ur10)
    v = sup.check(_state(), ZERO_W, 0.0)
    assert v.protective_stop and "flange" in v.reason and "workspace" in v.reason


def test_robot_reported_stop_and_emergency_stop(sup) -> None:
    v = sup.check(_state(mode=SafetyMode.PROTECTIVE_STOP), ZERO_W, 0.0)
    assert v.protective_stop and "safety mode" in v.reason
    assert sup.reset() is False
    sup.check(_state(), ZERO_W, 0.0)
    assert sup.reset()
    sup.emergency_stop("operator pressed stop")
    v = sup.check(_state(), ZERO_W, 0.0)
    assert v.protective_stop and v.reason == "operator pressed stop"
    assert sup.reset() and sup.check(_state(), ZERO_W, 0.0).ok


def test_watchdog_decelerates_without_latching(sup) -> None:
    assert sup.check(_state(), ZERO_W, 100.0).ok  # not armed before the first command
    sup.feed_watchdog(0.0)
    assert sup.check(_state(), ZERO_W, 0.099).ok
    v = sup.check(_state(), ZERO_W, 0.101)
    assert not v.ok and v.decelerate and not v.protective_stop and "watchdog" in v.reason
    assert not sup.latched
    sup.feed_watchdog(0.15)  # a fresh command clears it by itself
    assert sup.check(_state(), ZERO_W, 0.16).ok


def test_validate_joint_command(sup, ur10) -> None:
    sup.validate_joint_command(Q0)
    for bad in ([np.nan] * 6, [0.0] * 5, Q0 + np.array([7.0, 0, 0, 0, 0, 0])):
        with pytest.raises(LimitViolation):
            sup.validate_joint_command(bad)
    # implied speed over dq_max: 0.01 rad in 2 ms = 5 rad/s
    with pytest.raises(LimitViolation, match="rad/s"):
        sup.validate_joint_command(Q0 + 0.01, _state(), 0.002)
    sup.validate_joint_command(Q0 + 0.001, _state(), 0.002)  # 0.5 rad/s is fine
    # FK outside the workspace
    p = ur10.fk(Q0, "flange")[:3, 3]
    tight = SafetySupervisor(SafetyConfig(workspace_min_b_m=tuple(p - 0.01), workspace_max_b_m=tuple(p + 0.01),
                                          workspace_frames=("flange",)), ur10)
    tight.validate_joint_command(Q0)
    with pytest.raises(LimitViolation, match="workspace"):
        tight.validate_joint_command(Q0 + np.array([0.1, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize("bad", [[np.nan] * 6, [np.inf] + [0.5] * 5, [0.5] * 5, [0.5] * 7,
                                 [-0.1] + [0.5] * 5, [1.1] + [0.5] * 5, None, "x"])
def test_validate_stiffness_action_rejects(sup, bad) -> None:
    with pytest.raises(LimitViolation):
        sup.validate_stiffness_action(bad)


def test_validate_stiffness_and_pose(sup, ur10) -> None:
    sup.validate_stiffness_action([0.0, 1.0, 0.5, 0.5, 0.5, 0.5])
    sup.validate_stiffness([5000.0] * 3 + [100.0] * 3)
    with pytest.raises(LimitViolation):
        sup.validate_stiffness([20000.0] * 3 + [100.0] * 3)
    T = ur10.fk(Q0, "flange")
    sup.validate_pose(T)
    bad_rot = T.copy()
    bad_rot[:3, :3] *= 1.1
    far = T.copy()
    far[2, 3] = 5.0
    for bad in (bad_rot, far, np.full((4, 4), np.nan), np.eye(3)):
        with pytest.raises(LimitViolation):
            sup.validate_pose(bad)


def test_bad_config_rejected() -> None:
    with pytest.raises(ConfigError):
        SafetyConfig(force_limit_n=0.0)
    with pytest.raises(ConfigError):
        SafetyConfig(workspace_min_b_m=(0, 0, 0), workspace_max_b_m=(1, 1, 0))
    with pytest.raises(ConfigError):
        dataclasses.replace(SafetyConfig(), dq_max_rad_s=(1.0,) * 5)
