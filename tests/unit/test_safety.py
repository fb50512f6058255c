"""Safety supervisor: every rule trips, latching and reset semantics, recovery, watchdog, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdlor.control.safety import OK, SafetyConfig, SafetySupervisor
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


@pytest.mark.parametrize("q,dq,wrench,why", [
    (Q0 + np.array([np.nan, 0, 0, 0, 0, 0]), None, ZERO_W, "joint position not finite"),
    (Q0[:5], None, ZERO_W, "joint position not finite or not 6 values"),
    (Q0, np.array([0, 0, np.inf, 0, 0, 0]), ZERO_W, "joint speed not finite"),
    (Q0, np.zeros(5), ZERO_W, "joint speed not finite or not 6 values"),
    (Q0, None, np.array([0, 0, 0, 0, -np.inf, 0]), "wrench not finite"),
    (Q0, None, np.zeros(7), "wrench not finite or not 6 values"),
])
def test_a_non_finite_or_misshapen_state_stops_with_its_reason(ur10, q, dq, wrench, why) -> None:
    sup = SafetySupervisor(SafetyConfig(recovery_enabled=False), ur10)
    st = ArmState(0.0, np.asarray(q, float), np.zeros(6) if dq is None else np.asarray(dq, float), Pose.identity())
    v = sup.check(st, wrench, 0.0)
    assert not v.ok and v.protective_stop and why in v.reason


@pytest.mark.parametrize("wrench,word", [
    (np.array([80.0, 70.0, 0, 0, 0, 0]), "force"),  # norm 106 N > 100 N
    (np.array([0, 0, -100.5, 0, 0, 0]), "force"),
    (np.array([0, 0, 0, 0.8, 0.7, 0.0]), "torque"),  # norm 1.06 N*m > 1 N*m
    (np.array([np.nan, 0, 0, 0, 0, 0]), "wrench"),
])
def test_wrench_limits_latch_until_reset_and_cause_gone(ur10, wrench, word) -> None:
    sup = SafetySupervisor(SafetyConfig(recovery_enabled=False), ur10)  # the plain latch
    v = sup.check(_state(), wrench, 0.0)
    assert not v.ok and v.protective_stop and v.decelerate and word in v.reason
    assert sup.latched
    assert sup.reset() is False  # still over the limit
    assert sup.check(_state(), ZERO_W, 0.01).protective_stop  # latched although fine now
    assert sup.reason is not None and word in sup.reason
    assert sup.reset() is True
    assert sup.check(_state(), ZERO_W, 0.02).ok and not sup.recovery


def test_non_finite_wrench_is_never_recovered(sup) -> None:
    sup.check(_state(), np.array([np.nan, 0, 0, 0, 0, 0]), 0.0)
    assert sup.reset() is False and sup.latched and not sup.recovery


@pytest.mark.parametrize("wrench", [np.array([80.0, 70.0, 0, 0, 0, 0]), np.array([0, 0, 0, 0.8, 0.7, 0.0])])
def test_reset_while_the_wrench_persists_enters_recovery(sup, wrench) -> None:
    wrench = 1.5 * wrench  # 159 N or 1.59 N*m
    assert sup.check(_state(), wrench, 0.0).protective_stop
    assert sup.reset() is True and sup.recovery and not sup.latched
    v = sup.check(_state(), wrench, 0.01)  # same wrench: motion allowed, at reduced speed
    assert v.ok and v.recovery and not v.decelerate and not v.protective_stop
    assert v.reason.startswith("recovery:") and sup.reason.startswith("recovery:")
    v = sup.check(_state(), 0.9 * wrench, 0.02)  # less: still recovering (the best level drops)
    assert v.recovery and not sup.latched
    v = sup.check(_state(), 0.91 * wrench, 0.03)  # back up by less than the margin: tolerated
    assert v.recovery, v
    for k in range(5):  # rises further (judged on a ~3-tick average): latched again
        v = sup.check(_state(), 1.6 * wrench, 0.04 + 0.002 * k)
        if v.protective_stop:
            break
    assert k <= 2 and v.protective_stop and sup.latched and not sup.recovery and "rose during recovery" in v.reason
    assert sup.reset() is True and sup.recovery  # and may be recovered from again
    v = sup.check(_state(), 0.5 * wrench, 0.06)  # under the limit: NORMAL by itself
    assert v == OK and not sup.recovery and not sup.latched


def test_force_recovery_turns_into_torque_recovery_and_other_rules_still_trip(sup) -> None:
    sup.check(_state(), np.array([0, 0, 120.0, 2.0, 0, 0]), 0.0)  # force (checked first) and torque
    assert sup.reset() and sup.recovery
    v = sup.check(_state(), np.array([0, 0, 60.0, 1.5, 0, 0]), 0.01)  # force fine, torque still over
    assert v.recovery and not sup.latched
    dq = np.zeros(6)
    dq[0] = 2.2  # any other violation latches at once
    v = sup.check(_state(dq=dq), np.array([0, 0, 60.0, 1.5, 0, 0]), 0.02)
    assert v.protective_stop and "speed" in v.reason and not sup.recovery


def test_estop_and_robot_stop_are_not_recovered(sup) -> None:
    sup.check(_state(mode=SafetyMode.PROTECTIVE_STOP), ZERO_W, 0.0)
    assert sup.reset() is False
    sup.check(_state(), ZERO_W, 0.0)
    assert sup.reset() is True and not sup.recovery
    sup.check(_state(), np.array([0, 0, 150.0, 0, 0, 0]), 0.0)
    assert sup.reset(allow_recovery=False) is False and sup.latched  # e.g. an episode reset


def _move_ft_along(ur10, q, d_b, rot_b=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Joint target that moves the ft_sensor origin by d_b and turns it by rot_b (base, small)."""
    J = ur10.jacobian(q, "ft_sensor")
    return q + np.linalg.solve(J, np.concatenate([d_b, rot_b]))


