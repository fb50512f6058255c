"""Lockstep daemons over real Zenoh: deterministic stepping, commands carried by step
requests, camera frames on request (through Zenoh shared memory), malformed step requests,
and the safety rules that need physics: the force limit (pegs driven into a tool flange,
then the UR-like recovery: reset in contact -> RECOVERY -> retreat -> NORMAL) and the
workspace box (a joint move whose path leaves the box), latched until reset."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from pdlor import messages as m
from pdlor.errors import LimitViolation
from pdlor.geometry import matrix_to_quat, quat_to_matrix, rotvec_to_matrix

pytestmark = pytest.mark.hil


def _script(c) -> list[np.ndarray]:  # noqa: ANN001
    """A fixed sequence of commands and steps; returns the joint state after each step."""
    out = []
    r = c.step(5)
    q0 = r.arm.q_rad.copy()
    out.append(r.arm.q_rad)
    r = c.step(150, m.MoveJoint(q0 + np.array([0.2, -0.1, 0.15, 0.0, 0.1, -0.2])))
    out.append(r.arm.q_rad)
    for i in range(40):  # a servo stream, one command per tick
        r = c.step(1, m.ServoJoint(r.arm.q_rad + np.array([0.002, 0.0, 0.0, 0.001 * (i % 3), 0.0, 0.0])))
        out.append(r.arm.q_rad)
    p = r.arm.tcp_pose_b.copy()
    p[2] -= 0.03
    r = c.step(300, m.MovePose(p))
    out.append(r.arm.q_rad)
    out.append(r.arm.tcp_pose_b)
    out.append(r.wrench.wrench_ft)
    return out


@pytest.mark.slow
def test_same_commands_give_the_same_states(daemon_factory) -> None:
    a = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_a")
    b = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_b")
    with a.client() as ca, b.client() as cb:
        ra = _script(ca)
        rb = _script(cb)
        ticks = ca.info()["counters"]["ticks"]
    assert ticks == 5 + 150 + 40 + 300
    assert not np.allclose(ra[0], ra[-3]), "the script moves the arm"
    for x, y in zip(ra, rb, strict=True):
        assert np.array_equal(x, y), f"lockstep runs diverge: {x} vs {y}"


def test_step_advances_simulated_time_exactly(ls_daemon) -> None:
    with ls_daemon.client() as c:
        r0 = c.step(1)
        r1 = c.step(250)
        assert r1.arm.tick - r0.arm.tick == 250
        assert r1.arm.stamp_s - r0.arm.stamp_s == pytest.approx(0.5, abs=1e-9)
        assert r1.arm.status & m.STATUS_LOCKSTEP
        # nothing moves between steps
        time.sleep(0.2)
        assert c.info()["counters"]["ticks"] == r1.arm.tick


def test_info_accounts_for_each_step_request(ls_daemon) -> None:
    """info ``lockstep`` sums the daemon's time by where it went: the ticks take most of a
    long step, and serving the steps lies inside the client's own wall time for them."""
    with ls_daemon.client() as c:
        c.step(1)
        a = c.info()["lockstep"]
        t = time.perf_counter()
        for _ in range(5):
            c.step(100)
        c.step(1)
        wall = time.perf_counter() - t
        b = c.info()["lockstep"]
        c.reset_world()
        r = c.info()["lockstep"]
    assert b["requests"] - a["requests"] == 6 and b["resets"] == a["resets"]
    assert b["ticks"] - a["ticks"] == 501
    assert 0 <= b["taken_spinning"] - a["taken_spinning"] <= 6
    d = {k: b[k] - a[k] for k in ("waited_s", "ticks_s", "serve_s", "reply_s")}
    assert all(v > 0.0 for v in d.values()), d
    assert d["ticks_s"] < d["serve_s"]  # serving a step includes its ticks
    assert d["serve_s"] + d["reply_s"] < wall  # each request is served inside the client's wait for it
    assert d["ticks_s"] > 0.5 * (d["serve_s"] + d["reply_s"])  # 100-tick steps: the ticks dominate
    assert b["tick_us"] > 0.0 and set(b["per_request_us"]) == {"waited", "ticks", "serve_other", "reply"}
    assert r["resets"] == b["resets"] + 1 and r["requests"] == b["requests"] and r["ticks"] == b["ticks"]
    assert r["serve_s"] > b["serve_s"]


