"""The daemon's control loop over the kinematic fakes (no Zenoh, no physics): command
application and rejection, the pipeline's safety verdicts forwarded to the wire, device
faults, watchdog, lockstep feeding."""

from __future__ import annotations

import numpy as np
import pytest

from pdlor import messages as m
from pdlor.control.pipeline import PipelineConfig
from pdlor.control.safety import SafetyConfig
from pdlor.drivers.base import RobotMode, SafetyMode
from pdlor.robot_loop import ControlLoop, ListSink, LoopConfig, build_hardware, rule_of


def make_loop(lockstep: bool = True, **safety: object) -> tuple[ControlLoop, ListSink]:
    hw = build_hardware("fake", 500.0, lockstep)
    sink = ListSink()
    pcfg = PipelineConfig(safety=SafetyConfig(**safety)) if safety else None
    loop = ControlLoop(hw, sink, LoopConfig(rate_hz=500.0, lockstep=lockstep), pcfg)
    loop.start()
    return loop, sink


def run(loop: ControlLoop, n: int, feed: bool = False) -> None:
    for _ in range(n):
        loop.tick(feed_watchdog=feed)


def test_every_tick_publishes_state_and_wrench_with_stepped_time() -> None:
    loop, sink = make_loop()
    run(loop, 10)
    assert len(sink.states) == len(sink.wrenches) == 10
    assert [s.tick for s in sink.states] == list(range(1, 11))
    stamps = np.array([s.stamp_s for s in sink.states])
    np.testing.assert_allclose(np.diff(stamps), 0.002, atol=1e-12)
    assert all(s.status & m.STATUS_LOCKSTEP for s in sink.states)
    assert sink.safeties, "the safety status goes out at start"
    loop.shutdown()


def test_move_joint_reaches_target_through_the_pipeline() -> None:
    loop, sink = make_loop()
    q0 = sink.states[-1].q_rad if sink.states else loop._last_state.q_rad
    target = q0 + np.array([0.2, -0.1, 0.1, 0.0, 0.0, 0.05])
    loop.submit("cmd/move_joint", m.MoveJoint(target, seq=5))
    run(loop, 600)
    np.testing.assert_allclose(sink.states[-1].q_rad, target, atol=1e-6)
    # intermediate commands are jerk-limited: no step bigger than v_max * dt
    q = np.array([s.q_rad for s in sink.states])
    assert np.max(np.abs(np.diff(q, axis=0))) <= 1.5 * 0.002 + 1e-9
    acks = [a for a in sink.acks if a.command_type == m.MsgType.MOVE_JOINT]
    assert acks and acks[0].accepted and acks[0].command_seq == 5
    loop.shutdown()


def test_bad_commands_are_rejected_with_reason_and_counted() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    q_before = sink.states[-1].q_rad.copy()
    loop.submit("cmd/move_joint", m.MoveJoint(np.full(6, 7.0)))      # beyond the joint limits
    loop.submit("cmd/stiffness", m.Stiffness(np.full(6, 1.5)))       # outside [0, 1]
    loop.submit("cmd/target_pose", m.TargetPose(np.r_[0.4, 0.2, 0.4, 0, 0, 0, 1.0]))  # wrong controller
    run(loop, 50)
    rejected = [a for a in sink.acks if not a.accepted]
    assert len(rejected) == 3
    assert all(a.reason for a in rejected)
    assert loop.counters.commands_rejected == 3
    assert loop.counters.rejected_by_key == {"cmd/move_joint": 1, "cmd/stiffness": 1, "cmd/target_pose": 1}
    np.testing.assert_allclose(sink.states[-1].q_rad, q_before, atol=1e-9)
    loop.shutdown()


def test_malformed_counter_and_ack() -> None:
    loop, sink = make_loop()
    loop.count_malformed("cmd/stop", "bad magic")
    assert loop.counters.malformed == 1 and loop.counters.malformed_by_key["cmd/stop"] == 1
    assert not sink.acks[-1].accepted and "bad magic" in sink.acks[-1].reason
    loop.shutdown()


