"""What this machine allows a Python 500 Hz loop at all: the daemon's pacing (absolute
deadlines, sleep until ``spin_s`` before each, then spin) around a busy-wait of a fixed work
time instead of a control tick. No Zenoh, no physics: the figures are the floor under the
daemon's ``bench_loop.py`` figures (host preemption, timer slack, a halted CPU waking late).

    .venv/bin/python bench/bench_timer_floor.py                       # 20 s per setting
    .venv/bin/python bench/bench_timer_floor.py --work-us 0 500 1000 --spin-s 0.0002 0.002

Prints, per (work, spin) setting: period p50/p99/max and missed deadlines per minute (a tick
that ended after the next deadline, as the daemon counts them). Like the daemon by default, it
holds a PM QoS request that idle CPUs wake within ``--cpu-wake-latency-us`` (0: they poll;
-1: the system's setting; see pdlor.thread_sched).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pdlor.thread_sched import CpuWakeLatency


def run(work_s: float, spin_s: float, duration_s: float, period_s: float) -> tuple[np.ndarray, int]:
    clock = time.perf_counter
    yield_cpu = getattr(os, "sched_yield", None) or (lambda: None)
    deadline = clock()
    last = deadline
    periods: list[float] = []
    missed = 0
    t_end = clock() + duration_s
    while clock() < t_end:
        start = clock()
        e = start + work_s
        while clock() < e:
            pass
        end = clock()
        periods.append(start - last)
        last = start
        deadline += period_s
        if end > deadline:
            missed += 1
            if end > deadline + period_s:
                deadline = end
                continue
        remaining = deadline - clock() - spin_s
        if remaining > 0:
            time.sleep(remaining)
        while clock() < deadline:
            yield_cpu()
    return np.asarray(periods[1:]) * 1e6, missed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--work-us", type=float, nargs="+", default=[0.0, 500.0, 1000.0])
    ap.add_argument("--spin-s", type=float, nargs="+", default=[0.0002, 0.002])
    ap.add_argument("--cpu-wake-latency-us", type=int, default=0,
                    help="hold this PM QoS wake latency while running (default 0, as the daemon; -1: leave alone)")
    a = ap.parse_args()
    period = 1.0 / a.rate_hz
    wake = CpuWakeLatency(a.cpu_wake_latency_us) if a.cpu_wake_latency_us >= 0 else None
    idle = ("CPU idle as the system has it" + (f" ({wake.error})" if wake is not None else "")
            if wake is None or not wake.held else f"idle CPUs held at {wake.requested_us} us wake latency")
    print(f"Python {a.rate_hz:g} Hz pacing floor, {a.duration_s:g} s per setting, {os.cpu_count()} CPUs, {idle}")
    for spin in a.spin_s:
        for w in a.work_us:
            p, missed = run(w * 1e-6, spin, a.duration_s, period)
            print(f"  work {w:6.0f} us  spin_s {spin:.4f}:  period p50 {np.percentile(p, 50):5.0f} us  "
                  f"p99 {np.percentile(p, 99):5.0f} us  max {p.max():6.0f} us  missed {missed / a.duration_s * 60:5.0f}/min")


if __name__ == "__main__":
    main()
