"""The floor under every cross-process figure: a bare Zenoh ping-pong between two Python
processes on loopback (96-byte payload, express, REAL_TIME priority, no pdlor code on the
path), the measurement the issues quote as 74 us p50 / 133 us p99 "on this kind of machine".

    .venv/bin/python bench/bench_zenoh_pingpong.py [--n 3000]

Run it next to bench_roundtrip.py / bench_ati_can.py: a host whose bare ping-pong is several
times the reference makes their targets unreachable whatever pdlor does. Prints p50/p99 of the
round trip with a blocking wait (queue, as pdlor's clients and the CAN driver wait) and with a
spinning wait (the waiter's CPU never halts), each with the CPUs' idle as the system has it and
again while this process holds a PM QoS request of 0 us (idle CPUs poll: the daemon's default
``cpu_wake_latency_us``, see pdlor.thread_sched; skipped without write access to
/dev/cpu_dma_latency).
"""

from __future__ import annotations

import argparse
import os
import queue
import socket
import subprocess
import sys
import time

import numpy as np
import zenoh

from pdlor.thread_sched import CpuWakeLatency
from pdlor.transport import zenoh_config

RT = dict(express=True, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME)


def pong(endpoint: str, seconds: float) -> None:
    with zenoh.open(zenoh_config(listen=[endpoint])) as s:
        pub = s.declare_publisher("bench/pp/pong", **RT)
        s.declare_subscriber("bench/pp/ping", lambda smp: pub.put(smp.payload))
        print("ready", flush=True)
        time.sleep(seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--pong", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.pong:
        pong(a.pong, 120.0)
        return
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
    proc = subprocess.Popen([sys.executable, __file__, "--pong", ep], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        with zenoh.open(zenoh_config(connect=[ep])) as s:
            s.declare_subscriber("bench/pp/pong", lambda smp: q.put(smp.payload.to_bytes()))
            pub = s.declare_publisher("bench/pp/ping", **RT)
            payload = bytes(96)
            deadline = time.monotonic() + 10.0
            while True:  # until the routes are up
                pub.put(payload)
                try:
                    q.get(timeout=0.1)
                    break
                except queue.Empty:
                    assert time.monotonic() < deadline, "no pong"
            print(f"bare Zenoh ping-pong, 2 Python processes, 96 B, {a.n} round trips, {os.cpu_count()} CPUs")
            for idle in ("system idle", "idle CPUs poll"):
                wake = None
                if idle == "idle CPUs poll":
                    wake = CpuWakeLatency(0)
                    if not wake.held:
                        print(f"  ({idle}: skipped, {wake.error})")
                        continue
                try:
                    run_modes(pub, q, payload, a.n, idle)
                finally:
                    if wake is not None:
                        wake.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def run_modes(pub: zenoh.Publisher, q: queue.SimpleQueue[bytes], payload: bytes, n: int, idle: str) -> None:
    """Blocking, then spinning wait: ``n`` round trips each after 200 of warm-up."""
    for mode in ("blocking wait", "spinning wait"):
        ts = np.empty(n)
        for i in range(n + 200):
            t = time.perf_counter()
            pub.put(payload)
            if mode == "blocking wait":
                q.get(timeout=1.0)
            else:
                while True:
                    try:
                        q.get_nowait()
                        break
                    except queue.Empty:
                        os.sched_yield()
            if i >= 200:
                ts[i - 200] = time.perf_counter() - t
        us = ts * 1e6
        print(f"  {idle:14s}  {mode:14s} p50 {np.percentile(us, 50):6.0f} us  "
              f"p99 {np.percentile(us, 99):6.0f} us  max {us.max():7.0f} us")


if __name__ == "__main__":
    main()