def test_emergency_stop_latches_refuses_motion_and_resets() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    loop.submit("cmd/emergency_stop", m.EmergencyStop("test"))
    run(loop, 3)
    st = sink.states[-1]
    assert st.emergency_stop and st.protective_stop
    assert st.safety_mode == SafetyMode.ROBOT_EMERGENCY_STOP
    assert any(e.event and e.rule == m.SafetyRule.EMERGENCY_STOP for e in sink.safeties)
    loop.submit("cmd/move_joint", m.MoveJoint(st.q_rad + 0.1))
    run(loop, 2)
    assert "protective stop latched" in sink.acks[-1].reason and not sink.acks[-1].accepted
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=9))
    run(loop, 2)
    st = sink.states[-1]
    assert not st.emergency_stop and not st.protective_stop and st.safety_mode == SafetyMode.NORMAL
    assert any(a.command_type == m.MsgType.RESET_PROTECTIVE_STOP and a.accepted and a.command_seq == 9
               for a in sink.acks)
    loop.shutdown()


def test_one_emergency_stop_is_one_safety_event_and_one_trip() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    n0 = len(sink.safeties)
    loop.submit("cmd/emergency_stop", m.EmergencyStop("button"))
    run(loop, 5)
    events = [e for e in sink.safeties[n0:] if e.event]
    assert [(e.rule, e.reason, e.trips) for e in events] == [
        (m.SafetyRule.EMERGENCY_STOP, "emergency stop: button", 1)]
    assert loop.counters.protective_stops == 1
    # A second e-stop while latched is announced too, and is not a second trip.
    loop.submit("cmd/emergency_stop", m.EmergencyStop("again"))
    run(loop, 2)
    events = [e for e in sink.safeties[n0:] if e.event]
    assert [(e.reason, e.trips) for e in events[1:]] == [("emergency stop: again", 1)]
    assert loop.counters.protective_stops == 1
    loop.shutdown()


def test_an_emergency_stop_is_queued_even_when_the_command_queue_is_full() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    q = sink.states[-1].q_rad
    while loop.submit("cmd/servo_joint", m.ServoJoint(q)):
        pass
    assert loop.counters.queue_overflows == 1
    assert loop.submit("cmd/emergency_stop", m.EmergencyStop("flood"))
    assert loop.counters.queue_overflows == 1
    run(loop, 3)
    assert sink.states[-1].emergency_stop
    loop.shutdown()


def test_force_limit_trips_and_reset_is_refused_while_the_force_persists() -> None:
    loop, sink = make_loop(force_limit_n=20.0, recovery_enabled=False)  # the plain latch
    run(loop, 2)
    loop.hw.devices.ft.wrench = np.array([0.0, 0.0, 35.0, 0.0, 0.0, 0.0])  # a push of 35 N
    run(loop, 2)
    st = sink.states[-1]
    assert st.protective_stop and st.safety_mode == SafetyMode.PROTECTIVE_STOP
    ev = [e for e in sink.safeties if e.event and e.rule == m.SafetyRule.FORCE_LIMIT]
    assert len(ev) == 1 and ev[0].latched and "35" in ev[0].reason
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop())
    run(loop, 2)
    assert sink.states[-1].protective_stop
    assert "cause persists" in sink.acks[-1].reason
    loop.hw.devices.ft.wrench = np.zeros(6)
    run(loop, 2)
    assert sink.states[-1].protective_stop, "still latched until reset"
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop())
    run(loop, 2)
    assert not sink.states[-1].protective_stop
    assert loop.counters.protective_stops == 1
    loop.shutdown()


