"""Lockstep speed: simulated seconds per wall second, rendering off.

* through the daemon: a client sends step requests of ``n`` ticks (1, 10, 50, 500) and waits
  for each reply (state published once per step);
* in process: the same control loop (ControlPipeline + SimWorld) without Zenoh, for reference,
  with the mean time of each section of a tick (``ControlLoop.tick_sections_s``).

Under each daemon line, where a request's time went (means over the phase): the ticks, the
rest of the daemon's serving (decode, reply build), the reply hand-off, and what is left: the
transport both ways and the client's and Zenoh's Python around it (from the daemon's info
``lockstep``), and how many requests the daemon took while it busy-waited for them
(``lockstep_spin_s``).

    .venv/bin/python bench/bench_lockstep.py [--seconds 20] [--lockstep-spin-s 0] [--cpu-wake-latency-us -1]

``--seconds`` is the simulated time of the 500-tick phase and of the in-process run (20 s: a
second of wall time at 20x; 1 and 10 ticks per step run 1 s, 50 ticks 4 s). The 500-tick line
also gives the median and the slowest of its requests (one simulated second each): a host
stall of a few tens of milliseconds shows there and not in the others.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _daemon import Daemon

from pdlor import messages as m
from pdlor.client import RobotClient


def split_text(before: dict, after: dict, wall_s: float) -> str:
    """One request's time, mean over a phase: the daemon's share (info ``lockstep``, summed
    since it started: the difference of two replies) and the rest, which is the transport both
    ways and both processes' Python around it (the client's encode and decode, Zenoh's)."""
    d = {k: after[k] - before[k] for k in ("requests", "ticks", "taken_spinning", "ticks_s", "serve_s", "reply_s")}
    n = d["requests"]
    if n <= 0:
        return "no requests counted"
    us = {k: d[k] / n * 1e6 for k in ("ticks_s", "serve_s", "reply_s")}
    rest = wall_s / n * 1e6 - us["serve_s"] - us["reply_s"]
    return (f"per request {wall_s / n * 1e6:7.0f} us: ticks {us['ticks_s']:.0f} "
            f"({d['ticks_s'] / max(d['ticks'], 1) * 1e6:.0f} us each), rest of serving "
            f"{us['serve_s'] - us['ticks_s']:.0f}, reply {us['reply_s']:.0f}, transport and client {rest:.0f}; "
            f"{d['taken_spinning']} of {n} taken while the daemon busy-waited")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=20.0,
                   help="simulated seconds of the 500-tick phase and the in-process run")
    p.add_argument("--hardware", default="sim", choices=["sim", "fake"])
    p.add_argument("--lockstep-spin-s", type=float, default=None,
                   help="daemon lockstep_spin_s (default: the daemon's, 0.002; 0: it never busy-waits)")
    p.add_argument("--cpu-wake-latency-us", type=int, default=None,
                   help="daemon cpu_wake_latency_us (default: the daemon's, 0: idle CPUs poll; -1: leave alone)")
    a = p.parse_args()
    dt = 0.002
    extra = [] if a.lockstep_spin_s is None else ["--lockstep-spin-s", str(a.lockstep_spin_s)]
    if a.cpu_wake_latency_us is not None:
        extra += ["--cpu-wake-latency-us", str(a.cpu_wake_latency_us)]
    print(f"lockstep speed, {a.hardware} hardware, 500 Hz control, no rendering"
          + (f" (daemon {' '.join(extra)})" if extra else ""))
    with Daemon("--hardware", a.hardware, "--clock", "lockstep", "--no-camera", *extra) as d, \
            RobotClient.connect(d.robot_id, [d.endpoint]) as c:
        r = c.step(1)
        q0 = r.arm.q_rad.copy()
        for n, sim_s in ((1, min(a.seconds, 1.0)), (10, min(a.seconds, 1.0)), (50, min(a.seconds, 4.0)),
                         (500, a.seconds)):
            ticks = max(n, int(round(sim_s / dt / n)) * n)
            c.step(1, m.MoveJoint(q0 + np.array([0.3, 0, 0, 0, 0, 0])))
            before = c.info()["lockstep"]
            walls = []
            t = time.perf_counter()
            done = 0
            every = int(round(4.0 / dt))  # a new joint move every 4 simulated seconds, as in a 4 s phase
            while done < ticks:
                cmd = None
                if done and done % every < n:
                    toward = q0 + np.array([0.3, 0, 0, 0, 0, 0]) * ((done // every + 1) % 2)
                    cmd = m.MoveJoint(toward)
                t_req = time.perf_counter()
                c.step(n, cmd)
                walls.append(time.perf_counter() - t_req)
                done += n
            wall = time.perf_counter() - t
            after = c.info()["lockstep"]
            per_req = ""
            if n == 500:
                rates = n * dt / np.asarray(walls)
                per_req = (f"; its {len(walls)} requests: median {np.median(rates):.2f}, slowest "
                           f"{rates.min():.2f} sim-s per wall-s")
            print(f"  daemon, {n:3d} ticks/step: {done * dt / wall:6.2f} sim-s per wall-s "
                  f"({wall / done * 1e6:.0f} us per tick){per_req}")
            print("    " + split_text(before, after, wall))
            c.step(1, m.MoveJoint(q0))
            c.step(500)
    from pdlor.robot_loop import ControlLoop, ListSink, LoopConfig, build_hardware

    class Null(ListSink):
        def arm_state(self, msg) -> None:  # noqa: ANN001
            pass

        def wrench(self, msg) -> None:  # noqa: ANN001
            pass

    hw = build_hardware(a.hardware, 500.0, True)
    loop = ControlLoop(hw, Null(), LoopConfig(lockstep=True))
    loop.start()
    q_home = loop._last_state.q_rad.copy()
    loop.submit("cmd/move_joint", m.MoveJoint(q_home + np.array([0.3, 0, 0, 0, 0, 0])))
    ticks = int(a.seconds / dt)
    every = int(round(4.0 / dt))
    t = time.perf_counter()
    for i in range(ticks):
        if i and i % every == 0:  # as through the daemon: a new joint move every 4 simulated seconds
            loop.submit("cmd/move_joint", m.MoveJoint(q_home + np.array([0.3, 0, 0, 0, 0, 0]) * ((i // every + 1) % 2)))
        loop.tick(feed_watchdog=True, publish=False)
    wall = time.perf_counter() - t
    print(f"  in process (no Zenoh):    {ticks * dt / wall:6.2f} sim-s per wall-s ({wall / ticks * 1e6:.0f} us per tick)")
    from pdlor.robot_loop import TICK_SECTIONS

    acc = [0.0] * len(TICK_SECTIONS)  # a second pass, so the sums do not weigh on the timing above
    n_sec = max(1, ticks // 4)
    for _ in range(n_sec):
        loop.tick(feed_watchdog=True, publish=False)
        for i, v in enumerate(loop.tick_sections_s):
            acc[i] += v
    print("    tick sections, mean of another " + str(n_sec) + " ticks (us): "
          + ", ".join(f"{name} {v / n_sec * 1e6:.0f}" for name, v in zip(TICK_SECTIONS, acc, strict=True))
          + " (advance: the physics steps and the simulated UR's servo)")
    t = time.perf_counter()
    if hw.world is not None:
        for _ in range(ticks):
            hw.advance()
        wall = time.perf_counter() - t
        print(f"  physics alone (2 x 1 ms steps per tick): {ticks * dt / wall:6.2f} sim-s per wall-s")
    loop.shutdown()
    hw.close()


if __name__ == "__main__":
    main()
