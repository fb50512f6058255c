"""Control pipeline end to end over the real UR10 kinematics, with a perfectly tracking arm
(the measured state is the previous command): sign of compliance, jump-free mode switches,
watchdog braking, protective stops and recovery from them, IK failure, bad commands."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdlor.control.pipeline import ControlMode, ControlPipeline, PipelineConfig
from pdlor.control.safety import SafetyConfig
from pdlor.drivers.base import ArmState, SafetyMode, Wrench
from pdlor.errors import LifecycleError, LimitViolation, SafetyStop
from pdlor.geometry import Pose

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
DT = 0.002


@pytest.fixture
def pipe(ur10) -> ControlPipeline:
    return ControlPipeline(PipelineConfig(), ur10)


def _ft_reading_for_force_at_flange(ur10, q, f_b):
    """Raw sensor reading (no payload, no bias) for a force f_b (base axes) acting at the
    flange origin."""
    T_ft = ur10.fk(q, "ft_sensor")
    r_b = ur10.fk(q, "flange")[:3, 3] - T_ft[:3, 3]
    R = T_ft[:3, :3]
    return np.concatenate([R.T @ f_b, R.T @ np.cross(r_b, f_b)])


def test_admittance_complies_along_the_applied_force(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    p0 = ur10.fk(Q0, "flange")[:3, 3]
    f_b = np.array([8.0, -5.0, 12.0])
    for _ in range(1500):
        out = loop.tick(_ft_reading_for_force_at_flange(ur10, loop.q, f_b))
        assert out.status == "ok" and out.ik_ok
    K = pipe.admittance.stiffness[:3]
    assert np.allclose(out.wrench_ctrl[:3], f_b, atol=1e-6)
    assert np.allclose(out.wrench_ctrl[3:], 0.0, atol=1e-6)
    assert np.allclose(ur10.fk(loop.q, "flange")[:3, 3] - p0, f_b / K, atol=2e-5)


def _assert_continuous(outs, v_max, a_max, j_max=None) -> None:
    """Finite differences of the commanded joint stream within v, a (and j) limits."""
    q = np.array([o.q_cmd_rad for o in outs])
    dq = np.array([o.dq_cmd_rad_s for o in outs])
    assert np.all(np.abs(np.diff(q, axis=0)) <= v_max * DT * (1 + 1e-6))
    assert np.all(np.abs(np.diff(q, 2, axis=0)) <= a_max * DT**2 * (1 + 1e-6))
    assert np.all(np.abs(np.diff(dq, axis=0)) <= a_max * DT * (1 + 1e-9) + 1e-12)
    if j_max is not None:
        assert np.all(np.abs(np.diff(q, 3, axis=0)) <= j_max * DT**3 * (1 + 1e-6))


def test_mode_switches_do_not_jump(pipe, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.set_joint_target(Q0 + np.array([0.3, -0.2, 0.2, 0.1, 0.3, -0.3]), now_s=0.0)
    for _ in range(150):  # mid-motion
        pipe.feed_watchdog(loop.t)
        loop.tick()
    assert np.abs(loop.dq).max() > 0.1
    for mode in (ControlMode.ADMITTANCE, ControlMode.PD_FORCE, ControlMode.ADMITTANCE, ControlMode.POSITION):
        T_before = pipe._commanded_pose()
        pipe.select(mode)
        assert np.allclose(pipe.controller.reference, T_before) or mode is ControlMode.POSITION
        for _ in range(100):
            pipe.feed_watchdog(loop.t)
            out = loop.tick()
            assert out.mode is mode and out.status == "ok", out.status
    cfg = pipe.cfg.smoother
    _assert_continuous(loop.outs, np.asarray(cfg.v_max_rad_s), np.asarray(cfg.a_max_rad_s2),
                       np.asarray(cfg.j_max_rad_s3))


def test_admittance_stream_is_smoothed_within_v_a_j_limits_with_small_lag(pipe, ur10, track) -> None:
    """IK -> ruckig -> servo in ADMITTANCE mode under a varying contact wrench: a 1 Hz
    10 N / 0.3 N*m sinusoid (~4 mm, smooth), then a 35 N force step (the admittance's
    acceleration steps: the stream's jerk is unbounded). The commanded joint stream stays
    within the smoother's v/a/j limits throughout; it lags the IK target by micro-radians on
    the smooth part and by a few mrad, briefly, after the step."""
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    d = np.array([0.6, -0.5, 0.62]) / np.linalg.norm([0.6, -0.5, 0.62])
    tq = np.array([0.3, -0.2, 0.1])
    n_sine, n_step = 1500, 500
    lag, stream = [], []
    for k in range(n_sine + n_step):
        t = loop.t
        if k < n_sine:
            f_b, t_b = 10.0 * d * np.sin(2 * np.pi * t), tq * np.sin(2 * np.pi * t)
        else:
            f_b, t_b = 35.0 * d, np.zeros(3)
        w = _ft_reading_for_force_at_flange(ur10, loop.q, f_b)
        R = ur10.fk(loop.q, "ft_sensor")[:3, :3]
        w[3:] += R.T @ t_b
        pipe.feed_watchdog(t)
        out = loop.tick(w)
        assert out.status == "ok" and out.ik_ok, out.status
        lag.append(np.abs(out.q_cmd_rad - pipe._q_ik).max())
        stream.append(pipe._q_ik.copy())
    lag = np.array(lag)
    cfg = pipe.cfg.smoother
    V, A, J = (np.asarray(x) for x in (cfg.v_max_rad_s, cfg.a_max_rad_s2, cfg.j_max_rad_s3))
    _assert_continuous(loop.outs[1:], V, A, J)
    # the IK stream itself is not jerk-feasible at the step (so the smoother had work to do)
    assert np.max(np.abs(np.diff(np.array(stream), 3, axis=0)) / DT**3 / J) > 1.5
    # measured: 0.005 mrad on the sinusoid, 2.65 mrad peak after the step (jerk- and
    # acceleration-limited), 0.0006 mrad from 0.2 s after it
    assert lag[:n_sine].max() < 0.05e-3
    assert lag[n_sine:].max() < 4e-3
    assert lag[n_sine + 100:].max() < 0.1e-3


def test_watchdog_brakes_to_zero_speed_within_150_ms_of_last_command(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    pipe.set_pose_offset(np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), now_s=loop.t)  # reference moves at 5 cm/s
    for _ in range(200):
        pipe.feed_watchdog(loop.t)
        t_last = loop.t
        loop.tick()
    v_tcp = ur10.jacobian(loop.q, "flange")[:3] @ loop.dq
    assert np.linalg.norm(v_tcp) > 0.03  # really moving when the client goes quiet
    stop_t = None
    while loop.t < t_last + 0.3:
        out = loop.tick()
        if out.verdict.decelerate:
            assert out.status.startswith("stopping") and out.T_cmd_b is None
        if stop_t is None and out.verdict.decelerate and np.abs(out.dq_cmd_rad_s).max() < 1e-9:
            stop_t = loop.t - DT
    assert stop_t is not None and stop_t - t_last <= 0.150 + 1e-9
    assert not pipe.safety.latched
    # a fresh command resumes without a jump (the goal is kept)
    q_stop = loop.q.copy()
    pipe.feed_watchdog(loop.t)
    out = loop.tick()
    assert out.status == "ok"
    assert np.abs(out.q_cmd_rad - q_stop).max() < 1e-4


def test_force_over_limit_latches_stop_and_never_outputs_controller(ur10, track) -> None:
    pipe = ControlPipeline(PipelineConfig(safety=SafetyConfig(recovery_enabled=False)), ur10)  # plain latch
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    push = _ft_reading_for_force_at_flange(ur10, Q0, np.array([0.0, 0.0, 150.0]))
    out = loop.tick(push)
    assert out.verdict.protective_stop and not out.verdict.ok and out.T_cmd_b is None
    q_hold = loop.q.copy()
    for _ in range(20):
        out = loop.tick(push)
        assert out.status.startswith("stopping: force")
    assert np.allclose(loop.q, q_hold, atol=1e-9)  # it was standing: it stays
    assert pipe.reset_safety() is False  # still pushing
    loop.tick()  # force gone, still latched
    assert pipe.safety.latched
    assert pipe.reset_safety() is True
    out = loop.tick()
    assert out.status == "ok" and np.allclose(out.q_cmd_rad, q_hold, atol=1e-9)


def test_reset_in_contact_enters_recovery_backs_away_slowly_and_returns_to_normal(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    z0 = ur10.fk(Q0, "ft_sensor")[2, 3]

    def contact() -> np.ndarray:
        """A stiff surface under the tool: 150 N up at the start, 0 N 5 mm higher."""
        dz = ur10.fk(loop.q, "ft_sensor")[2, 3] - z0
        return _ft_reading_for_force_at_flange(ur10, loop.q, np.array([0.0, 0.0, max(0.0, 150.0 * (1 - dz / 0.005))]))

    assert loop.tick(contact()).verdict.protective_stop
    for _ in range(10):
        assert loop.tick(contact()).status.startswith("stopping: force")
    assert pipe.reset_safety() is True and pipe.safety.recovery  # the force persists: RECOVERY
    out = loop.tick(contact())
    assert out.verdict.recovery and out.verdict.ok and out.status == "ok"
    J = ur10.jacobian(loop.q, "ft_sensor")
    down = loop.q + np.linalg.solve(J, np.array([0.0, 0.0, -0.01, 0.0, 0.0, 0.0]))
    up = loop.q + np.linalg.solve(J, np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]))
    with pytest.raises(SafetyStop, match="away from the contact"):
        pipe.set_joint_target(down)  # into the surface: refused
    pipe.set_joint_target(up)
    v_rec = pipe.cfg.safety.recovery_speed_scale * np.asarray(pipe.cfg.smoother.v_max_rad_s)
    n_rec = 0
    for _ in range(3000):
        out = loop.tick(contact())
        assert not out.verdict.protective_stop, out.verdict
        if out.verdict.recovery:
            n_rec += 1
            assert np.all(np.abs(out.dq_cmd_rad_s) <= v_rec * (1 + 1e-6))
    assert n_rec > 10, "the retreat ran in RECOVERY first"
    assert not pipe.safety.recovery and out.verdict.ok and not out.verdict.recovery  # back to NORMAL
    assert pipe.smoother.speed_scale == 1.0
    np.testing.assert_allclose(loop.q, up, atol=1e-6)


def test_force_rising_during_recovery_trips_again_and_cartesian_commands_wait(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)

    def push(fz: float) -> np.ndarray:
        return _ft_reading_for_force_at_flange(ur10, loop.q, np.array([0.0, 0.0, fz]))

    assert loop.tick(push(150.0)).verdict.protective_stop
    assert pipe.reset_safety() and pipe.safety.recovery
    with pytest.raises(SafetyStop, match="recovery"):
        pipe.set_pose_offset(np.array([0.0, 0.0, -0.01, 0.0, 0.0, 0.0]))
    with pytest.raises(SafetyStop, match="recovery"):
        pipe.set_target_pose(ur10.fk(loop.q, "flange"))
    assert loop.tick(push(149.0)).verdict.recovery
    for _ in range(3):  # pressed harder: 250 N against a best of 149 N since the reset
        out = loop.tick(push(250.0))
    assert out.verdict.protective_stop and "rose during recovery" in out.verdict.reason
    assert pipe.safety.latched and not pipe.safety.recovery


def test_ik_failure_holds_last_good_target(ur10, track) -> None:
    cfg = PipelineConfig(safety=SafetyConfig(workspace_min_b_m=(-3, -3, -3), workspace_max_b_m=(3, 3, 3)),
                         reference_speed_m_s=1.0)
    pipe = ControlPipeline(dataclasses.replace(cfg, admittance=dataclasses.replace(cfg.admittance, max_offset_m=2.0)),
                           ur10)
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    T = pipe.controller.reference
    T[:3, 3] = [2.5, 0.0, 0.5]  # far out of reach
    pipe.set_target_pose(T)
    failed_at = None
    for k in range(3000):
        out = loop.tick()
        if not out.ik_ok:
            failed_at = k
            break
    assert failed_at is not None and out.status.startswith("ik_failed")
    for _ in range(1500):  # on every failing tick the joint target is held
        q_before = pipe._q_ik.copy()
        out = loop.tick()
        if not out.ik_ok:
            assert np.array_equal(pipe._q_ik, q_before)
    q_held = pipe._q_ik.copy()
    assert not out.ik_ok
    assert np.allclose(out.q_cmd_rad, q_held, atol=1e-6) and np.abs(out.dq_cmd_rad_s).max() < 1e-6
    assert np.all(np.isfinite(out.q_cmd_rad))


def test_bad_commands_raise_and_are_not_applied(pipe, track) -> None:
    loop = track(pipe)
    loop.tick()
    with pytest.raises(LifecycleError):
        pipe.set_target_pose(np.eye(4))
    with pytest.raises(LimitViolation):
        pipe.set_joint_target([np.nan] * 6)
    pipe.select(ControlMode.ADMITTANCE)
    k = pipe.admittance.stiffness
    for bad in ([np.nan] * 6, [0.5] * 5, [1.2] + [0.5] * 5):
        with pytest.raises(LimitViolation):
            pipe.set_stiffness_action(bad)
    assert np.array_equal(pipe.admittance.stiffness, k)
    with pytest.raises(LifecycleError):
        pipe.set_joint_target(Q0)
    with pytest.raises(LimitViolation):
        pipe.set_pose_offset([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])  # outside the workspace box
    pipe.set_stiffness_action([1.0] * 6)
    assert np.allclose(loop.tick().stiffness, pipe.cfg.admittance.k_max)


def test_nan_state_or_wrench_never_crashes(pipe, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    out = loop.tick(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert out.verdict.protective_stop and out.q_cmd_rad is not None
    st = ArmState(0.0, np.full(6, np.nan), np.zeros(6), Pose.identity())
    out = pipe.tick(st, Wrench(0.0, np.zeros(3), np.zeros(3)), 1.0)
    assert out.verdict.protective_stop and np.all(np.isfinite(out.q_cmd_rad))


def test_example_config_loads_and_typos_are_rejected(ur10, tmp_path) -> None:
    from pathlib import Path

    from pdlor.config import load_toml
    from pdlor.errors import ConfigError

    path = Path(__file__).resolve().parents[2] / "configs" / "control.toml"
    cfg = load_toml(PipelineConfig, path, "control")
    assert cfg.admittance.k_max == (5000.0, 5000.0, 5000.0, 100.0, 100.0, 100.0)
    ControlPipeline(cfg, ur10)
    bad = tmp_path / "bad.toml"
    bad.write_text("[control.admittance]\nk_maxx = [1.0]\n")
    with pytest.raises(ConfigError, match="k_maxx"):
        load_toml(PipelineConfig, bad, "control")


@pytest.mark.parametrize("streaming", [False, True], ids=["one_target", "servo_stream"])
def test_reset_after_a_protective_stop_restarts_from_where_the_arm_holds_not_from_our_braking(
        ur10, streaming: bool) -> None:
    """An arm with its own protective stop (a UR) halts by itself: the pipeline's braking
    command is not executed and ends elsewhere. A reset whose cause is gone (NORMAL) must
    restart from what the arm's drives hold (``target_q``), or the first command after it
    jumps there: into the obstacle after a contact stop, a lurch in free space. With a servo
    stream the watchdog was armed and has expired during the stop: the ticks after the reset
    brake for the watchdog, and must hold the arm where it is too (they used to send it to
    where our braking ended)."""
    pipe = ControlPipeline(PipelineConfig(), ur10)
    q = Q0.copy()
    t = 0.0
    free = Wrench(t, np.zeros(3), np.zeros(3))
    pipe.tick(ArmState(t, q, np.zeros(6), Pose.identity()), free, t)
    goal = Q0 + np.array([0.6, 0, 0, 0, 0, 0])
    pipe.set_joint_target(goal)
    dq = np.zeros(6)
    for _ in range(150):  # under way at speed, the arm following the command
        t += DT
        if streaming:
            pipe.set_joint_target(goal, now_s=t)  # feeds (and arms) the watchdog
        out = pipe.tick(ArmState(t, q, dq, Pose.identity()), free, t)
        q, dq = out.q_cmd_rad, out.dq_cmd_rad_s
    assert np.max(np.abs(dq)) > 1.0
    # a contact: the force limit trips; the arm stops on its own within 2 ticks, where it is
    q_arm = q.copy()
    push = _ft_reading_for_force_at_flange(ur10, q, np.array([0.0, 0.0, 150.0]))
    outs = []
    for _ in range(100):
        t += DT
        st = ArmState(t, q_arm, np.zeros(6), Pose.identity(), safety_mode=SafetyMode.PROTECTIVE_STOP,
                      target_q_rad=q_arm.copy())
        outs.append(pipe.tick(st, push, t))
    assert outs[0].verdict.protective_stop
    assert np.max(np.abs(pipe.smoother.position - q_arm)) > 0.01  # our braking went on further
    # the contact is gone (the arm's own stop unlocked, as the daemon does first), the stop is
    # reset: NORMAL
    st = ArmState(t, q_arm, np.zeros(6), Pose.identity(), target_q_rad=q_arm.copy())
    t += DT
    assert pipe.tick(st, free, t).verdict.protective_stop  # still latched until the reset
    assert pipe.reset_safety() is True and not pipe.safety.recovery
    for _ in range(5):
        t += DT
        out = pipe.tick(st, free, t)
        assert out.status == ("stopping: watchdog expired" if streaming else "ok")
        assert np.allclose(out.q_cmd_rad, q_arm, atol=1e-9) and np.allclose(out.dq_cmd_rad_s, 0.0)
    if streaming:  # the client streams again: from the hold, no jump
        pipe.set_joint_target(q_arm, now_s=t)
        t += DT
        out = pipe.tick(st, free, t)
        assert out.status == "ok" and np.allclose(out.q_cmd_rad, q_arm, atol=1e-9)


def test_a_stop_while_the_watchdog_brakes_drops_the_old_target_too(ur10) -> None:
    """A servo target far away, the client falls silent (the watchdog brakes), then a
    protective stop latches and is reset. Heartbeats that feed the watchdog but command no
    motion must not resume the old target (it was kept: the stop came while already braking)."""
    pipe = ControlPipeline(PipelineConfig(), ur10)
    q, dq, t = Q0.copy(), np.zeros(6), 0.0

    def tick(mode: SafetyMode = SafetyMode.NORMAL):  # noqa: ANN202
        nonlocal q, dq, t
        t += DT
        out = pipe.tick(ArmState(t, q, dq, Pose.identity(), safety_mode=mode, target_q_rad=q.copy()),
                        np.zeros(6), t)
        if mode == SafetyMode.NORMAL:
            q, dq = out.q_cmd_rad, out.dq_cmd_rad_s
        else:
            dq = np.zeros(6)  # the arm holds by itself
        return out

    tick()
    pipe.set_joint_target(Q0 + np.r_[1.0, 0, 0, 0, 0, 0], now_s=t)
    for _ in range(100):
        out = tick()
    assert out.status == "stopping: watchdog expired"
    pipe.safety.emergency_stop("operator")
    for _ in range(20):
        tick(SafetyMode.PROTECTIVE_STOP)
    tick()
    assert pipe.reset_safety() is True
    q_reset = q.copy()
    for _ in range(500):
        pipe.set_stiffness_action(np.full(6, 0.5), now_s=t)  # a heartbeat, no motion
        out = tick()
    assert out.status == "ok"
    assert np.max(np.abs(q - q_reset)) < 1e-6, f"the arm moved {q - q_reset} after the reset"


def test_restore_initial_parameters_undoes_what_an_episode_set_and_keeps_the_mode(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.select(ControlMode.ADMITTANCE)
    k0 = pipe.admittance.stiffness
    pipe.set_stiffness_action(np.full(6, 0.9))
    pipe.pd_force.set_force_setpoint(-35.0)
    assert not np.allclose(pipe.admittance.stiffness, k0)
    pipe.restore_initial_parameters()
    cfg = pipe.cfg
    assert np.array_equal(pipe.admittance.action, np.asarray(cfg.admittance.initial_action))
    assert np.array_equal(pipe.admittance.stiffness, k0)
    assert np.array_equal(pipe.pd_force._adm.action, np.asarray(cfg.pd_force.lateral.initial_action))  # noqa: SLF001
    assert pipe.pd_force.force_setpoint_n == cfg.pd_force.force_setpoint_n
    assert pipe.mode is ControlMode.ADMITTANCE


def test_a_moves_speed_caps_end_with_it_a_mode_switch_holds_at_the_full_limits(ur10) -> None:
    """A gentle move_joint (UR movej v=a=0.01) set caps for that move; they used to survive a
    switch to ADMITTANCE and back, and the POSITION hold of an arm under way was then planned
    at 0.01 rad/s^2: seconds and a third of a radian to stop instead of tens of ms."""
    def stop_after_switch(slow_move_first: bool) -> tuple[float, float]:
        pipe = ControlPipeline(PipelineConfig(), ur10)
        q, dq, t = Q0.copy(), np.zeros(6), 0.0

        def tick() -> None:
            nonlocal q, dq, t
            t += DT
            out = pipe.tick(ArmState(t, q, dq, Pose.identity()), np.zeros(6), t)
            q, dq = out.q_cmd_rad, out.dq_cmd_rad_s

        tick()
        if slow_move_first:
            pipe.set_joint_target(q + np.r_[0.0005, 0, 0, 0, 0, 0], speed_rad_s=0.01, accel_rad_s2=0.01)
            for _ in range(600):
                tick()
        pipe.select(ControlMode.ADMITTANCE)
        T = pipe.controller.reference
        T[0, 3] += 0.10
        pipe.set_target_pose(T)
        for _ in range(500):
            tick()
        assert np.max(np.abs(dq)) > 0.05  # under way at the switch
        q_sw = q.copy()
        pipe.select(ControlMode.POSITION)
        assert pipe.smoother.goal_limits == (None, None)
        n = 0
        while np.max(np.abs(dq)) > 1e-6 and n < 5000:
            tick()
            n += 1
        return n * DT, float(np.max(np.abs(q - q_sw)))

    t_plain, d_plain = stop_after_switch(False)
    t_after, d_after = stop_after_switch(True)
    # tens of ms either way (ruckig's stop time depends on the exact velocity and acceleration
    # at the switch: 36 and 58 ms here), the same stopping distance; with the caps kept it
    # took seconds and 0.34 rad
    assert t_plain < 0.2 and t_after < 0.2
    assert d_after == pytest.approx(d_plain, abs=1e-4)


@pytest.mark.parametrize("which", ["admittance", "pd_force"])
def test_a_controller_that_could_exceed_the_stiffness_cap_is_refused_at_build(ur10, which: str) -> None:
    """The cap was checked against the admittance's range alone: a pd_force.lateral.k_max of
    5e4 N/m applied 5e4 with stiffness_max 1e4, and an initial action was never checked."""
    from pdlor.control.admittance import AdmittanceConfig
    from pdlor.control.pd_force import PdForceConfig
    from pdlor.errors import ConfigError

    hot = AdmittanceConfig(k_max=(5e4, 5e4, 5e4, 100.0, 100.0, 100.0))
    cfg = (PipelineConfig(admittance=hot) if which == "admittance"
           else PipelineConfig(pd_force=PdForceConfig(lateral=hot)))
    with pytest.raises(ConfigError, match="exceeds safety.stiffness_max"):
        ControlPipeline(cfg, ur10)
    # at the cap exactly: built, and every action stays within it in both controllers
    at_cap = AdmittanceConfig(k_max=(1e4, 1e4, 1e4, 200.0, 200.0, 200.0))
    pipe = ControlPipeline(PipelineConfig(admittance=at_cap, pd_force=PdForceConfig(lateral=at_cap)), ur10)
    pipe.set_stiffness_action(np.ones(6))
    assert np.all(pipe.pd_force._adm.stiffness <= 1e4) and np.all(pipe.admittance.stiffness <= 1e4)  # noqa: SLF001