def test_reset_while_the_force_persists_enters_recovery_on_the_wire() -> None:
    loop, sink = make_loop(force_limit_n=20.0)
    run(loop, 2)
    ft = loop.hw.devices.ft
    ft.wrench = np.array([0.0, 0.0, 35.0, 0.0, 0.0, 0.0])  # the contact pushes along sensor +z
    run(loop, 2)
    assert sink.states[-1].protective_stop
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=3))
    run(loop, 2)
    st = sink.states[-1]
    assert not st.protective_stop and st.safety_mode == SafetyMode.RECOVERY  # UR safety mode 4
    ack = sink.acks[-1]
    assert ack.accepted and ack.command_seq == 3 and "RECOVERY" in ack.reason
    assert sink.safeties[-1].safety_mode == SafetyMode.RECOVERY and not sink.safeties[-1].latched
    # a joint move that pushes the sensor further into the contact is refused, one backing off accepted
    kin = loop.hw.kinematics
    q = st.q_rad
    R = kin.fk(q, "ft_sensor")[:3, :3]
    J = kin.jacobian(q, "ft_sensor")
    away = q + np.linalg.solve(J, np.r_[R @ np.array([0.0, 0.0, 0.01]), 0.0, 0.0, 0.0])
    into = q + np.linalg.solve(J, np.r_[R @ np.array([0.0, 0.0, -0.01]), 0.0, 0.0, 0.0])
    loop.submit("cmd/move_joint", m.MoveJoint(into, seq=4))
    run(loop, 1)
    assert not sink.acks[-1].accepted and "away from the contact" in sink.acks[-1].reason
    loop.submit("cmd/move_joint", m.MoveJoint(away, seq=5))
    run(loop, 1)
    assert sink.acks[-1].accepted and sink.acks[-1].command_seq == 5
    run(loop, 20)
    assert sink.states[-1].safety_mode == SafetyMode.RECOVERY
    ft.wrench = np.array([0.0, 0.0, 60.0, 0.0, 0.0, 0.0])  # rises further: stopped again
    run(loop, 4)
    assert sink.states[-1].protective_stop and loop.counters.protective_stops == 2
    assert "rose during recovery" in sink.safeties[-1].reason
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop())
    run(loop, 2)
    assert sink.states[-1].safety_mode == SafetyMode.RECOVERY
    ft.wrench = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])  # out of contact: NORMAL by itself
    run(loop, 2)
    assert sink.states[-1].safety_mode == SafetyMode.NORMAL and not sink.states[-1].protective_stop
    assert any(e.event and "recovery complete" in e.reason for e in sink.safeties)
    loop.shutdown()


def test_device_disconnect_stops_safely_and_is_reported() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    loop.hw.devices.arm.disconnect()
    run(loop, 5)  # must not raise
    st = sink.states[-1]
    assert st.device_fault and st.robot_mode == RobotMode.DISCONNECTED and st.protective_stop
    assert loop.counters.device_faults == 1
    assert any(e.event and e.rule == m.SafetyRule.DEVICE_FAULT for e in sink.safeties)
    loop.submit("cmd/move_joint", m.MoveJoint(np.zeros(6)))
    run(loop, 1)
    assert not sink.acks[-1].accepted
    # the link comes back: the fault clears, the stop stays latched until reset
    loop.hw.devices.arm.reconnect()
    run(loop, 2)
    assert not sink.states[-1].device_fault and sink.states[-1].protective_stop
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop())
    run(loop, 2)
    assert not sink.states[-1].protective_stop
    loop.shutdown()


def test_a_device_fault_is_one_event_one_trip_and_its_status_says_device_fault() -> None:
    """The fault used to be announced twice (the tick saw the latch as new), the first with
    trips 0; a driver text naming servo_joint made the second and every status JOINT_LIMIT."""
    from pdlor.errors import NotConnectedError

    loop, sink = make_loop()
    run(loop, 2)
    n0 = len(sink.safeties)

    def lost(q: np.ndarray) -> None:
        raise NotConnectedError("ur10_rtde: servo_joint: RTDE control connection lost")

    loop.hw.devices.arm.servo_joint = lost  # type: ignore[method-assign]
    loop.submit("cmd/servo_joint", m.ServoJoint(sink.states[-1].q_rad))
    run(loop, 60)
    events = [e for e in sink.safeties[n0:] if e.event]
    assert [(e.rule, e.trips) for e in events] == [(m.SafetyRule.DEVICE_FAULT, 1)], events
    periodic = [e for e in sink.safeties[n0:] if not e.event]
    assert periodic and {e.rule for e in periodic} == {m.SafetyRule.DEVICE_FAULT}
    assert loop.counters.protective_stops == 1 and loop.counters.device_faults == 1
    loop.shutdown()