def test_one_client_at_a_time_holds_the_lockstep_world(ls_daemon) -> None:
    """Two learners stepping one daemon interleaved their episodes without an error anywhere.
    Now the first client that steps holds the world while it is connected: another client's
    steps and resets are refused (and step nothing), its reads are not; once the holder closes,
    the other takes the world over at once."""
    from pdlor.errors import LifecycleError

    with ls_daemon.client() as c0, ls_daemon.client() as c1:
        start = c0.step(1).arm.tick
        held = f"held by client {c0.client_id:016x}"
        with pytest.raises(LifecycleError, match=held):
            c1.step(4)
        with pytest.raises(LifecycleError, match=held):
            c1.reset_world()
        for _ in range(5):  # a client retrying in a loop: every refusal counted, one logged
            with pytest.raises(LifecycleError, match=held):
                c1.step(1)
        assert c0.step(4).arm.tick == start + 4  # nothing of c1's ran
        assert c1.info()["robot_id"] == ls_daemon.robot_id  # reads are not gated
        world = c1.info()["lockstep"]["world"]
        assert world["holder"] == f"{c0.client_id:016x}" and world["holder_connected"]
        refused, handovers = world["refused"], world["handovers"]
        assert refused >= 7
        c0.close()
        t = time.monotonic()
        assert c1.step(1).arm.tick == start + 5
        assert time.monotonic() - t < 2.0
        world = c1.info()["lockstep"]["world"]
        assert world["holder"] == f"{c1.client_id:016x}"
        assert world["handovers"] == handovers + 1 and world["refused"] == refused
    assert ls_daemon.log().count(f"step refused for client {c1.client_id:016x}") == 1


