"""The robot daemon over real Zenoh on loopback, simulated hardware in realtime: info, the
500 Hz state stream, moves, malformed payloads on every command key, emergency stop, the
watchdog when a streaming client is SIGKILLed, clean SIGTERM/SIGINT, no daemon."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pdlor import _native
from pdlor import messages as m
from pdlor.client import RobotClient
from pdlor.errors import DeviceTimeoutError, LifecycleError, NotConnectedError, SafetyStop

pytestmark = pytest.mark.hil


def test_info_reply(rt_daemon) -> None:
    with rt_daemon.client() as c:
        info = c.info()
    assert info["robot_id"] == "hil_rt" and info["robot_model"] == "UR10"
    assert info["schema_version"] == m.SCHEMA_VERSION
    assert info["clock"] == "realtime" and info["rate_hz"] == 500.0 and info["hardware"] == "sim"
    keys = {row["key"] for row in info["keys"]}
    assert keys == {row["key"] for row in m.keys("hil_rt").table()}
    assert info["counters"]["ticks"] > 0
    # Which control-tick modules the daemon runs compiled: as this process, the same install.
    assert info["native"] == _native.status()
    # The kernel's account of the loop thread: it spins to each deadline, so it is on a CPU for
    # most of its life; the totals grow between two replies.
    lt = info["loop_thread"]
    if sys.platform.startswith("linux") and lt["on_cpu_s"] is not None:
        assert lt["on_cpu_s"] > 0 and lt["run_queue_wait_s"] >= 0 and lt["timeslices"] > 0
        with rt_daemon.client() as c:
            time.sleep(0.3)
            later = c.info()["loop_thread"]
        assert later["tid"] == lt["tid"] and later["on_cpu_s"] > lt["on_cpu_s"]
        assert later["run_queue_wait_s"] >= lt["run_queue_wait_s"]
    # The PM QoS request (default 0 us): held while the loop runs where the device is writable,
    # and the kernel's target says so; refused with a reason elsewhere.
    wake = info["cpu_wake_latency"]
    assert wake["requested_us"] == 0
    if os.access("/dev/cpu_dma_latency", os.W_OK):
        assert wake["held"] is True and wake["error"] is None
        with open("/dev/cpu_dma_latency", "rb") as fh:
            assert struct.unpack("=i", fh.read(4))[0] == 0
    else:
        assert wake["held"] is False and wake["error"]


def test_state_stream_carries_every_tick(rt_daemon) -> None:
    """Each control tick publishes one state, 2 ms of simulated time apart (printed: the
    rate seen by the client)."""
    got: list[m.ArmStateMsg] = []
    with rt_daemon.client() as c:
        c.wait_state()
        unsub = c.subscribe_state(got.append)
        t0 = time.monotonic()
        time.sleep(1.0)
        unsub()
        dt = time.monotonic() - t0
        w = c.wrench()
    ticks = np.array([s.tick for s in got])
    stamps = np.array([s.stamp_s for s in got])
    print(f"\nstate stream: {len(got)} states in {dt:.2f} s = {len(got) / dt:.0f} Hz; "
          f"tick gaps > 1: {int(np.sum(np.diff(ticks) > 1))}")
    assert len(got) > 50
    assert np.all(np.diff(ticks) >= 1)
    # the stamp is the simulated control clock: exactly one period per tick
    np.testing.assert_allclose(np.diff(stamps), 0.002 * np.diff(ticks), atol=1e-9)
    # almost every tick arrives (DROP congestion control may lose a few under load)
    assert (ticks[-1] - ticks[0] + 1) / len(got) < 1.2
    assert w is not None and w.ft_frame == "ft_sensor" and np.all(np.isfinite(w.wrench_ctrl))


@pytest.mark.parametrize("busy_wait", [False, True])
def test_next_state_returns_each_new_state_once(rt_daemon, busy_wait: bool) -> None:
    """A policy loop's next_state: always a newer state than it returned last, at once
    when one is already here; an answer stamped with it counts as state -> command."""
    with rt_daemon.client() as c:
        c.wait_state()
        got = [c.next_state(busy_wait=busy_wait) for _ in range(20)]
        ticks = [s.tick for s in got]
        assert all(b > a for a, b in zip(ticks, ticks[1:], strict=False)), ticks
        time.sleep(0.05)  # ~25 states arrive meanwhile: the next call returns the newest at once
        t = time.monotonic()
        st = c.next_state(busy_wait=busy_wait)
        assert st.tick > ticks[-1] + 5 and time.monotonic() - t < 0.5
        before = c.info()["state_to_command_latency"]["samples"]
        c.command(m.Stiffness(np.full(6, 0.5)), stamp_s=st.stamp_s)
        t_end = time.monotonic() + 5.0
        while c.info()["state_to_command_latency"]["samples"] == before and time.monotonic() < t_end:
            time.sleep(0.05)
        assert c.info()["state_to_command_latency"]["samples"] == before + 1


def test_next_state_times_out_without_new_states(ls_daemon) -> None:
    """A lockstep daemon publishes nothing between steps: next_state raises in time."""
    from pdlor.errors import DeviceTimeoutError

    with ls_daemon.client() as c:
        c.step(1)
        time.sleep(0.3)  # the state the step published has arrived; no other comes
        for busy in (False, True):
            t = time.monotonic()
            with pytest.raises(DeviceTimeoutError, match="no new arm state"):
                c.next_state(timeout_s=0.2, busy_wait=busy)
            assert time.monotonic() - t < 2.0


def test_move_joint_and_move_pose_verified_through_the_state(rt_daemon) -> None:
    with rt_daemon.client() as c:
        st = c.wait_state()
        target = st.q_rad + np.array([0.15, -0.05, 0.05, 0.0, 0.0, 0.1])
        c.move_joint(target, wait=True, timeout_s=20.0)
        np.testing.assert_allclose(c.state().q_rad, target, atol=3e-3)
        p = c.state().tcp_pose_b.copy()
        p[2] -= 0.05
        c.move_pose(p, wait=True, timeout_s=20.0)
        st = c.wait_state(newer_than_tick=c.state().tick)
        assert np.linalg.norm(st.tcp_pose_b[:3] - p[:3]) < 2e-3
        # unreachable pose: rejected with a reason, nothing moves
        with pytest.raises(Exception, match="move_pose"):
            c.move_pose(np.r_[3.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0], wait=True)
        assert c.last_rejection is not None and c.last_rejection.command_type == m.MsgType.MOVE_POSE


def _bad_payloads(t: m.MsgType) -> dict[str, bytes]:
    """A well-formed example of type t, then four ways to break it."""
    ex = {
        m.MsgType.SERVO_JOINT: m.ServoJoint(np.zeros(6)),
        m.MsgType.MOVE_JOINT: m.MoveJoint(np.zeros(6)),
        m.MsgType.MOVE_POSE: m.MovePose(np.r_[0.4, 0.2, 0.4, 1.0, 0, 0, 0]),
        m.MsgType.STOP: m.Stop(),
        m.MsgType.STIFFNESS: m.Stiffness(np.full(6, 0.5)),
        m.MsgType.TARGET_POSE: m.TargetPose(np.r_[0.4, 0.2, 0.4, 1.0, 0, 0, 0]),
        m.MsgType.POSE_OFFSET: m.PoseOffset(np.zeros(6)),
        m.MsgType.SELECT_CONTROLLER: m.SelectController(0),
        m.MsgType.RESET_PROTECTIVE_STOP: m.ResetProtectiveStop(),
        m.MsgType.EMERGENCY_STOP: m.EmergencyStop("x"),
    }[t]
    good = ex.encode()
    body = good[m.HEADER_SIZE:]
    out = {
        "truncated": good[:-1] if len(body) else good[:m.HEADER_SIZE - 3],
        "wrong magic": b"BAD!" + good[4:],
        "wrong version": good[:4] + bytes([m.SCHEMA_VERSION + 7]) + good[5:],
        "wrong type for the key": m.Stop().encode() if t != m.MsgType.STOP else m.ResetProtectiveStop().encode(),
    }
    # NaN in the first float of the body (commands with floats), or a non-UTF-8 reason
    if t in (m.MsgType.SELECT_CONTROLLER,):
        out["bad value"] = good[:m.HEADER_SIZE] + b"\x63"
    elif t == m.MsgType.RESET_PROTECTIVE_STOP:
        out["bad value"] = m.encode_header(t, 1) + b"\x00"
    elif t == m.MsgType.EMERGENCY_STOP:
        out["bad value"] = m.encode_header(t, 2) + b"\xff\xfe"
    else:
        out["NaN"] = good[:m.HEADER_SIZE] + np.float64(np.nan).tobytes() + body[8:]
    return out


def test_malformed_payloads_on_every_command_key_are_counted_and_survived(rt_daemon) -> None:
    import zenoh

    from pdlor.transport import open_session

    k = m.keys(rt_daemon.robot_id)
    raw = open_session(connect=[rt_daemon.endpoint])  # a plain Zenoh peer sending raw bytes
    with rt_daemon.client() as c:
        before = c.info()["counters"]
        st0 = c.wait_state()
        sent: dict[str, int] = {}
        for suffix, t in m.COMMAND_KEY_TYPES.items():
            if t == m.MsgType.EMERGENCY_STOP:
                continue  # a garbled e-stop still stops: the next test
            bad = _bad_payloads(t)
            for payload in bad.values():
                raw.put(f"{k.prefix}/{suffix}", payload, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[suffix] = len(bad)
        raw.close()
        time.sleep(0.5)
        after = c.info()["counters"]
        # still serving: the state stream goes on, a valid command is applied
        st1 = c.wait_state(newer_than_tick=st0.tick + 10)
        assert not st1.protective_stop, "no malformed payload may reach the arm"
        c.move_joint(st1.q_rad + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05]), wait=True, timeout_s=20.0)
    for suffix, n in sent.items():
        got = after["malformed_by_key"].get(suffix, 0) - before["malformed_by_key"].get(suffix, 0)
        assert got == n, f"{suffix}: {got} of {n} malformed payloads counted"
    assert after["malformed"] - before["malformed"] == sum(sent.values())
    assert after["last_malformed_reason"]


def test_a_malformed_emergency_stop_still_stops_and_is_counted(rt_daemon) -> None:
    """Whatever arrives on cmd/emergency_stop latches the emergency stop: a reason over 512 B
    or not UTF-8 (from a client that is not pdlor's), a broken header, another type. Each is
    also counted as malformed, with the decoder's reason in the stop's."""
    import zenoh

    from pdlor.transport import open_session

    k = m.keys(rt_daemon.robot_id)
    key = f"{k.prefix}/cmd/emergency_stop"
    bad = _bad_payloads(m.MsgType.EMERGENCY_STOP)
    bad["reason over 512 B"] = m.encode_header(m.MsgType.EMERGENCY_STOP, 600) + b"r" * 600
    raw = open_session(connect=[rt_daemon.endpoint])
    try:
        with rt_daemon.client() as c:
            for what, payload in bad.items():
                c.wait_until(lambda s: not s.emergency_stop, 3.0)
                before = c.info()["counters"]["malformed_by_key"].get("cmd/emergency_stop", 0)
                n_events = len(c.safety_events())
                raw.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                st = c.wait_until(lambda s: s.emergency_stop, 3.0)
                assert st.emergency_stop and st.protective_stop, what
                after = c.info()["counters"]["malformed_by_key"].get("cmd/emergency_stop", 0)
                assert after == before + 1, what
                deadline = time.monotonic() + 3.0
                while len(c.safety_events()) <= n_events and time.monotonic() < deadline:
                    time.sleep(0.01)
                new = [e.reason for e in c.safety_events()[n_events:]]
                assert any("emergency stop: malformed emergency stop payload" in r for r in new), (what, new)
                c.reset_protective_stop(wait=True)
    finally:
        raw.close()


def test_the_client_refuses_commands_the_daemon_would_drop_unanswered(rt_daemon) -> None:
    """A NaN speed or a zero quaternion used to be sent, dropped by the daemon's decoder
    without an acknowledgement, and reported as 'no acknowledgement within 2 s'."""
    from pdlor.errors import LimitViolation

    with rt_daemon.client() as c:
        st = c.wait_state()
        before = c.info()["counters"]["malformed"]
        t0 = time.monotonic()
        with pytest.raises(LimitViolation, match="not sent"):
            c.move_joint(st.q_rad, speed_rad_s=float("nan"), wait=True)
        with pytest.raises(LimitViolation, match="not sent"):
            c.move_pose(np.array([0.4, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]), wait=True)
        with pytest.raises(LimitViolation):
            c.servo_joint([0.0, 0.0, float("inf"), 0.0, 0.0, 0.0])
        assert time.monotonic() - t0 < 1.0  # refused at once, not after an ack timeout
        assert c.info()["counters"]["malformed"] == before  # nothing reached the daemon


def test_client_waits_refuse_nan_timeouts_and_step_checks_its_arguments(ls_daemon) -> None:
    """A NaN timeout made every wait's 'left <= 0' false and cond.wait(NaN) never return: the
    call hung for ever. step(1.5) was truncated to 1, step(-1) raised struct.error."""
    from pdlor.errors import LimitViolation

    with ls_daemon.client() as c:
        c.step(1)
        for call in (lambda: c.wait_state(timeout_s=float("nan")), lambda: c.next_state(timeout_s=float("inf")),
                     lambda: c.wait_until(lambda s: False, timeout_s=float("nan")),
                     lambda: c.info(timeout_s=-1.0), lambda: c.step(1, timeout_s=float("nan")),
                     lambda: c.reset_world(timeout_s=0.0), lambda: c.command(m.Stop(1.0), wait=True, timeout_s=float("nan"))):
            with pytest.raises(LimitViolation, match="timeout_s"):
                call()
        for n in (1.5, -1, 0, 2**33, "5", True):
            with pytest.raises(LimitViolation, match="n_ticks"):
                c.step(n)
        with pytest.raises(LimitViolation, match="pdlor message"):
            c.command("stop")  # type: ignore[arg-type]
        with pytest.raises(LimitViolation, match="not sent"):
            c.select_controller(-1)  # struct.error before
        assert c.step(2).arm.tick > 0  # still serving


def test_emergency_stop_latches_until_reset(rt_daemon) -> None:
    with rt_daemon.client() as c:
        st = c.wait_state()
        c.emergency_stop("hil test", wait=True)
        st = c.wait_until(lambda s: s.emergency_stop, 5.0)
        assert st.protective_stop and st.safety_mode in (3, 7)
        with pytest.raises(SafetyStop):
            c.move_joint(st.q_rad + 0.05, wait=True)
        ev = [e for e in c.safety_events() if e.rule == m.SafetyRule.EMERGENCY_STOP]
        assert ev and ev[0].latched and "hil test" in ev[0].reason
        c.reset_protective_stop(wait=True)
        st = c.wait_until(lambda s: not s.protective_stop and not s.emergency_stop, 5.0)
        assert st.safety_mode == 1
        c.move_joint(st.q_rad + np.array([0.0, 0.0, 0.0, 0.0, 0.05, 0.0]), wait=True, timeout_s=20.0)


_STREAMER = r"""
import sys, time, numpy as np
from pdlor.client import RobotClient
c = RobotClient.connect(sys.argv[1], [sys.argv[2]])
st = c.wait_state()
q = st.q_rad.copy()
print("streaming", flush=True)
t0 = time.monotonic()
while True:
    t = time.monotonic() - t0
    c.servo_joint(q + np.array([0.4 * min(t, 10.0), 0, 0, 0, 0, 0]))  # joint 0 at 0.4 rad/s
    time.sleep(0.002)
"""


def test_watchdog_stops_the_arm_when_the_streaming_client_is_killed(rt_daemon) -> None:
    """A client streaming servo targets is SIGKILLed mid-motion: the joint speed is zero
    within 150 ms of its last command (measured on the daemon's control clock)."""
    states: list[m.ArmStateMsg] = []
    with rt_daemon.client() as obs:
        st = obs.wait_state()
        if st.protective_stop:
            obs.reset_protective_stop(wait=True)
        unsub = obs.subscribe_state(states.append)
        p = subprocess.Popen([sys.executable, "-c", _STREAMER, rt_daemon.robot_id, rt_daemon.endpoint],
                             stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout is not None and "streaming" in p.stdout.readline()
            # kill at cruise speed (0.4 rad/s), so the arm was moving fast during the whole
            # window before the last command that the assertion below looks at
            obs.wait_until(lambda s: abs(s.dq_rad_s[0]) > 0.35, 10.0)
            time.sleep(0.1)
            n_ev = len(obs.safety_events())
            p.send_signal(signal.SIGKILL)
            p.wait(5)
            obs.wait_until(lambda s: not s.status & m.STATUS_MOVING, 5.0)
            time.sleep(0.3)
        finally:
            if p.poll() is None:
                p.kill()
            unsub()
        events = obs.safety_events()[n_ev:]
    wd = [e for e in events if e.rule == m.SafetyRule.WATCHDOG and "expired" in e.reason]
    assert wd, f"no watchdog event: {[e.reason for e in events]}"
    timeout_s = 0.1
    # the last expiry is the one after the kill (a stalled streamer may have tripped it before)
    t_last_cmd = wd[-1].stamp_s - timeout_s  # within one tick of the last command's arrival
    t = np.array([s.stamp_s for s in states])
    dq = np.array([np.max(np.abs(s.dq_rad_s)) for s in states])
    moving_before = dq[(t > t_last_cmd - 0.05) & (t < t_last_cmd)]
    assert moving_before.size and moving_before.max() > 0.2, "the arm was moving when the client died"
    after = dq[t >= t_last_cmd + 0.150]
    still = t[(t > t_last_cmd) & (dq < 1e-2)]
    print(f"\nwatchdog: expired at t={wd[-1].stamp_s:.3f} s; max |dq| 150 ms after the last command "
          f"{after[:5].max() if after.size else float('nan'):.2e} rad/s; first still state "
          f"{(still[0] - t_last_cmd) * 1e3 if still.size else float('nan'):.0f} ms after it")
    assert after.size > 0 and after[0] < 1e-2, f"joint speed {after[0]:.3f} rad/s 150 ms after the last command"
    assert not any(s.protective_stop for s in states[-5:]), "the watchdog brakes, it does not latch"


def test_step_on_a_realtime_daemon_is_refused(rt_daemon) -> None:
    with rt_daemon.client() as c, pytest.raises(LifecycleError, match="realtime"):
        c.step(1)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_stops_the_daemon_cleanly(daemon_factory, sig) -> None:
    d = daemon_factory("--hardware", "fake", "--clock", "realtime", robot_id="hil_sig")
    with d.client() as c:
        c.wait_state()
        rc = d.stop(sig)
        deadline = time.monotonic() + 5.0
        while c.daemon_alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not c.daemon_alive, "the liveliness token is withdrawn"
    assert rc == 0, d.log()[-2000:]
    assert "stopped cleanly" in d.log()
    assert "Traceback" not in d.log()


def test_waits_end_as_soon_as_a_killed_daemon_is_gone(daemon_factory) -> None:
    """A daemon SIGKILLed while a client waits: the wait used to run out its whole timeout
    (20 s here) although the liveliness token was already withdrawn."""
    from pdlor.errors import NotConnectedError

    d = daemon_factory("--hardware", "fake", "--clock", "realtime", robot_id="hil_kill")
    with d.client() as c:
        st = c.wait_state()
        d.proc.send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(NotConnectedError, match="gone"):
            c.wait_state(timeout_s=20.0, newer_than_tick=st.tick + 10**9)
        assert time.monotonic() - t0 < 10.0
        with pytest.raises(NotConnectedError, match="gone"):
            c.wait_until(lambda s: False, timeout_s=20.0)
        # nor is the dead daemon's last state an answer (both returned it at once)
        with pytest.raises(NotConnectedError, match="gone"):
            c.wait_state()
        with pytest.raises(NotConnectedError, match="gone"):
            c.wait_until(lambda s: True)
        d.proc.wait(5)


def test_client_without_daemon_fails_fast_and_clearly(tcp_port) -> None:
    t0 = time.monotonic()
    with pytest.raises(NotConnectedError) as e:
        RobotClient.connect("nobody", [f"tcp/127.0.0.1:{tcp_port}"], timeout_s=2.0)
    elapsed = time.monotonic() - t0
    msg = str(e.value)
    assert "nobody" in msg and str(tcp_port) in msg and "pdlor daemon" in msg
    assert elapsed < 5.0


def test_two_clients_share_one_daemon(rt_daemon) -> None:
    with rt_daemon.client() as a, rt_daemon.client() as b:
        ta = a.wait_state().tick
        tb = b.wait_state(newer_than_tick=ta).tick
        assert tb > ta
        done = threading.Event()
        b.subscribe_state(lambda s: done.set())
        assert done.wait(2.0)


def test_each_client_gets_the_ack_of_its_own_command(rt_daemon) -> None:
    """Every client receives every ack, keyed (type, seq); all clients counted seq from 1, so a
    client's wait took another client's ack: its valid move reported rejected, its invalid
    move accepted."""
    from pdlor.errors import LimitViolation

    with rt_daemon.client() as a, rt_daemon.client() as b:
        q = a.wait_state().q_rad.copy()
        bad = q.copy()
        bad[0] = 50.0  # beyond the joint limits: rejected by the daemon
        b.command(m.MoveJoint(bad, 1.0, 1.4))
        time.sleep(0.3)  # its rejection has reached a too
        ack = a.command(m.MoveJoint(q + np.array([0.02, 0, 0, 0, 0, 0]), 1.0, 1.4), wait=True)
        assert ack.accepted
        b.command(m.MoveJoint(q, 1.0, 1.4))  # accepted
        time.sleep(0.3)
        with pytest.raises(LimitViolation, match="joint limits"):
            a.command(m.MoveJoint(bad, 1.0, 1.4), wait=True)


def test_a_wait_until_predicate_may_call_the_client(rt_daemon) -> None:
    """The predicate ran under the client's lock: calling safety_events() in it deadlocked
    the wait (deaf to its timeout) and stopped the state callbacks."""
    with rt_daemon.client() as c:
        t0 = time.monotonic()
        seen = []
        st = c.wait_until(lambda s: seen.append(len(c.safety_events())) or len(seen) >= 3, timeout_s=3.0)
        assert len(seen) == 3 and time.monotonic() - t0 < 3.0
        assert c.wait_state(newer_than_tick=st.tick).tick > st.tick  # callbacks still deliver
        with pytest.raises(DeviceTimeoutError):
            c.wait_until(lambda s: bool(c.safety_events()) and False, timeout_s=0.3)


@pytest.mark.slow
def test_realtime_camera_frames_come_from_the_renderer_process(daemon_factory) -> None:
    cfg = "[sim]\ncamera_width_px = 160\ncamera_height_px = 120\n"
    d = daemon_factory("--hardware", "sim", "--clock", "realtime", robot_id="hil_cam", config_text=cfg)
    with d.client() as c:
        f1 = c.camera_frame(timeout_s=30.0)
        f2 = c.camera_frame(timeout_s=30.0, newer_than=f1.sequence)
        info = c.info()
        st = c.wait_state()
    assert info["camera"]["renderer"] == "process"
    assert f1.color_rgb.shape == (120, 160, 3) and f1.depth_m.shape == (120, 160)
    assert f2.sequence > f1.sequence and f2.stamp_s >= f1.stamp_s
    assert f2.stamp_s <= st.stamp_s + 1e-9, "a frame is stamped with the arm state it shows"
    assert np.count_nonzero(f2.depth_m) > 0.5 * f2.depth_m.size
