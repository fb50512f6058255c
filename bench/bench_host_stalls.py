"""How often this machine takes a CPU away from a running thread, and for how long: the
stalls that decide a 500 Hz loop's missed deadlines before any pdlor code runs.

One thread, pinned to each CPU in turn, spins reading the clock (and its own ``schedstat``,
see :mod:`pdlor.thread_sched`) for ``--duration-s``. Every gap of at least ``--min-gap-us``
between two consecutive readings is a stall. A stall is the guest kernel's doing when the
thread's run-queue wait grew by at least half the gap (another task of this machine ran);
otherwise the kernel counted the thread as running while it was not: the hypervisor
descheduled the virtual CPU (or firmware took it).

A loop with work ``W`` per period ``T`` misses a deadline for roughly every stall longer than
``T - W`` that lands in a window of ``2 W`` around the tick (see README, Benchmarks), so the
stalls per minute longer than 1.5 ms and 2 ms here bound the daemon's misses from below.

    .venv/bin/python bench/bench_host_stalls.py [--duration-s 20] [--min-gap-us 200]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pdlor.thread_sched import ThreadSchedClock

BINS_MS = (0.5, 1.0, 1.5, 2.0, 3.0, 5.0)


def spin(duration_s: float, min_gap_s: float) -> tuple[list[tuple[float, float]], float, float]:
    """Gaps (length s, run-queue wait over the gap s), total run-queue wait, total on-CPU time."""
    sc = ThreadSchedClock()
    clock = time.perf_counter
    read = sc.read
    gaps: list[tuple[float, float]] = []
    cpu0, rq0 = read()
    rq_prev = rq0
    t_prev = clock()
    t_end = t_prev + duration_s
    while t_prev < t_end:
        _, rq = read()
        t = clock()
        if t - t_prev >= min_gap_s:
            gaps.append((t - t_prev, rq - rq_prev))
        t_prev, rq_prev = t, rq
    cpu1, rq1 = read()
    sc.close()
    return gaps, rq1 - rq0, cpu1 - cpu0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=20.0, help="spin time per CPU")
    ap.add_argument("--min-gap-us", type=float, default=200.0)
    a = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    print(f"CPU stalls seen by a spinning thread, {a.duration_s:g} s per CPU, gaps >= {a.min_gap_us:g} us")
    probe = ThreadSchedClock()
    if not probe.available:
        print("  (no schedstat on this kernel: stalls are not split into guest scheduler / below the kernel)")
    probe.close()
    minutes = a.duration_s / 60.0
    before = os.sched_getaffinity(0) if cpus[0] is not None else None
    try:
        for cpu in cpus:
            if cpu is not None:
                os.sched_setaffinity(0, {cpu})
            gaps, rq_total, on_cpu = spin(a.duration_s, a.min_gap_us * 1e-6)
            g = np.asarray([x for x, _ in gaps]) if gaps else np.zeros(0)
            guest = np.asarray([w >= 0.5 * x for x, w in gaps], dtype=bool) if gaps else np.zeros(0, bool)
            per_min = "  ".join(f">={b:g} ms {np.count_nonzero(g >= b * 1e-3) / minutes:5.1f}" for b in BINS_MS)
            print(f"  cpu {cpu}: stalls per minute {per_min}")
            lost = g.sum()
            host = g[~guest].sum() if len(g) else 0.0
            print(f"         {len(g)} stalls, longest {g.max() * 1e3 if len(g) else 0:.2f} ms, {lost * 1e3:.1f} ms lost "
                  f"({lost / a.duration_s * 100:.2f} %); the kernel's run queue explains {np.count_nonzero(guest)} "
                  f"of them (run-queue wait {rq_total * 1e3:.1f} ms in all); {host * 1e3:.1f} ms lost below the kernel; "
                  f"on a CPU per the kernel {on_cpu:.2f} s")
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)


if __name__ == "__main__":
    main()