@pytest.mark.slow
def test_a_killed_holder_releases_the_world(ls_daemon) -> None:
    """A learner that dies without closing its client (SIGKILL) holds the world no more once
    Zenoh notices its session is gone (its TCP connection closed with the process)."""
    import subprocess
    import sys

    from pdlor.errors import LifecycleError

    code = ("import time\n"
            "from pdlor.client import RobotClient\n"
            f"c = RobotClient.connect({ls_daemon.robot_id!r}, [{ls_daemon.endpoint!r}])\n"
            "c.step(1)\n"
            "print(f'{c.client_id:016x}', flush=True)\n"
            "time.sleep(120)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        holder = p.stdout.readline().strip()
        assert len(holder) == 16, holder
        with ls_daemon.client() as c:
            with pytest.raises(LifecycleError, match=f"held by client {holder}"):
                c.step(1)
            p.kill()
            p.wait(10.0)
            t = time.monotonic()
            while True:
                try:
                    c.step(1)
                    break
                except LifecycleError:
                    assert time.monotonic() - t < 15.0, "the dead client still holds the world"
                    time.sleep(0.1)
            took = time.monotonic() - t
            assert c.info()["lockstep"]["world"]["holder"] == f"{c.client_id:016x}"
            print(f"world released {took:.2f} s after the kill")
    finally:
        p.kill()
        p.wait(10.0)


def test_without_busy_waiting_requests_are_polled_and_the_wake_request_is_held(daemon_factory) -> None:
    """``--lockstep-spin-s 0``: the daemon only sleeps between polls, still answers every step,
    none of them "taken while spinning", and an idle pause shows up as waiting. The PM QoS
    request is held in lockstep too where the device is writable."""
    d = daemon_factory("--hardware", "fake", "--clock", "lockstep", "--no-camera", "--lockstep-spin-s", "0",
                       robot_id="ls_nospin")
    with d.client() as c:
        r0 = c.step(1)
        a = c.info()["lockstep"]
        for _ in range(20):
            c.step(2)
        time.sleep(0.3)
        r1 = c.step(1)
        info = c.info()
    b = info["lockstep"]
    assert r1.arm.tick - r0.arm.tick == 41
    assert b["requests"] - a["requests"] == 21 and b["taken_spinning"] == a["taken_spinning"] == 0
    assert b["waited_s"] - a["waited_s"] >= 0.3
    wake = info["cpu_wake_latency"]
    if os.access("/dev/cpu_dma_latency", os.W_OK):
        assert wake["held"] is True and wake["requested_us"] == 0
    else:
        assert wake["held"] is False and wake["error"]


def test_camera_frame_on_request(ls_daemon) -> None:
    with ls_daemon.client() as c:
        c.subscribe_camera()
        time.sleep(0.2)
        c.step(1, render=True)
        f = c.camera_frame(timeout_s=20.0)
        K = f.intrinsics
        assert f.color_rgb.shape == (K.height, K.width, 3) and f.color_rgb.dtype == np.uint8
        assert f.depth_m.shape == (K.height, K.width) and f.depth_m.dtype == np.float32
        valid = f.depth_m[f.depth_m > 0]
        assert valid.size > 0.5 * f.depth_m.size and np.all(np.isfinite(valid))
        assert 0.2 < float(np.median(valid)) < 6.0
        assert f.color_rgb.std() > 5.0, "a real render, not a blank image"


def test_malformed_step_request_is_answered_and_counted(ls_daemon) -> None:
    with ls_daemon.client() as c:
        before = c.info()["counters"]["malformed_by_key"].get("step", 0)
        bad = m.StepRequest(3).encode()[:-2]
        from pdlor.transport import open_session

        raw = open_session(connect=[ls_daemon.endpoint])
        reply = None
        for r in raw.get(m.keys(ls_daemon.robot_id).step, payload=bad, timeout=5.0):
            reply = m.decode(r.ok.payload.to_bytes())
        raw.close()
        assert isinstance(reply, m.ErrorReply) and reply.code == m.ErrorCode.MALFORMED and reply.reason
        assert c.info()["counters"]["malformed_by_key"]["step"] == before + 1
        # a rejected embedded command steps nothing
        t = c.step(1).arm.tick
        with pytest.raises(LimitViolation, match="rejected|limit"):
            c.step(10, m.MoveJoint(np.full(6, 9.0)))
        assert c.step(1).arm.tick == t + 1


def _step_until(c, pred, n: int = 10, max_ticks: int = 3000):  # noqa: ANN001, ANN202
    r = c.step(1)
    for _ in range(max_ticks // n):
        if pred(r):
            return r
        r = c.step(n)
    raise AssertionError(f"condition not reached in {max_ticks} ticks; last safety: {r.safety}")


def _above_the_flat_face(c) -> np.ndarray:  # noqa: ANN001
    """Move tool0 to 0.19 m, just above the middle tool flange, turned 60 degrees about its
    axis (at home the pegs stand over the holes; turned, they land on the flat face between
    them), and wait there at rest; returns that pose [xyz, quat_xyzw]."""
    r = c.step(5)
    p = r.arm.tcp_pose_b.copy()
    p[2] = 0.19
    p[3:7] = matrix_to_quat(quat_to_matrix(p[3:7]) @ rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 3])))
    c.step(1, m.MovePose(p, speed_m_s=0.1))
    _step_until(c, lambda r: abs(r.arm.tcp_pose_b[2] - 0.19) < 1e-4 and np.max(np.abs(r.arm.dq_rad_s)) < 1e-3,
                n=50, max_ticks=5000)
    return p


def _press_the_face_until_the_stop(c, speed_m_s: float):  # noqa: ANN001, ANN202
    """From above the flat face, move_pose 2 cm down into it at ``speed_m_s`` until the force
    limit trips; returns that step's reply."""
    p = _above_the_flat_face(c)
    p[2] = 0.17
    c.step(1, m.MovePose(p, speed_m_s=speed_m_s))
    r = _step_until(c, lambda r: r.safety.latched)
    assert r.safety.rule == m.SafetyRule.FORCE_LIMIT
    return r