def test_ft_disconnect_is_a_fault_too() -> None:
    loop, sink = make_loop()
    run(loop, 1)
    loop.hw.devices.ft.disconnect()
    run(loop, 3)
    assert sink.states[-1].device_fault and np.all(np.isfinite(sink.wrenches[-1].wrench_ft))
    loop.shutdown()


def test_watchdog_brakes_a_stream_that_stops_and_lockstep_steps_feed_it() -> None:
    loop, sink = make_loop(watchdog_timeout_s=0.02)
    run(loop, 1)
    q = sink.states[-1].q_rad.copy()
    for i in range(20):  # a stream of servo targets arms the watchdog
        loop.submit("cmd/servo_joint", m.ServoJoint(q + 0.001 * i * np.array([1, 0, 0, 0, 0, 0])))
        run(loop, 1)
    run(loop, 30)  # nothing for 60 ms > 20 ms
    assert any(e.event and e.rule == m.SafetyRule.WATCHDOG for e in sink.safeties)
    n_events = len([e for e in sink.safeties if e.event])
    # a step request keeps feeding it: no new watchdog event during fed ticks
    loop.submit("cmd/servo_joint", m.ServoJoint(q))
    run(loop, 30, feed=True)
    new = [e for e in sink.safeties if e.event][n_events:]
    assert [e.reason.startswith("watchdog cleared") for e in new] == [True]
    loop.shutdown()


def test_controller_selection_and_cartesian_commands() -> None:
    loop, sink = make_loop()
    run(loop, 2)
    loop.submit("cmd/controller", m.SelectController(m.ControllerMode.ADMITTANCE))
    run(loop, 2)
    assert sink.states[-1].controller_mode == m.ControllerMode.ADMITTANCE
    tcp = sink.states[-1].tcp_pose_b.copy()
    target = tcp.copy()
    target[2] += 0.01
    loop.submit("cmd/stiffness", m.Stiffness(np.full(6, 0.5)))
    loop.submit("cmd/target_pose", m.TargetPose(target))
    run(loop, 500, feed=True)
    assert abs(sink.states[-1].tcp_pose_b[2] - target[2]) < 1e-3
    loop.submit("cmd/servo_joint", m.ServoJoint(np.zeros(6)))
    run(loop, 1)
    assert "POSITION" in sink.acks[-1].reason.upper() and not sink.acks[-1].accepted
    loop.shutdown()


@pytest.mark.parametrize("reason,rule", [
    ("force 120.0 N over the limit 100.0 N", m.SafetyRule.FORCE_LIMIT),
    ("torque 2.000 N*m over the limit 1.000 N*m", m.SafetyRule.TORQUE_LIMIT),
    ("flange at [1, 2, 3] m outside the workspace box", m.SafetyRule.WORKSPACE),
    ("joint 2 at 7.0 rad outside [-6.28, 6.28]", m.SafetyRule.JOINT_LIMIT),
    ("joint 1 speed 3.0 rad/s over the limit 2.094", m.SafetyRule.SPEED_LIMIT),
    ("watchdog expired", m.SafetyRule.WATCHDOG),
    ("emergency stop: operator", m.SafetyRule.EMERGENCY_STOP),
    ("emergency stop: force too high", m.SafetyRule.EMERGENCY_STOP),
    ("device fault: arm: ur10_rtde: servo_joint: RTDE control connection lost", m.SafetyRule.DEVICE_FAULT),
    (None, m.SafetyRule.NONE),
])
def test_rule_of(reason: str | None, rule: m.SafetyRule) -> None:
    assert rule_of(reason) == rule


def test_real_hardware_is_not_built_by_the_sim_factory() -> None:
    from pdlor.errors import ConfigError

    with pytest.raises(ConfigError, match="build_device_hardware"):
        build_hardware("real", 500.0, False)