def test_recovery_accepts_only_targets_that_back_away_from_the_contact(sup, ur10) -> None:
    R = ur10.fk(Q0, "ft_sensor")[:3, :3]
    f_b = np.array([0.0, 0.0, 150.0])  # the contact pushes the tool up (+z base): it touches from below
    w_ft = np.concatenate([R.T @ f_b, np.zeros(3)])
    assert sup.recovery_violation(Q0 + 0.1) is None  # not in recovery: nothing to judge
    sup.check(_state(), w_ft, 0.0)
    assert sup.reset() and sup.recovery
    up = _move_ft_along(ur10, Q0, np.array([0.0, 0.0, 0.005]))
    down = _move_ft_along(ur10, Q0, np.array([0.0, 0.0, -0.005]))
    sideways = _move_ft_along(ur10, Q0, np.array([0.005, 0.0, 0.0]))
    slanted = _move_ft_along(ur10, Q0, np.array([0.002, 0.0, 0.005]))  # 22 deg off the force
    assert sup.recovery_violation(up) is None
    assert sup.recovery_violation(slanted) is None
    assert "toward" in sup.recovery_violation(down) or "away" in sup.recovery_violation(down)
    assert sup.recovery_violation(sideways) is not None
    assert sup.recovery_violation(Q0) is not None  # standing still does not recover
    # a torque about base x: turning along it is accepted, against it refused
    sup2 = SafetySupervisor(SafetyConfig(), ur10)
    t_b = np.array([2.0, 0.0, 0.0])
    sup2.check(_state(), np.concatenate([np.zeros(3), R.T @ t_b]), 0.0)
    assert sup2.reset() and sup2.recovery
    assert sup2.recovery_violation(_move_ft_along(ur10, Q0, np.zeros(3), np.array([0.01, 0, 0]))) is None
    assert sup2.recovery_violation(_move_ft_along(ur10, Q0, np.zeros(3), np.array([-0.01, 0, 0]))) is not None