@pytest.mark.slow
def test_force_trip_in_contact_reset_recovery_retreat_normal(daemon_factory) -> None:
    """Pegs pressed into a tool flange trip the force limit; a reset while the force persists
    enters RECOVERY (UR safety mode 4) instead of deadlocking: a move further into the contact
    is refused, a retreat is accepted, runs slowly, and leaving the violation gives NORMAL."""
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_force")
    with d.client() as c:
        # Down onto the face at 1.5 cm/s: the stop comes with the drives' targets in the face, so
        # the force persists after it (~220 N). The face is PyBullet's coarse mesh contact, whose
        # force jitters by tens of newtons at that load: 1.2-1.8 cm/s all pass here, while one
        # unlucky spike in the first tick of the retreat re-trips the recovery at 2 cm/s.
        r = _press_the_face_until_the_stop(c, 0.015)
        assert "force" in r.safety.reason
        assert r.arm.protective_stop and r.arm.safety_mode == 3  # UR PROTECTIVE_STOP
        time.sleep(0.2)
        ev = [e for e in c.safety_events() if e.rule == m.SafetyRule.FORCE_LIMIT]
        assert ev and ev[0].latched, "the trip is reported on Zenoh"
        r = c.step(200)  # latched: it does not clear by itself, motion is refused
        assert r.arm.protective_stop and r.safety.latched
        assert np.linalg.norm(r.wrench.wrench_ft[:3]) > 100.0, "still pressed into the flange"
        with pytest.raises(LimitViolation, match="protective stop"):
            c.step(1, m.MoveJoint(r.arm.q_rad + 0.01))
        # reset while the force persists: RECOVERY, not a refusal
        r = c.step(1, m.ResetProtectiveStop())
        assert not r.safety.latched and not r.arm.protective_stop
        assert r.arm.safety_mode == 4 and r.safety.safety_mode == 4  # UR RECOVERY
        assert r.safety.reason.startswith("recovery: force")
        r = c.step(20)
        assert r.arm.safety_mode == 4, f"holding in contact does not re-trip: {r.safety.reason}"
        down = r.arm.tcp_pose_b.copy()
        down[2] -= 0.01
        with pytest.raises(LimitViolation, match="away from the contact"):
            c.step(1, m.MovePose(down))
        up = r.arm.tcp_pose_b.copy()
        up[2] += 0.03
        r = c.step(1, m.MovePose(up))
        r = _step_until(c, lambda r: r.arm.safety_mode != 4, n=2)
        assert r.arm.safety_mode == 1 and not r.safety.latched, r.safety.reason  # NORMAL, not re-tripped
        assert np.linalg.norm(r.wrench.wrench_ft[:3]) <= 100.0
        time.sleep(0.2)
        assert any("recovery complete" in e.reason for e in c.safety_events())
        r = c.step(500)
        r = c.step(500)
        np.testing.assert_allclose(r.arm.tcp_pose_b[:3], up[:3], atol=1e-4)  # arrived, at full speed again
        assert r.arm.safety_mode == 1 and np.linalg.norm(r.wrench.wrench_ft[:3]) < 20.0


