"""RTDE benchmark: what SDU's ur_rtde sees from the simulated UR10 controller.

Starts ``pdlor sim ur10`` as its own process on a random loopback address, then measures with
the unmodified ur_rtde client:

1. RTDEReceiveInterface at 500 Hz (default 58-field recipe): packages per second (distinct
   controller timestamps) and the inter-arrival time of new packages as seen by polling the
   receive interface every ~0.25 ms (p50, p99, max). Targets: >= 495 pkg/s, p99 <= 3 ms.
2. servoJ at 500 Hz (t = 2 ms, lookahead 0.1 s, gain 300) through RTDEControlInterface: a
   0.05 rad ramp on every joint over 1 s, then the target held; the tracking error
   max|actual_q - target| over the last 0.5 s of the hold (target: within 1 mrad), and the lag
   error while the ramp runs (informational).

Usage: ``.venv/bin/python bench/bench_rtde.py [--seconds 5] [--rt-priority 0]``. Prints one
block of figures.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np


def start_sim(rt_priority: int = 0) -> tuple[subprocess.Popen, str]:
    for _ in range(10):
        host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(2, 254)}"
        p = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "sim", "ur10", "--host", host,
                              "--rt-priority", str(rt_priority)],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert p.stdout is not None
        if p.stdout.readline().startswith("pdlor sim ur10: URControl"):
            return p, host
        p.wait(5)
    raise RuntimeError("could not start pdlor sim ur10")


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def bench_receive(host: str, seconds: float) -> None:
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(host)
    time.sleep(0.5)
    arrivals = []
    stamps = []
    last = r.getTimestamp()
    t_end = time.perf_counter() + seconds
    while True:
        now = time.perf_counter()
        if now >= t_end:
            break
        ts = r.getTimestamp()
        time.sleep(0.0002)  # poll every ~0.25 ms without taking a whole core from the simulator
        if ts != last:
            arrivals.append(now)
            stamps.append(ts)
            last = ts
    r.disconnect()
    a = np.diff(np.array(arrivals)) * 1e3
    s = np.diff(np.array(stamps)) * 1e3
    print(f"receive: {len(stamps) / seconds:.1f} pkg/s over {seconds:.1f} s "
          f"(distinct timestamps; target >= 495)")
    print(f"receive: inter-arrival p50 {pct(a, 50):.3f} ms, p99 {pct(a, 99):.3f} ms, "
          f"max {a.max() if len(a) else float('nan'):.3f} ms (target p99 <= 3 ms)")
    print(f"receive: controller timestamp step p50 {pct(s, 50):.3f} ms, p99 {pct(s, 99):.3f} ms, "
          f"steps > 2.5 ms: {int(np.sum(s > 2.5))}")


def bench_servo(host: str) -> None:
    import rtde_control
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(host)
    c = rtde_control.RTDEControlInterface(host)
    q0 = np.array([-2.9586, -1.8456, 2.1917, -1.9169, -1.5708, -1.3878])
    c.moveJ(q0.tolist(), 1.0, 2.0)
    ramp_s, hold_s, hz = 1.0, 1.5, 500.0
    n_ramp, n_hold = int(ramp_s * hz), int(hold_s * hz)
    lag, hold_err = [], []
    for i in range(n_ramp + n_hold):
        t0 = c.initPeriod()
        s = min(1.0, i / n_ramp)
        target = q0 + 0.05 * s
        c.servoJ(target.tolist(), 0.0, 0.0, 1.0 / hz, 0.1, 300.0)
        err = float(np.max(np.abs(np.array(r.getActualQ()) - target)))
        if i < n_ramp:
            lag.append(err)
        elif i >= n_ramp + n_hold - int(0.5 * hz):
            hold_err.append(err)
        c.waitPeriod(t0)
    c.servoStop(10.0)
    c.stopScript()
    c.disconnect()
    r.disconnect()
    print(f"servoJ 500 Hz: tracking error after settling (last 0.5 s of a {hold_s} s hold) "
          f"max {max(hold_err) * 1e3:.4f} mrad (target <= 1 mrad)")
    print(f"servoJ 500 Hz: lag error during a 0.05 rad/s ramp p50 {np.median(lag) * 1e3:.2f} mrad, "
          f"max {max(lag) * 1e3:.2f} mrad (lookahead 0.1 s, gain 300)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="receive measurement duration")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority for the simulator's cycle thread (0: normal scheduling)")
    a = ap.parse_args(argv)
    p, host = start_sim(a.rt_priority)
    try:
        print(f"pdlor sim ur10 on {host} (own process, rt priority {a.rt_priority}), ur_rtde client "
              f"in this process, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
        bench_receive(host, a.seconds)
        bench_servo(host)
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
