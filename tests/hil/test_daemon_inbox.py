"""Realtime commands wait in Zenoh's FIFO until the loop takes them: a daemon in this process
(kinematic fakes, realtime clock, real Zenoh on loopback), whose loop the test ticks by hand,
and a client that sends a burst of three queues' worth of commands while the loop stands
still. Nothing is applied before a tick, nothing is lost, at most one queue is taken per tick,
and the commands apply in order."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pdlor import messages as m
from pdlor.client import RobotClient
from pdlor.daemon import Daemon, DaemonConfig
from pdlor.errors import LimitViolation

pytestmark = pytest.mark.hil


def _connect(d: Daemon, robot_id: str, ep: str) -> RobotClient:
    """RobotClient.connect against a daemon whose loop this test runs by hand: connect
    queries info, which a realtime daemon answers in its loop's idle time, so pump that."""
    box: list = []
    t = threading.Thread(target=lambda: box.append(RobotClient.connect(robot_id, [ep], timeout_s=10.0)),
                         daemon=True)
    t.start()
    while t.is_alive():
        d._serve_info_queries(time.perf_counter() + 0.01, time.perf_counter)
        time.sleep(0.001)
    assert box, "connect failed"
    return box[0]


def _burst(loop, c: RobotClient) -> tuple[list[np.ndarray], threading.Thread]:
    """Start sending three queues' worth of distinct stiffness actions from ``c``."""
    n = 3 * loop.cfg.command_queue_size
    actions = [np.full(6, (i + 1) / n) for i in range(n)]
    sender = threading.Thread(target=lambda: [c.set_stiffness(a) for a in actions], daemon=True)
    sender.start()
    return actions, sender


def _assert_in_force(loop, action: np.ndarray) -> None:
    """The stiffness the loop applies is the one ``action`` maps to (the last one sent)."""
    ac = loop.pipe.cfg.admittance
    k = np.asarray(ac.k_min) + action * (np.asarray(ac.k_max) - np.asarray(ac.k_min))
    np.testing.assert_allclose(loop.pipe.admittance.stiffness, k)


def test_a_burst_waits_in_the_fifo_and_every_command_applies_in_order(tcp_port) -> None:
    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="inbox", listen=(ep,), hardware="fake", camera=False))
    d.open()
    try:
        loop = d.loop
        assert loop is not None and loop.inbox is not None
        cap = loop.cfg.command_queue_size
        with _connect(d, "inbox", ep) as c:
            actions, sender = _burst(loop, c)
            n = len(actions)
            time.sleep(1.0)
            # the loop has not ticked: nothing was taken, however many arrived
            assert loop.counters.commands_accepted == 0
            per_tick: list[int] = []
            t_end = time.monotonic() + 30.0
            while loop.counters.commands_accepted < n and time.monotonic() < t_end:
                before = loop.counters.commands_accepted
                loop.tick()
                per_tick.append(loop.counters.commands_accepted - before)
                time.sleep(0.002)
            sender.join(timeout=10.0)
        k = loop.counters
        assert k.commands_accepted == n, (k.commands_accepted, per_tick)
        assert k.commands_rejected == 0 and k.queue_overflows == 0 and k.malformed == 0
        assert max(per_tick) <= cap
        assert per_tick[0] == cap  # the first tick takes a full queue from the burst
        # in order: the last action sent is the one in force
        _assert_in_force(loop, actions[-1])
    finally:
        d.close()


def test_commands_are_taken_while_the_loop_waits_and_applied_at_the_next_tick(tcp_port) -> None:
    """While the loop spins to its deadline it takes (decodes) commands as they arrive, at
    most what the loop's queue has room for, and applies none of them before the tick."""
    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="intake", listen=(ep,), hardware="fake", camera=False, spin_s=0.01))
    d.open()
    try:
        loop = d.loop
        assert loop is not None
        cap = loop.cfg.command_queue_size
        with _connect(d, "intake", ep) as c:
            actions, sender = _burst(loop, c)
            n = len(actions)
            time.sleep(1.0)
            per_tick: list[int] = []
            waits: list[int] = []
            t_end = time.monotonic() + 30.0
            while loop.counters.commands_accepted < n and time.monotonic() < t_end:
                before = loop.counters.commands_accepted
                d._wait_until(time.perf_counter() + 0.01)  # spins the whole 10 ms
                assert loop.counters.commands_accepted == before  # taken, not applied
                waiting = cap - loop.queue_room()
                waits.append(waiting)
                loop.tick()
                per_tick.append(loop.counters.commands_accepted - before)
                # the tick applied what the wait took, and its own inbox what was left of a queue
                assert waiting <= per_tick[-1] <= cap
            sender.join(timeout=10.0)
        k = loop.counters
        assert k.commands_accepted == n, (k.commands_accepted, per_tick)
        assert k.queue_overflows == 0 and k.commands_rejected == 0
        assert per_tick[0] == cap and max(per_tick) <= cap
        assert waits[0] > 0  # the wait itself took commands from the full FIFO
        _assert_in_force(loop, actions[-1])
    finally:
        d.close()