def test_workspace_box_trips_when_the_path_leaves_it_and_recovery_refuses_going_further(daemon_factory) -> None:
    # tool0/flange start at x = 0.45 m, 0.515 m from the base axis; turning joint 0 swings the
    # flange along a circle through x = 0.515 m, outside a box that ends at x = 0.49 m, while
    # the move's end point is inside it (so the command itself is accepted).
    cfg = "[pipeline.safety]\nworkspace_max_b_m = [0.49, 1.3, 1.5]\n"
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_box",
                       config_text=cfg)
    with d.client() as c:
        r = c.step(5)
        assert not r.safety.latched
        c.step(1, m.MoveJoint(r.arm.q_rad + np.array([-1.0, 0, 0, 0, 0, 0])))
        r = _step_until(c, lambda r: r.safety.latched)
        assert r.safety.rule == m.SafetyRule.WORKSPACE and "workspace" in r.safety.reason
        assert r.arm.safety_mode == 3 and r.arm.protective_stop
        r = c.step(300)
        assert r.arm.protective_stop and np.max(np.abs(r.arm.dq_rad_s)) < 1e-2
        q_out = r.arm.q_rad.copy()
        r = c.step(1, m.ResetProtectiveStop())  # still outside the box: RECOVERY
        assert not r.safety.latched and r.arm.safety_mode == 4 and "workspace" in r.safety.reason
        with pytest.raises(LimitViolation, match="workspace box"):  # further out: refused
            c.step(1, m.MoveJoint(q_out + np.array([-0.2, 0, 0, 0, 0, 0])))
        # an episode reset puts the world back: arm at home, stop cleared, commands work
        r = c.reset_world()
        assert not r.safety.latched and not r.arm.protective_stop and r.arm.safety_mode == 1
        np.testing.assert_allclose(r.arm.q_rad, c.info()["hardware_info"]["q_home_rad"], atol=1e-6)
        r = c.step(100, m.MoveJoint(r.arm.q_rad + np.array([0.1, 0, 0, 0, 0, 0])))
        assert not r.safety.latched and r.arm.q_rad[0] > np.asarray(c.info()["hardware_info"]["q_home_rad"])[0]


def test_reset_world_to_a_joint_state_and_a_pose(ls_daemon) -> None:
    with ls_daemon.client() as c:
        home = np.asarray(c.info()["hardware_info"]["q_home_rad"])
        q = home + np.array([0.1, -0.05, 0.05, 0.0, 0.1, 0.0])
        r = c.reset_world(q_rad=q)
        np.testing.assert_allclose(r.arm.q_rad, q, atol=1e-6)
        p = r.arm.tcp_pose_b.copy()
        p[2] += 0.02
        r = c.reset_world(pose_b=p)
        assert np.linalg.norm(r.arm.tcp_pose_b[:3] - p[:3]) < 1e-4
        with pytest.raises(LimitViolation, match="unreachable"):
            c.reset_world(pose_b=np.r_[3.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0])


@pytest.mark.slow
def test_move_pose_and_move_joint_keep_their_speeds_through_the_daemon(daemon_factory) -> None:
    """Through Zenoh and the simulated UR10: ``move_pose`` runs tool0 along a straight line at
    its ``speed_m_s``; ``move_joint``'s leading joint at its ``speed_rad_s`` (measured state)."""
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_speed")
    with d.client() as c:
        r = c.step(5)
        p0 = r.arm.tcp_pose_b.copy()
        p1 = p0.copy()
        p1[:3] += np.array([0.06, -0.04, 0.05])
        c.step(1, m.MovePose(p1, speed_m_s=0.05, accel_m_s2=0.5))
        P = []
        for _ in range(900):  # 1.8 s: the move takes 1.78 s
            r = c.step(2)
            P.append(r.arm.tcp_pose_b[:3].copy())
        P = np.array(P)
        speed = np.linalg.norm(np.diff(P, axis=0), axis=1) / 0.004
        assert 0.048 < np.max(speed) < 0.0515
        u = (p1[:3] - p0[:3]) / np.linalg.norm(p1[:3] - p0[:3])
        rel = P - p0[:3]
        assert np.max(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)) < 2e-4  # a straight line
        r = c.step(100)
        assert np.allclose(r.arm.tcp_pose_b[:3], p1[:3], atol=2e-4)
        q0 = r.arm.q_rad.copy()
        c.step(1, m.MoveJoint(q0 + np.array([0.4, -0.2, 0.1, 0.0, 0.0, 0.3]), speed_rad_s=0.25, accel_rad_s2=1.0))
        Q = np.array([c.step(2).arm.q_rad for _ in range(1000)])
        v = np.abs(np.diff(Q, axis=0)) / 0.004
        assert 0.24 < np.max(v[:, 0]) < 0.26  # the leading joint cruises at 0.25 rad/s
        assert np.allclose(Q[-1], q0 + np.array([0.4, -0.2, 0.1, 0.0, 0.0, 0.3]), atol=2e-3)