class _ControllerStoppedArm:
    """Gives a FakeArm a UR-like protective stop: ``protective_stop`` latches the arm's own
    safety mode; ``reset_protective_stop`` takes ``reset_s`` (as a dashboard unlock plus a new
    control script do) and is refused while ``refuse`` is set (UR: within 5 s of the stop)."""

    def __init__(self, arm: object, reset_s: float) -> None:
        self.arm, self.reset_s, self.refuse = arm, reset_s, False
        self.stops: list[str] = []
        self.resets = 0

    def protective_stop(self, reason: str = "") -> None:
        self.stops.append(reason)
        self.arm.safety_mode = SafetyMode.PROTECTIVE_STOP  # type: ignore[attr-defined]

    def reset_protective_stop(self) -> None:
        import time

        from pdlor.errors import SafetyStop

        time.sleep(self.reset_s)
        self.resets += 1
        if self.refuse:
            raise SafetyStop("Cannot unlock protective stop until 5s after occurrence")
        self.arm.safety_mode = SafetyMode.NORMAL  # type: ignore[attr-defined]


def _realtime_loop_with_controller_stop(reset_s: float) -> tuple[ControlLoop, ListSink, _ControllerStoppedArm]:
    loop, sink = make_loop(lockstep=False)  # wall clock, no world to advance: like real hardware
    ctl = _ControllerStoppedArm(loop.hw.devices.arm, reset_s)
    arm = loop.hw.devices.arm
    arm.protective_stop = ctl.protective_stop  # type: ignore[attr-defined]
    arm.reset_protective_stop = ctl.reset_protective_stop  # type: ignore[attr-defined]
    loop._has_pstop = True
    return loop, sink, ctl


def _tick_until(loop: ControlLoop, cond: object, timeout_s: float = 5.0) -> int:
    import time

    t_end = time.monotonic() + timeout_s
    n = 0
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < t_end, "condition not reached"
        loop.tick()
        n += 1
        time.sleep(0.002)
    return n


def test_a_slow_arm_reset_runs_off_the_loop_and_the_loop_keeps_publishing() -> None:
    loop, sink, ctl = _realtime_loop_with_controller_stop(reset_s=0.3)
    loop.submit("cmd/emergency_stop", m.EmergencyStop("test"))
    run(loop, 2)
    assert ctl.stops and sink.states[-1].protective_stop
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=4))
    n_states = len(sink.states)
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=5))  # while the first runs
    ticks = _tick_until(loop, lambda: any(a.command_type == m.MsgType.RESET_PROTECTIVE_STOP and a.accepted
                                          for a in sink.acks))
    # the loop ticked (and published) all along the 0.3 s reset instead of blocking in it
    assert ticks >= 20 and len(sink.states) - n_states >= ticks
    assert ctl.resets == 1
    acks = [a for a in sink.acks if a.command_type == m.MsgType.RESET_PROTECTIVE_STOP]
    assert [(a.command_seq, a.accepted) for a in acks] == [(5, False), (4, True)]
    assert "already in progress" in acks[0].reason
    run(loop, 2)
    st = sink.states[-1]
    assert not st.protective_stop and not st.emergency_stop and st.safety_mode == SafetyMode.NORMAL
    loop.shutdown()


def test_an_arm_that_refuses_the_reset_keeps_the_stop_latched_with_its_reason() -> None:
    loop, sink, ctl = _realtime_loop_with_controller_stop(reset_s=0.01)
    loop.submit("cmd/emergency_stop", m.EmergencyStop("test"))
    run(loop, 2)
    ctl.refuse = True
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=7))
    _tick_until(loop, lambda: any(a.command_type == m.MsgType.RESET_PROTECTIVE_STOP for a in sink.acks))
    ack = [a for a in sink.acks if a.command_type == m.MsgType.RESET_PROTECTIVE_STOP][-1]
    assert not ack.accepted and ack.command_seq == 7 and "5s after occurrence" in ack.reason
    run(loop, 3)
    assert sink.states[-1].protective_stop and loop.pipe.safety.latched
    assert loop.counters.rejected_by_key["cmd/reset_protective_stop"] == 1
    ctl.refuse = False  # later the controller lets go
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=8))
    _tick_until(loop, lambda: sink.acks[-1].command_seq == 8)
    assert sink.acks[-1].accepted
    run(loop, 2)
    assert not sink.states[-1].protective_stop
    loop.shutdown()


