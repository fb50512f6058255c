"""ATI F/T over CAN: poll round trip and sustained 1 kHz polling, driver vs simulated board.

Two set-ups: both in one process on python-can's ``virtual`` bus, and across processes over
the ``pdlor_zenoh`` interface (``pdlor sim ati`` in a subprocess, TCP loopback). One poll =
Read SG request -> both answer frames -> status check -> matrix conversion (``driver.read()``).
No CAN wire time is modelled (a real 1 Mbit/s bus adds >= 0.25 ms per poll).

    .venv/bin/python bench/bench_ati_can.py [--polls 5000] [--paced-s 5]

Prints p50/p99/max of back-to-back polls and, paced at 1 kHz (yielding spin to each deadline,
no catch-up), the achieved polls/s and the share of polls that overran their 1 ms slot.
Targets: p99 <= 1 ms across processes, >= 950 polls/s.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
import uuid

import can
import numpy as np

from pdlor.drivers.ati_can import AtiCanConfig, AtiCanForceTorque
from pdlor.sim_hardware.ati_sim import SimAtiNetCanOem


def back_to_back(d: AtiCanForceTorque, n: int) -> np.ndarray:
    """Per-poll times (us) of ``n`` polls; a timed-out poll counts with its full time."""
    for _ in range(200):
        d.read()
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        try:
            d.read()
        except TimeoutError:
            pass  # counted in d.timeouts, reported
        out[i] = time.perf_counter() - t
    return out * 1e6


def paced(d: AtiCanForceTorque, seconds: float, rate_hz: float = 1000.0) -> tuple[float, float, int]:
    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    overruns = timeouts = 0
    t0 = time.perf_counter()
    nxt = t0
    done = 0
    for _ in range(n):
        nxt += period
        try:
            d.read()
            done += 1
        except TimeoutError:
            timeouts += 1
        now = time.perf_counter()
        if now > nxt:
            overruns += 1
            nxt = now  # no catch-up
            continue
        while time.perf_counter() < nxt:  # spin (yielding): sleep() overshoots ~0.1-1 ms here
            time.sleep(0)
    elapsed = time.perf_counter() - t0
    return done / elapsed, overruns / n, timeouts


def report(name: str, lat_us: np.ndarray, rate: float, overrun: float, timeouts: int) -> None:
    print(f"{name:<28} p50 {np.percentile(lat_us, 50):7.0f} us  p99 {np.percentile(lat_us, 99):7.0f} us  "
          f"max {lat_us.max():7.0f} us | paced 1 kHz: {rate:6.0f} polls/s, {100 * overrun:4.1f} % overran, "
          f"{timeouts} timeouts")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--polls", type=int, default=5000)
    p.add_argument("--paced-s", type=float, default=5.0)
    p.add_argument("--busy-poll-s", type=float, default=0.0,
                   help="pdlor_zenoh bus option busy_poll_s of the driver's bus (0: block at once)")
    a = p.parse_args()

    ch = uuid.uuid4().hex
    sb = can.Bus(interface="virtual", channel=ch, ignore_config=True)
    db = can.Bus(interface="virtual", channel=ch, ignore_config=True)
    with SimAtiNetCanOem(sb):
        d = AtiCanForceTorque(AtiCanConfig(read_timeout_s=0.05), bus=db)
        d.configure()
        lat = back_to_back(d, a.polls)
        t_b2b = d.timeouts
        report("virtual, in-process", lat, *paced(d, a.paced_s))
        print(f"{'':28} back-to-back timeouts (50 ms): {t_b2b}")
        d.shutdown()
    sb.shutdown()
    db.shutdown()

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "sim", "ati", "--channel", ch, "--listen", ep],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert json.loads(proc.stdout.readline())["ready"]
        cfg = AtiCanConfig(interface="pdlor_zenoh", channel=ch, read_timeout_s=0.05,
                           bus_options={"connect": [ep], "wait_for_peer_s": 10.0, "ignore_config": True,
                                        "busy_poll_s": a.busy_poll_s})
        d = AtiCanForceTorque(cfg)
        d.configure()
        lat = back_to_back(d, a.polls)
        t_b2b = d.timeouts
        report("pdlor_zenoh, 2 processes" + (f", busy poll {a.busy_poll_s * 1e6:.0f} us" if a.busy_poll_s else ""),
               lat, *paced(d, a.paced_s))
        print(f"{'':28} back-to-back timeouts (50 ms): {t_b2b}")
        d.shutdown()
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