def test_recovery_refuses_a_retreat_that_also_pushes_or_turns_into_the_contact(ur10) -> None:
    """Either test passing used to accept: a push 2 cm further into a 150 N contact passed when
    it also turned a little along a small (within-limit) torque."""
    R = ur10.fk(Q0, "ft_sensor")[:3, :3]
    f_b, t_b = np.array([0.0, 0.0, 150.0]), np.array([0.0, 0.0, 0.2])  # force over, torque within
    sup = SafetySupervisor(SafetyConfig(), ur10)
    sup.check(_state(), np.concatenate([R.T @ f_b, R.T @ t_b]), 0.0)
    assert sup.reset() and sup.recovery
    turn = np.array([0.0, 0.0, 0.005])
    into_and_turn = _move_ft_along(ur10, Q0, np.array([0.0, 0.0, -0.02]), turn)
    why = sup.recovery_violation(into_and_turn)
    assert why is not None and "pushes further into the contact" in why
    assert sup.recovery_violation(_move_ft_along(ur10, Q0, np.array([0.0, 0.0, 0.01]), turn)) is None
    # backing away while turning against a significant torque is refused too
    against = _move_ft_along(ur10, Q0, np.array([0.0, 0.0, 0.01]), -turn)
    assert "turns against the external torque" in sup.recovery_violation(against)
    # a torque at noise level gives no direction: turning either way with the retreat is fine
    sup2 = SafetySupervisor(SafetyConfig(), ur10)
    sup2.check(_state(), np.concatenate([R.T @ f_b, R.T @ np.array([0.0, 0.0, 0.02])]), 0.0)
    assert sup2.reset() and sup2.recovery
    assert sup2.recovery_violation(_move_ft_along(ur10, Q0, np.array([0.0, 0.0, 0.01]), -turn)) is None
    assert sup2.recovery_violation(_move_ft_along(ur10, Q0, np.array([0.0, 0.0, -0.02]), turn)) is not None


def test_joint_limit_recovery(ur10) -> None:
    hi = np.full(6, 2 * np.pi)
    hi[5] = 0.5
    sup = SafetySupervisor(SafetyConfig(q_max_rad=tuple(hi)), ur10)
    q = Q0.copy()
    q[5] = 0.6  # 0.1 rad beyond
    assert sup.check(_state(q=q), ZERO_W, 0.0).protective_stop
    assert sup.reset() and sup.recovery
    back, further = q.copy(), q.copy()
    back[5], further[5] = 0.4, 0.65
    assert sup.recovery_violation(back) is None
    assert sup.recovery_violation(further) is not None
    # commands on the way back may still be beyond the limit, never further beyond it
    q_cmd = q.copy()
    q_cmd[5] = 0.599
    assert sup.joint_command_violation(q_cmd, q, 0.002, workspace=False) is None
    assert sup.joint_command_violation(further, q, 10.0, workspace=False) is not None
    q2 = q.copy()
    q2[5] = 0.55
    assert sup.check(_state(q=q2), ZERO_W, 0.01).recovery
    q2[5] = 0.56  # 10 mrad back out: over the 2 mrad margin
    assert sup.check(_state(q=q2), ZERO_W, 0.02).protective_stop
    assert sup.reset() and sup.recovery
    assert sup.check(_state(q=back), ZERO_W, 0.03) == OK and not sup.recovery


def test_workspace_recovery(ur10) -> None:
    p = ur10.fk(Q0, "flange")[:3, 3]
    cfg = SafetyConfig(workspace_min_b_m=(-1.3, -1.3, -0.1), workspace_max_b_m=(1.3, 1.3, p[2] - 0.01))
    sup = SafetySupervisor(cfg, ur10)
    assert sup.check(_state(), ZERO_W, 0.0).protective_stop
    assert sup.reset() and sup.recovery
    J = ur10.jacobian(Q0, "flange")
    down = Q0 + np.linalg.solve(J, np.array([0, 0, -0.02, 0, 0, 0]))
    up = Q0 + np.linalg.solve(J, np.array([0, 0, 0.02, 0, 0, 0]))
    assert sup.recovery_violation(down) is None
    assert "workspace box" in sup.recovery_violation(up)
    assert sup.check(_state(q=down), ZERO_W, 0.01) == OK and not sup.recovery