@pytest.mark.slow
def test_a_reset_after_a_contact_stop_holds_the_arm_where_it_stopped(daemon_factory) -> None:
    """A gentle press trips the force limit and the simulated UR halts by itself; once the
    force has fallen under the limit a reset gives NORMAL and the arm stays put: the daemon does
    not send the pipeline's braked command (which went on deeper into the face)."""
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_gentle")
    with d.client() as c:
        _press_the_face_until_the_stop(c, 0.005)
        r = c.step(200)
        f_stop = float(np.linalg.norm(r.wrench.wrench_ft[:3]))
        assert f_stop < 100.0, "the stop left the pegs resting on the face"
        pose_stop = r.arm.tcp_pose_b.copy()
        r = c.step(1, m.ResetProtectiveStop())
        assert not r.safety.latched and r.arm.safety_mode == 1  # NORMAL: the cause is gone
        forces = []
        for _ in range(20):
            r = c.step(5)
            forces.append(float(np.linalg.norm(r.wrench.wrench_ft[:3])))
        assert r.arm.safety_mode == 1 and not r.safety.latched
        assert max(forces) < f_stop + 10.0  # not pressed back into the face
        np.testing.assert_allclose(r.arm.tcp_pose_b[:3], pose_stop[:3], atol=1e-4)


def test_sigterm_during_a_long_step_stops_the_daemon_at_once(daemon_factory) -> None:
    """A step of a million ticks takes minutes; SIGTERM cuts it short (it used to run to its
    end, deaf to the signal), and a client still waiting hears why."""
    import signal
    import threading

    from pdlor.errors import PdlorError

    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_long")
    errors: list[BaseException] = []
    with d.client() as c:
        c.step(1)

        def long_step() -> None:
            try:
                c.step(m.MAX_STEP_TICKS, timeout_s=60.0)
            except PdlorError as e:
                errors.append(e)

        t = threading.Thread(target=long_step, daemon=True)
        t.start()
        time.sleep(1.0)  # well inside the step (>= 60 s of wall time on any machine)
        t0 = time.monotonic()
        rc = d.stop(signal.SIGTERM, timeout_s=20.0)
        took = time.monotonic() - t0
        t.join(10.0)
    assert rc == 0, d.log()[-2000:]
    assert took < 15.0, f"exit took {took:.1f} s"
    assert errors and "daemon shutting down: stepped" in str(errors[0]), errors
    assert "cut short" in d.log()


def test_a_step_whose_client_gave_up_stops_at_its_timeout(ls_daemon) -> None:
    """A step of a million ticks takes minutes. Its client waits 1 s: the daemon stops it
    then, instead of serving it to its end while every later step queues behind it; the ticks
    that ran stay run, and the next step goes on from there at once."""
    from pdlor.errors import DeviceTimeoutError

    with ls_daemon.client() as c:
        start = c.step(1).arm.tick
        before = c.info()["lockstep"]["cut_short"]
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeoutError):
            c.step(m.MAX_STEP_TICKS, timeout_s=1.0)
        t1 = time.monotonic()
        r = c.step(1, timeout_s=20.0)
        took = time.monotonic() - t1
        assert t1 - t0 < 5.0
        assert took < 5.0, f"the next step waited {took:.1f} s behind the abandoned one"
        # some ticks of the abandoned step ran (>= 100 in 1 s on any machine), far from all
        assert start + 100 < r.arm.tick < start + m.MAX_STEP_TICKS // 10
        assert c.info()["lockstep"]["cut_short"] == before + 1
    assert "cut short" in ls_daemon.log() and "timeout of 1 s passed" in ls_daemon.log()


