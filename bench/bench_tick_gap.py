"""What an idle gap between ticks does to the tick's own cost, in one process, no Zenoh.

The daemon's loop (ControlLoop on the sim world, ADMITTANCE, a stiffness action and a moving
pose offset every 10 ticks as ``bench_loop.py``'s client sends them, messages encoded but not
sent) runs either back to back, or with the realtime schedule's idle time between ticks: a
busy-wait of ``--gap-s`` (default 1.3 ms, what is left of a 2 ms period after a ~0.7 ms
tick). The two settings alternate, ``--rounds`` times each. Prints the tick and its phases
(drain, pipeline, physics, reads, publish) p50/p99 per setting.

On the development VM the same code costs ~15 % more after an idle gap (the pipeline ~20 %):
part of the gap between this tick and the realtime daemon's (``bench_loop.py`` work) is the
schedule's; the rest comes with the real Zenoh puts and the client and Zenoh's threads busy
on the other core.

    .venv/bin/python bench/bench_tick_gap.py [--ticks 3000] [--gap-s 0.0013] [--rounds 2]
"""

from __future__ import annotations

import argparse
import collections
import gc
import math
import time
from collections.abc import Callable

import numpy as np

from pdlor import messages as m
from pdlor.robot_loop import ControlLoop, ListSink, LoopConfig, build_hardware


class EncodeSink(ListSink):
    """Encodes every message as the Zenoh sink does, keeps nothing."""

    def arm_state(self, msg: m.ArmStateMsg) -> None:
        msg.encode()

    def wrench(self, msg: m.WrenchMsg) -> None:
        msg.encode()

    def safety(self, msg: m.SafetyStatusMsg) -> None:
        msg.encode()

    def ack(self, msg: m.CommandAck) -> None:
        msg.encode()


def _timed(times: dict[str, list[float]], label: str, f: Callable) -> Callable:
    pc = time.perf_counter

    def g(*a: object, **k: object) -> object:
        t = pc()
        r = f(*a, **k)
        times.setdefault(label, []).append(pc() - t)
        return r

    return g


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--gap-s", type=float, default=0.0013)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    hw = build_hardware("sim", 500.0, True)
    loop = ControlLoop(hw, EncodeSink(), LoopConfig(lockstep=True))
    loop.start()
    loop.submit("cmd/controller", m.SelectController(m.ControllerMode.ADMITTANCE))
    runs: dict[float, dict[str, list[float]]] = {0.0: collections.defaultdict(list),
                                                 a.gap_s: collections.defaultdict(list)}
    current: dict[str, list[float]] = {}
    for name, label in (("_drain", "drain"), ("_read_devices", "reads"), ("_publish_tick", "publish")):
        setattr(loop, name, _timed(current, label, getattr(loop, name)))
    loop.pipe.tick = _timed(current, "pipeline", loop.pipe.tick)  # type: ignore[method-assign]
    hw.advance = _timed(current, "physics", hw.advance)  # type: ignore[misc]
    gc.collect()
    gc.freeze()
    pc = time.perf_counter
    k = 0
    for _ in range(a.rounds):
        for gap, times in runs.items():
            current.clear()
            for _ in range(a.ticks):
                if k % 10 == 0:
                    loop.submit("cmd/stiffness", m.Stiffness(np.full(6, 0.5)))
                    loop.submit("cmd/pose_offset", m.PoseOffset(
                        np.array([0.01 * math.sin(math.pi * k * 0.002), 0, 0, 0, 0, 0])))
                t = pc()
                loop.tick(feed_watchdog=True, publish=True)
                current.setdefault("tick", []).append(pc() - t)
                k += 1
                if gap > 0.0:
                    end = pc() + gap
                    while pc() < end:
                        pass
            for label, v in current.items():
                times[label].extend(v[100:])  # the first ticks of a round warm up
    loop.shutdown()
    hw.close()
    print(f"pdlor tick in one process, sim world, ADMITTANCE, {a.rounds} x {a.ticks} ticks per setting")
    for gap, times in runs.items():
        print(f"  {'back to back' if gap == 0.0 else f'idle gap {gap * 1e3:.1f} ms'}:")
        for label in ("tick", "pipeline", "physics", "reads", "publish", "drain"):
            us = np.asarray(times[label]) * 1e6
            print(f"    {label:<9} p50 {np.percentile(us, 50):6.0f} us   p99 {np.percentile(us, 99):6.0f} us")


if __name__ == "__main__":
    main()