def test_a_tick_records_where_its_time_went() -> None:
    """tick_sections_s: every section measured, the slow one where it belongs, and together
    no more than the tick took."""
    import time

    from pdlor.robot_loop import TICK_SECTIONS

    loop, sink = make_loop()
    run(loop, 3)
    slow_sink_arm = sink.arm_state

    def slow_publish(msg: m.ArmStateMsg) -> None:
        time.sleep(0.003)
        slow_sink_arm(msg)

    sink.arm_state = slow_publish  # type: ignore[method-assign]
    t = time.perf_counter()
    loop.tick()
    took = time.perf_counter() - t
    sec = dict(zip(TICK_SECTIONS, loop.tick_sections_s, strict=True))
    assert all(v >= 0.0 for v in sec.values())
    assert sec["publish"] >= 0.003 and max(sec, key=sec.__getitem__) == "publish"
    assert sum(sec.values()) <= took
    loop.shutdown()


def test_a_world_reset_starts_the_episode_on_the_configured_stiffness() -> None:
    """An episode must not run on the stiffness the last one's policy set (the daemon's reset
    query is this call)."""
    hw = build_hardware("sim", 500.0, True)
    try:
        loop = ControlLoop(hw, ListSink(), LoopConfig(rate_hz=500.0, lockstep=True))
        loop.start()
        k0 = loop.pipe.admittance.stiffness
        loop.submit("cmd/controller", m.SelectController(int(m.ControllerMode.ADMITTANCE)))
        loop.submit("cmd/stiffness", m.Stiffness(np.full(6, 0.9)))
        run(loop, 2, feed=True)
        assert not np.allclose(loop.pipe.admittance.stiffness, k0)
        loop.reset_world(None)
        assert np.array_equal(loop.pipe.admittance.stiffness, k0)
        assert loop.pipe.mode.name == "ADMITTANCE"  # the selection stays
        loop.shutdown()
    finally:
        hw.close()


@pytest.mark.parametrize("decel", [2.0, 6.0])
def test_a_stop_decelerates_at_the_deceleration_it_asks_for(decel: float) -> None:
    """cmd/stop's decel_rad_s2 was ignored: every stop braked at the smoother's limits."""
    hw = build_hardware("sim", 500.0, True)  # the fake arm reports no joint speed
    sink = ListSink()
    loop = ControlLoop(hw, sink, LoopConfig(rate_hz=500.0, lockstep=True))
    loop.start()
    run(loop, 2)
    q0 = sink.states[-1].q_rad.copy()
    loop.submit("cmd/move_joint", m.MoveJoint(q0 + np.array([2.0, 0, 0, 0, 0, 0]), 1.0, 3.0))
    run(loop, 400)  # at cruise speed (the fake arm tracks the command)
    v = sink.states[-1].dq_rad_s[0]
    assert v == pytest.approx(1.0, abs=0.01)
    q_at = sink.states[-1].q_rad[0]
    loop.submit("cmd/stop", m.Stop(decel, seq=5))
    run(loop, 800)
    assert sink.acks[-1].accepted and sink.acks[-1].command_seq == 5
    assert abs(sink.states[-1].dq_rad_s[0]) < 1e-6
    travelled = sink.states[-1].q_rad[0] - q_at
    assert travelled == pytest.approx(v * v / (2 * decel), rel=0.15)  # plus jerk-limited rounding
    loop.shutdown()
    hw.close()


