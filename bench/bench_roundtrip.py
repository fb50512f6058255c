"""State -> command -> state through Zenoh between two processes (daemon and this client).

Measured, all on one host, p50/p99 over ``--n`` rounds:

* ``command one-way``: client stamps a servo command with CLOCK_MONOTONIC, the daemon's loop
  takes it from Zenoh's queue at the start of its next tick (daemon's own statistic, info
  ``command_latency``; so it includes the wait for that tick, 0-2 ms);
* ``state -> command -> ack``: the client receives arm state N, answers with a command, and
  waits for the daemon's acknowledgement, which the loop publishes when it applies the command
  at the start of its next tick. This is what a policy sees; it includes the wait for the next
  tick (up to one period), so it is bounded below by the tick schedule, not by Zenoh.
* ``info query``: a get/reply with the daemon (pure transport + a small JSON encode).

    .venv/bin/python bench/bench_roundtrip.py [--n 2000]
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
from _daemon import Daemon

from pdlor import messages as m
from pdlor.client import RobotClient


def pct(x: list[float]) -> str:
    a = np.asarray(x) * 1e6
    return f"p50 {np.percentile(a, 50):7.0f} us  p99 {np.percentile(a, 99):7.0f} us  (n={len(a)})"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--hardware", default="sim", choices=["sim", "fake"])
    a = p.parse_args()
    with Daemon("--hardware", a.hardware, "--clock", "realtime", "--no-camera") as d, \
            RobotClient.connect(d.robot_id, [d.endpoint]) as c:
        st = c.wait_state()
        q = st.q_rad.copy()
        # state -> servo command -> (one-way latency measured by the daemon)
        ev = threading.Event()
        unsub = c.subscribe_state(lambda s: ev.set())
        for _ in range(a.n):
            ev.clear()
            ev.wait(1.0)
            c.servo_joint(q)
        unsub()
        one_way = c.info()["command_latency"]
        # state -> command -> ack (applied at the next tick)
        rtt: list[float] = []
        for _ in range(min(a.n, 1000)):
            c.wait_state(newer_than_tick=c.state().tick)
            t = time.perf_counter()
            c.command(m.SelectController(m.ControllerMode.POSITION), wait=True)
            rtt.append(time.perf_counter() - t)
        q_rtt: list[float] = []
        for _ in range(min(a.n, 500)):
            t = time.perf_counter()
            c.info()
            q_rtt.append(time.perf_counter() - t)
    print(f"pdlor daemon ({a.hardware}, realtime 500 Hz) <-> client over Zenoh on 127.0.0.1")
    print(f"  command one-way (client put -> taken at the next tick): p50 {one_way['p50_us']:.0f} us  "
          f"p99 {one_way['p99_us']:.0f} us  (n={one_way['samples']})")
    print(f"  state -> command -> ack (includes the wait for the next tick): {pct(rtt)}")
    print(f"  info query get/reply:                                    {pct(q_rtt)}")


if __name__ == "__main__":
    main()
