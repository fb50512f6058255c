"""State -> command -> state through Zenoh between two processes (daemon and this client).

Measured, all on one host, p50/p99 over ``--n`` rounds, the daemon in realtime with
``spin_s = --spin-s`` (default 0.002: the loop never sleeps, so it takes each command from
Zenoh's FIFO as it arrives, and the daemon's latency statistics end at arrival):

* ``command one-way``: the client stamps a servo command with CLOCK_MONOTONIC as it puts it;
  the daemon's loop takes it from Zenoh's FIFO (info ``command_latency``);
* ``state -> command``: the client receives arm state N and answers with a servo command
  stamped with state N's stamp; the daemon measures from its publication of state N to taking
  the command (info ``state_to_command_latency``): both Zenoh hops, both processes' Python,
  one clock. This is the round trip a policy's action has to make before the next tick;
* ``state -> command -> ack``: the client receives arm state N, answers with a command, and
  waits for the daemon's acknowledgement, which the loop publishes when it applies the command
  at the start of its next tick. This is what a policy sees end to end; it includes the wait
  for the next tick (up to one period), so it is bounded below by the tick schedule;
* ``info query``: a get/reply with the daemon (transport + a JSON encode, answered on Zenoh's
  thread, which must take the GIL from the loop).

With ``--spin-s 0.0002`` (the daemon's default pacing) commands that arrive while the loop
sleeps wait until it wakes, and both latencies include that wait.

    .venv/bin/python bench/bench_roundtrip.py [--n 2000] [--spin-s 0.002] [--client-wait spin]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _daemon import Daemon, wake_text

from pdlor import messages as m
from pdlor.client import RobotClient


def pct(x: list[float]) -> str:
    a = np.asarray(x) * 1e6
    return f"p50 {np.percentile(a, 50):7.0f} us  p99 {np.percentile(a, 99):7.0f} us  (n={len(a)})"


def stat(d: dict) -> str:
    return f"p50 {d['p50_us']:7.0f} us  p99 {d['p99_us']:7.0f} us  (n={d['samples']})"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--hardware", default="sim", choices=["sim", "fake"])
    p.add_argument("--spin-s", type=float, default=0.002, help="daemon [daemon] spin_s")
    p.add_argument("--client-wait", choices=["block", "spin"], default="block",
                   help="how the client waits for the next state: RobotClient.next_state on a condition "
                        "(block) or busy-waiting (spin)")
    p.add_argument("--cpu-wake-latency-us", type=int, default=None,
                   help="daemon cpu_wake_latency_us (default: the daemon's, 0: idle CPUs poll; -1: leave alone)")
    a = p.parse_args()
    n = min(a.n, 4096)  # the daemon's latency windows hold 4096 samples
    wake = [] if a.cpu_wake_latency_us is None else ["--cpu-wake-latency-us", str(a.cpu_wake_latency_us)]
    with Daemon("--hardware", a.hardware, "--clock", "realtime", "--no-camera", *wake,
                config_text=f"[daemon]\nspin_s = {a.spin_s}\n") as d, \
            RobotClient.connect(d.robot_id, [d.endpoint]) as c:
        st = c.wait_state()
        q = st.q_rad.copy()
        busy = a.client_wait == "spin"
        # state N -> servo command stamped now (one-way, measured by the daemon)
        for _ in range(n):
            c.next_state(busy_wait=busy)
            c.servo_joint(q)
        # state N -> servo command stamped with state N's stamp (measured by the daemon)
        for _ in range(n):
            c.command(m.ServoJoint(q), stamp_s=c.next_state(busy_wait=busy).stamp_s)
        info = c.info()
        wake_txt = wake_text(info)
        one_way, s2c = info["command_latency"], info["state_to_command_latency"]
        # state -> command -> ack (applied at the next tick)
        rtt: list[float] = []
        for _ in range(min(n, 1000)):
            c.wait_state(newer_than_tick=c.state().tick)
            t = time.perf_counter()
            c.command(m.SelectController(m.ControllerMode.POSITION), wait=True)
            rtt.append(time.perf_counter() - t)
        q_rtt: list[float] = []
        for _ in range(min(n, 500)):
            t = time.perf_counter()
            c.info()
            q_rtt.append(time.perf_counter() - t)
    print(f"pdlor daemon ({a.hardware}, realtime 500 Hz, spin_s {a.spin_s:g}) <-> client over Zenoh on 127.0.0.1 "
          f"(client waits for states: {a.client_wait}; {wake_txt})")
    print(f"  command one-way (client put -> taken by the loop):      {stat(one_way)}")
    print(f"  state -> command (state published -> command taken):    {stat(s2c)}")
    print(f"  state -> command -> ack (includes the wait for the tick): {pct(rtt)}")
    print(f"  info query get/reply:                                   {pct(q_rtt)}")


if __name__ == "__main__":
    main()