def test_a_stop_in_recovery_is_accepted_and_holds_in_a_compliant_mode() -> None:
    """It was refused (set_target_pose refuses in RECOVERY) after it had disarmed the
    watchdog: a rejected command that had changed state."""
    loop, sink = make_loop(force_limit_n=20.0)
    run(loop, 2)
    loop.submit("cmd/controller", m.SelectController(int(m.ControllerMode.ADMITTANCE)))
    run(loop, 2, feed=True)
    loop.hw.devices.ft.wrench = np.array([0.0, 0.0, 35.0, 0.0, 0.0, 0.0])
    run(loop, 2, feed=True)
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=3))
    run(loop, 2, feed=True)
    assert loop.pipe.safety.recovery
    loop.submit("cmd/stop", m.Stop(seq=7))
    run(loop, 1, feed=True)
    ack = [a for a in sink.acks if a.command_type == m.MsgType.STOP][-1]
    assert ack.accepted and ack.command_seq == 7, ack
    assert np.array_equal(loop.pipe._goal, loop.pipe.controller.reference)  # noqa: SLF001
    loop.shutdown()


def test_no_false_watchdog_cleared_event_on_a_stop_or_a_world_reset() -> None:
    """A stop that latched while the watchdog braked published "watchdog cleared: commands
    arrive again" (none came) and "expired" again after the reset; a world reset published
    "cleared" too."""
    loop, sink = make_loop(watchdog_timeout_s=0.02)
    run(loop, 1)
    q = sink.states[-1].q_rad.copy()
    for _ in range(5):
        loop.submit("cmd/servo_joint", m.ServoJoint(q))
        run(loop, 1)
    run(loop, 30)  # the stream ended: expired
    n0 = len(sink.safeties)
    loop.submit("cmd/emergency_stop", m.EmergencyStop("operator"))
    run(loop, 3)
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=2))
    run(loop, 3)
    reasons = [e.reason for e in sink.safeties[n0:] if e.event]
    assert reasons == ["emergency stop: operator", "protective stop reset"], reasons
    loop.submit("cmd/servo_joint", m.ServoJoint(q))  # commands again: now it clears
    run(loop, 1)
    assert [e.reason for e in sink.safeties[n0:] if e.event][-1].startswith("watchdog cleared")
    loop.shutdown()
    hw = build_hardware("sim", 500.0, True)  # reset_world needs a world
    sink = ListSink()
    loop = ControlLoop(hw, sink, LoopConfig(rate_hz=500.0, lockstep=True))
    loop.start()
    loop.submit("cmd/servo_joint", m.ServoJoint(hw.devices.arm.read().q_rad))
    for _ in range(80):
        loop.tick()
    assert any(e.event and e.rule == m.SafetyRule.WATCHDOG for e in sink.safeties)
    n1 = len(sink.safeties)
    loop.reset_world(None)
    for _ in range(3):
        loop.tick()
    assert [e.reason for e in sink.safeties[n1:] if e.event] == ["world reset"]
    loop.shutdown()
    hw.close()


def test_in_workspace_recovery_a_move_pose_back_into_the_box_is_accepted() -> None:
    """It was refused at 9 % of its path: the first points of a move back are still outside."""
    from pdlor.geometry import Pose

    probe, _ = make_loop()
    kin = probe.hw.kinematics
    q = probe._last_state.q_rad.copy()  # noqa: SLF001
    z = float(kin.fk(q, "flange")[2, 3])
    probe.shutdown()
    loop, sink = make_loop(workspace_max_b_m=(1.3, 1.3, z - 0.02))  # starts 2 cm above the box
    run(loop, 2)
    assert loop.pipe.safety.latched
    loop.submit("cmd/reset_protective_stop", m.ResetProtectiveStop(seq=1))
    run(loop, 2)
    assert loop.pipe.safety.recovery
    goal = kin.fk(q, "tool0")
    goal[2, 3] -= 0.05
    P = Pose.from_matrix(goal)
    loop.submit("cmd/move_pose", m.MovePose(np.r_[P.position_m, P.quat_xyzw], 0.05, 0.5, seq=2))
    run(loop, 1)
    ack = sink.acks[-1]
    assert ack.command_seq == 2 and ack.accepted, ack.reason
    run(loop, 2000)
    assert not loop.pipe.safety.recovery and not loop.pipe.safety.latched  # back inside: NORMAL
    assert float(kin.fk(sink.states[-1].q_rad, "flange")[2, 3]) < z - 0.02
    loop.shutdown()
