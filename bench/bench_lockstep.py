"""Lockstep speed: simulated seconds per wall second, rendering off.

* through the daemon: a client sends step requests of ``n`` ticks (1, 10, 50, 500) and waits
  for each reply (state published once per step);
* in process: the same control loop (ControlPipeline + SimWorld) without Zenoh, for reference.

    .venv/bin/python bench/bench_lockstep.py [--seconds 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _daemon import Daemon

from pdlor import messages as m
from pdlor.client import RobotClient


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=4.0, help="simulated seconds per measurement")
    p.add_argument("--hardware", default="sim", choices=["sim", "fake"])
    a = p.parse_args()
    dt = 0.002
    print(f"lockstep speed, {a.hardware} hardware, 500 Hz control, no rendering")
    with Daemon("--hardware", a.hardware, "--clock", "lockstep", "--no-camera") as d, \
            RobotClient.connect(d.robot_id, [d.endpoint]) as c:
        r = c.step(1)
        q0 = r.arm.q_rad.copy()
        for n in (1, 10, 50, 500):
            ticks = int(a.seconds / dt) if n > 1 else int(min(a.seconds, 1.0) / dt)
            c.step(1, m.MoveJoint(q0 + np.array([0.3, 0, 0, 0, 0, 0])))
            t = time.perf_counter()
            done = 0
            while done < ticks:
                c.step(n)
                done += n
            wall = time.perf_counter() - t
            print(f"  daemon, {n:3d} ticks/step: {done * dt / wall:6.2f} sim-s per wall-s "
                  f"({wall / done * 1e6:.0f} us per tick)")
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
    loop.submit("cmd/move_joint", m.MoveJoint(loop._last_state.q_rad + np.array([0.3, 0, 0, 0, 0, 0])))
    ticks = int(a.seconds / dt)
    t = time.perf_counter()
    for _ in range(ticks):
        loop.tick(feed_watchdog=True, publish=False)
    wall = time.perf_counter() - t
    print(f"  in process (no Zenoh):    {ticks * dt / wall:6.2f} sim-s per wall-s ({wall / ticks * 1e6:.0f} us per tick)")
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