def test_a_command_stamped_with_a_state_is_measured_from_that_state(tcp_port) -> None:
    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="obs2act", listen=(ep,), hardware="fake", camera=False, spin_s=0.01))
    d.open()
    try:
        loop = d.loop
        assert loop is not None
        with _connect(d, "obs2act", ep) as c:
            loop.tick()  # publishes an arm state
            st = c.wait_state()
            c.command(m.Stiffness(np.full(6, 0.5)), stamp_s=st.stamp_s)  # answers that state
            c.set_stiffness(np.full(6, 0.25))  # stamped now, on the client's CLOCK_MONOTONIC
            t_end = time.monotonic() + 10.0
            while loop.queue_room() > loop.cfg.command_queue_size - 2 and time.monotonic() < t_end:
                d._wait_until(time.perf_counter() + 0.01)
            loop.tick()
            with pytest.raises(LimitViolation, match="finite"):
                c.command(m.Stiffness(np.full(6, 0.5)), stamp_s=float("nan"))
        info = d.info()
        assert info["state_to_command_latency"]["samples"] == 1
        assert info["command_latency"]["samples"] == 1
        assert 0.0 < info["state_to_command_latency"]["p50_us"] < 10e6
        assert loop.counters.commands_accepted == 2
    finally:
        d.close()


def test_info_queries_are_answered_in_the_loops_idle_time(tcp_port) -> None:
    """Realtime: an info query waits in Zenoh's FIFO until the loop has the time to build the
    reply before its next deadline; with no time left it waits INFO_MAX_WAIT_S, then is
    answered anyway (an overloaded loop still answers)."""
    from pdlor.daemon import INFO_MAX_WAIT_S

    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="idleinfo", listen=(ep,), hardware="fake", camera=False))
    d.open()
    try:
        clock = time.perf_counter
        got: list[dict] = []
        connected = threading.Event()
        done = threading.Event()

        def ask() -> None:
            with RobotClient.connect("idleinfo", [ep], timeout_s=10.0) as c:  # queries info
                connected.set()
                got.append(c.info())
            done.set()

        threading.Thread(target=ask, daemon=True).start()
        t_end = clock() + 10.0
        while not d._info_pending and clock() < t_end:  # connect's query arrives
            d._serve_info_queries(clock(), clock)  # no time left before this "deadline"
            time.sleep(0.001)
        seen = clock()
        assert d._info_pending
        while clock() - seen < 0.5 * INFO_MAX_WAIT_S:
            d._serve_info_queries(clock(), clock)
            time.sleep(0.001)
        assert not connected.is_set()  # no idle time: not answered yet
        while not connected.is_set() and clock() < t_end:
            d._serve_info_queries(clock(), clock)
            time.sleep(0.001)
        assert connected.is_set() and clock() - seen >= 0.9 * INFO_MAX_WAIT_S  # answered anyway
        while not done.is_set() and clock() < t_end:  # the next query: answered in idle time
            d._wait_until(clock() + 0.01)
        assert done.is_set() and got[0]["robot_id"] == "idleinfo" and got[0]["clock"] == "realtime"
        assert "state_to_command_latency" in got[0] and "command_latency" in got[0]
    finally:
        d.close()


def test_overdue_info_queries_are_answered_one_per_idle_time(tcp_port) -> None:
    """A flood of info queries on a loop with no idle time costs it one reply per period."""
    import zenoh

    from pdlor.daemon import INFO_MAX_WAIT_S
    from pdlor.transport import open_session

    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="flood", listen=(ep,), hardware="fake", camera=False))
    d.open()
    try:
        clock = time.perf_counter
        with open_session(connect=[ep]) as s:
            time.sleep(0.5)
            replies = [s.get(d.keys.info, handler=zenoh.handlers.FifoChannel(4), timeout=20.0) for _ in range(5)]
            t_end = clock() + 10.0
            while len(d._info_pending) < 5 and clock() < t_end:
                d._serve_info_queries(clock(), clock)  # no time left: only taken, not answered
                time.sleep(0.001)
            assert len(d._info_pending) == 5
            time.sleep(INFO_MAX_WAIT_S + 0.05)  # all five are overdue now
            for left in (4, 3, 2, 1, 0):
                d._serve_info_queries(clock(), clock)
                assert len(d._info_pending) == left
            got = []
            for r in replies:
                rep = r.recv()
                got.append(m.decode(rep.ok.payload.to_bytes(), m.MsgType.INFO).info["robot_id"])
            assert got == ["flood"] * 5
    finally:
        d.close()


def test_an_overloaded_loop_still_answers_info(tcp_port) -> None:
    """Every tick takes more than two periods (a fake arm whose read takes 5 ms at 500 Hz),
    so the loop re-anchors after each one and never idles: info is still answered (the
    overdue rule), and the loop counts its misses."""
    ep = f"tcp/127.0.0.1:{tcp_port}"
    d = Daemon(DaemonConfig(robot_id="overload", listen=(ep,), hardware="fake", camera=False))
    d.open()
    arm = d.loop._arm  # the fake arm behind the loop
    read = arm.read

    def slow_read():  # noqa: ANN202
        time.sleep(0.005)
        return read()

    arm.read = slow_read
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        with RobotClient.connect("overload", [ep], timeout_s=10.0) as c:
            info = c.info(timeout_s=5.0)
        assert info["counters"]["missed_deadlines"] > 0
        assert info["loop"]["work_p50_us"] > 4000.0
        assert info["missed_ticks"]["logged"] > 0 and "read" in info["missed_ticks"]["largest_excess"]
        if info["missed_ticks"]["scheduler_reported"]:  # Linux: the kernel's account of each window
            for e in info["missed_ticks"]["last"]:
                # the window (the previous tick's start to this one's end) holds at least one
                # 5 ms sleep in read(): off the CPU, not waiting on the run queue
                assert e["window_us"] >= 4500.0 and e["on_cpu_us"] < e["window_us"] - 4000.0
                assert 0.0 <= e["run_queue_wait_us"] < e["window_us"]
    finally:
        d.request_stop()
        t.join(timeout=10.0)
        d.close()