def test_the_sim_daemon_compensates_the_simulated_tools_weight(daemon_factory) -> None:
    """Its pipeline had no payload: tilting the tool by 1.2 rad read as 4.7 N of external
    force in the compensated wrench (which the admittance follows and the force limit counts)."""
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--no-camera", robot_id="ls_payload")
    with d.client() as c:
        r = c.step(1)
        q0 = r.arm.q_rad.copy()
        for tilt in (0.0, 1.2, -0.8):
            r = c.step(1, m.MoveJoint(q0 + np.array([0.0, 0.0, 0.0, 0.0, tilt, 0.0]), 1.0, 3.0))
            r = c.step(1500)
            assert abs(r.arm.q_rad[4] - (q0[4] + tilt)) < 2e-3
            f = np.linalg.norm(r.wrench.wrench_ctrl[:3])
            assert f < 0.3, f"tilt {tilt} rad: {f:.2f} N of phantom external force"
            assert np.linalg.norm(r.wrench.wrench_ft[:3]) > 3.0  # the sensor itself reads the tool's weight
    assert "pipeline payload from the simulated tool: 0.425 kg" in d.log()


def test_a_render_steps_frame_is_the_one_camera_frame_returns(ls_daemon) -> None:
    """The frame comes after the step's reply: camera_frame() right after step(render=True)
    returned the previous step's frame five times out of six."""
    with ls_daemon.client() as c:
        c.subscribe_camera()
        time.sleep(0.2)
        for _ in range(4):
            r = c.step(5, render=True)
            f = c.camera_frame(timeout_s=20.0)
            assert f.stamp_s == r.arm.stamp_s, (f.stamp_s, r.arm.stamp_s)


def test_step_replies_take_no_state_sequence_numbers(ls_daemon) -> None:
    """The reply's arm state took a number of the state stream: a subscriber counting gaps saw
    one lost state per step."""
    with ls_daemon.client() as c:
        seen: list[tuple[int, int]] = []
        c.subscribe_state(lambda s: seen.append((s.seq, s.tick)))
        time.sleep(0.2)
        replies = [c.step(1) for _ in range(5)]
        deadline = time.monotonic() + 5.0
        while len([t for _, t in seen if t >= replies[-1].arm.tick]) == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        by_tick = dict((t, s) for s, t in seen)
        for r in replies:
            assert by_tick[r.arm.tick] == r.arm.seq
        seqs = [by_tick[r.arm.tick] for r in replies]
        assert seqs == list(range(seqs[0], seqs[0] + 5)), seqs


def test_a_reset_reply_carries_no_wrench_of_the_last_episode(ls_daemon) -> None:
    with ls_daemon.client() as c:
        r = c.step(1)
        c.step(1, m.SelectController(m.ControllerMode.ADMITTANCE))
        c.step(1, m.PoseOffset(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0])))
        c.step(50)  # moving: the controller's wrench is not zero
        r = c.reset_world()
        assert np.array_equal(r.wrench.wrench_ctrl, np.zeros(6)), r.wrench.wrench_ctrl
        c.step(1, m.SelectController(m.ControllerMode.POSITION))


def test_the_cadence_camera_keeps_its_rate_in_simulated_time(daemon_factory) -> None:
    """Each next frame was due a period after the tick that rendered, not after the one
    before it: at 30 Hz on 2 ms ticks frames came every 34 ms (29.4 Hz)."""
    d = daemon_factory("--hardware", "sim", "--clock", "lockstep", "--lockstep-camera", "cadence",
                       robot_id="ls_cadence")
    with d.client() as c:
        c.step(1)
        t0 = c.step(1).arm.stamp_s
        frames0 = c.info()["camera"]["frames_published"]
        c.step(1500)  # 3 s of simulated time
        frames = c.info()["camera"]["frames_published"] - frames0
    assert frames in (89, 90, 91), f"{frames} frames in 3 s at 30 Hz (from t = {t0:g} s)"