def test_workspace_recovery_accepts_commands_on_the_way_back_that_are_still_outside(ur10) -> None:
    """A move back into the box starts outside it: its first points, and a target that gets
    closer without arriving, used to be refused as "outside the workspace box" (a move_pose
    back was refused at 9 % of its path). No further out than the arm is now: accepted."""
    p = ur10.fk(Q0, "flange")[:3, 3]
    cfg = SafetyConfig(workspace_min_b_m=(-1.3, -1.3, -0.1), workspace_max_b_m=(1.3, 1.3, p[2] - 0.02))
    sup = SafetySupervisor(cfg, ur10)
    J = ur10.jacobian(Q0, "flange")
    closer = Q0 + np.linalg.solve(J, np.array([0, 0, -0.01, 0, 0, 0]))  # still 1 cm outside
    further = Q0 + np.linalg.solve(J, np.array([0, 0, 0.01, 0, 0, 0]))
    assert "workspace box" in sup.joint_command_violation(closer, None, None)  # NORMAL: outside is outside
    assert sup.check(_state(), ZERO_W, 0.0).protective_stop
    assert sup.reset() and sup.recovery
    assert sup.joint_command_violation(closer, None, None) is None
    assert sup.validate_joint_command(closer) is not None
    assert "workspace box" in sup.joint_command_violation(further, None, None)
    assert "workspace box" in sup.joint_command_violation(further, Q0, None)
    with pytest.raises(LimitViolation):
        sup.validate_joint_command(further)


def test_a_reset_with_two_recoverable_violations_is_refused_saying_both(ur10) -> None:
    """Pressed into a surface below the box floor: force over the limit and the flange outside
    the box. The reset used to be accepted into RECOVERY for the first, and the second latched
    the stop again on the next tick, every time (a trip per reset, no motion ever)."""
    R = ur10.fk(Q0, "ft_sensor")[:3, :3]
    p = ur10.fk(Q0, "flange")[:3, 3]
    cfg = SafetyConfig(force_limit_n=20.0, workspace_min_b_m=(-1.3, -1.3, float(p[2]) + 0.005))
    sup = SafetySupervisor(cfg, ur10)
    w = np.concatenate([R.T @ np.array([0.0, 0.0, 35.0]), np.zeros(3)])
    assert sup.check(_state(), w, 0.0).protective_stop
    assert sup.reset() is False and sup.latched and not sup.recovery
    assert "force 35.0 N" in sup.reset_refusal and "workspace box" in sup.reset_refusal
    # one of them gone (the force): the reset enters RECOVERY for the other
    assert sup.check(_state(), ZERO_W, 0.01).protective_stop
    assert sup.reset() is True and sup.recovery and sup.reset_refusal is None


def test_just_under_limits_is_ok(sup) -> None:
    assert sup.check(_state(), np.array([0, 0, -99.9, 0.0, 0.0, 0.99]), 0.0).ok


def test_joint_position_and_speed_limits(sup) -> None:
    q = Q0.copy()
    q[5] = 2 * np.pi + 0.01
    v = sup.check(_state(q=q), ZERO_W, 0.0)
    assert v.protective_stop and "joint 5" in v.reason
    assert sup.reset(allow_recovery=False) is False
    sup.check(_state(), ZERO_W, 0.0)
    assert sup.reset() is True and not sup.recovery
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


def test_all_finite_on_vectors_and_matrices():
    """The finiteness check every rule starts from: any NaN or inf, in a vector or a matrix,
    fails it; finite values pass, large ones included, until their sum overflows."""
    from pdlor.control._fast import all_finite

    assert all_finite(np.zeros(6)) and all_finite(np.eye(4)) and all_finite(np.array([1e300, -1e300, 1e300]))
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(6):
            v = np.zeros(6)
            v[i] = bad
            assert not all_finite(v), v
        m = np.eye(3)
        m[2, 1] = bad
        assert not all_finite(m)
    assert not all_finite(np.array([np.inf, -np.inf]))  # the sum is NaN, not 0
    assert not all_finite(np.array([1.5e308, 1.5e308]))  # overflows: counted as not finite


def test_finite_list6_gives_the_values_only_for_six_finite_ones():
    from pdlor.control._fast import finite_list6

    q = np.linspace(-1.0, 1.0, 6)
    assert finite_list6(q) == q.tolist()
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(6):
            v = q.copy()
            v[i] = bad
            assert finite_list6(v) is None, v
    assert finite_list6(np.zeros(5)) is None and finite_list6(np.zeros((2, 3))) is None
