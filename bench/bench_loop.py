"""Control-loop period of ``pdlor daemon`` at 500 Hz (realtime, simulated hardware) with the
controller running: a client puts the daemon in ADMITTANCE mode and streams stiffness actions
and pose offsets at 50 Hz (IK + ruckig every tick), camera off unless ``--camera``.

Prints the tick period (start to start) p50/p99/max, the loop's work per tick p50/p99, and
missed deadlines (a tick that ended after the next deadline) per minute, from the daemon's own
statistics (info reply), where the missed ticks' time went, and the loop thread's account from
the kernel's scheduler (on-CPU time, run-queue wait): a miss that the run queue does not
explain lost its CPU below the kernel.

    .venv/bin/python bench/bench_loop.py               # 15 s
    .venv/bin/python bench/bench_loop.py --duration-s 60
    .venv/bin/python bench/bench_loop.py --spin-s 0.002 --info-hz 10   # + a dashboard polling info
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import threading
import time
from collections.abc import Iterator

import numpy as np
from _daemon import Daemon, wake_text

from pdlor.client import RobotClient


@contextlib.contextmanager
def _client_on(cpus: list[int] | None) -> Iterator[None]:
    """Run this process's threads made from here on (the client's Zenoh session) on ``cpus``:
    after the daemon started, so that it keeps every CPU to choose its loop's from."""
    if cpus:
        os.sched_setaffinity(0, set(cpus))
    yield


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--duration-s", type=float, default=15.0)
    p.add_argument("--rate-hz", type=float, default=500.0)
    p.add_argument("--camera", action="store_true", help="render camera frames (camera node process)")
    p.add_argument("--mode", choices=["admittance", "position"], default="admittance")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="daemon --rt-priority (SCHED_FIFO for its loop thread; needs root)")
    p.add_argument("--spin-s", type=float, default=0.0002, help="daemon [daemon] spin_s: busy-wait before each deadline")
    p.add_argument("--info-hz", type=float, default=0.0,
                   help="a second client queries info at this rate (a monitoring tool); 0: no second client")
    p.add_argument("--cpu-wake-latency-us", type=int, default=None,
                   help="daemon cpu_wake_latency_us (default: the daemon's, 0: idle CPUs poll; -1: leave alone)")
    p.add_argument("--loop-cpu", type=int, default=None,
                   help="daemon loop_cpu: its loop on this CPU alone, its other threads on the others")
    p.add_argument("--client-cpus", type=int, nargs="+", default=None, metavar="CPU",
                   help="run this process (the streaming client) on these CPUs (e.g. off the loop's)")
    a = p.parse_args()
    n = int(a.duration_s * a.rate_hz * 1.2) + 1000
    cfg = f"[daemon]\nstats_window = {n}\nspin_s = {a.spin_s}\n" + ("[sim]\ncamera_width_px = 320\ncamera_height_px = 240\n" if a.camera else "")
    args = ["--hardware", "sim", "--clock", "realtime", "--rate-hz", str(a.rate_hz),
            "--rt-priority", str(a.rt_priority)]
    if not a.camera:
        args.append("--no-camera")
    if a.cpu_wake_latency_us is not None:
        args += ["--cpu-wake-latency-us", str(a.cpu_wake_latency_us)]
    if a.loop_cpu is not None:
        args += ["--loop-cpu", str(a.loop_cpu)]
    with Daemon(*args, config_text=cfg) as d, _client_on(a.client_cpus), \
            RobotClient.connect(d.robot_id, [d.endpoint]) as c:
        c.wait_state()
        if a.mode == "admittance":
            c.select_controller("admittance")
        time.sleep(0.5)
        stop = threading.Event()
        infos = [0]

        def monitor() -> None:  # a second client, polling info as a dashboard would
            with RobotClient.connect(d.robot_id, [d.endpoint]) as c2:
                while not stop.wait(1.0 / a.info_hz):
                    c2.info()
                    infos[0] += 1

        mon = threading.Thread(target=monitor, daemon=True)
        if a.info_hz > 0:
            mon.start()
            time.sleep(1.0)
        base = c.info()
        n_info0 = infos[0]
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < a.duration_s:
            t = time.monotonic() - t0
            if a.mode == "admittance":
                c.set_stiffness(np.full(6, 0.5))
                c.set_pose_offset([0.01 * math.sin(2 * math.pi * 0.5 * t), 0, 0, 0, 0, 0])
            else:
                st = c.state()
                c.servo_joint(st.q_rad + np.array([0.001 * math.sin(t), 0, 0, 0, 0, 0]))
            k += 1
            time.sleep(0.02)
        info = c.info()
        n_info = infos[0] - n_info0
        stop.set()
        if mon.is_alive():
            mon.join(timeout=10.0)
    L = info["loop"]
    ticks = info["counters"]["ticks"] - base["counters"]["ticks"]
    missed = info["counters"]["missed_deadlines"] - base["counters"]["missed_deadlines"]
    minutes = a.duration_s / 60.0
    print(f"pdlor daemon control loop, {a.rate_hz:g} Hz, sim hardware, {a.mode} controller "
          f"(client commands at 50 Hz), camera {'on (node process)' if a.camera else 'off'}, {a.duration_s:g} s"
          + (f", a second client answered {n_info} info queries" if a.info_hz > 0 else ""))
    print(f"  {wake_text(info)}")
    lc = info.get("loop_cpu") or {}
    if lc.get("requested", -1) >= 0:
        print(f"  loop thread on CPU {lc.get('loop_thread')}, the daemon's other threads on {lc.get('others')}, "
              f"this client on {sorted(os.sched_getaffinity(0))}")
    print(f"  ticks {ticks} ({ticks / a.duration_s:.1f}/s), samples in stats {L['samples']}")
    print(f"  period p50 {L['period_p50_us']:.0f} us  p99 {L['period_p99_us']:.0f} us  max {L['period_max_us']:.0f} us")
    print(f"  work   p50 {L['work_p50_us']:.0f} us  p99 {L['work_p99_us']:.0f} us  (budget {1e6 / a.rate_hz:.0f} us)")
    print(f"  missed deadlines {missed} = {missed / minutes:.0f} per minute")
    mt = info.get("missed_ticks") or {}
    if mt.get("logged"):
        typ = ", ".join(f"{k} {v:.0f}" for k, v in mt["typical_us"].items())
        print(f"  where the missed ticks' time went (last {mt['logged']} logged): largest excess over the "
              f"typical {mt['largest_excess']}, median excess {mt['largest_excess_p50_us']:.0f} us; "
              f"typical sections (us): {typ}")
    lt0, lt1 = base.get("loop_thread") or {}, info.get("loop_thread") or {}
    if lt0.get("run_queue_wait_s") is not None and lt1.get("run_queue_wait_s") is not None:
        print(f"  loop thread, as the kernel's scheduler saw it: on a CPU {lt1['on_cpu_s'] - lt0['on_cpu_s']:.2f} s "
              f"of {a.duration_s:g} s, waited {(lt1['run_queue_wait_s'] - lt0['run_queue_wait_s']) * 1e3:.1f} ms "
              f"on the run queue, {lt1['involuntary_switches'] - lt0['involuntary_switches']} involuntary switches")
        if mt.get("scheduler_reported"):
            print(f"  the run queue explains {mt['run_queue_explains']} of {mt['scheduler_reported']} logged misses "
                  f"(median run-queue wait in a missed tick's window {mt['run_queue_wait_p50_us']:.0f} us); "
                  "the rest lost the CPU below the kernel (the hypervisor)")
    print(f"  safety: {info['safety']['latched'] and info['safety']['reason'] or 'ok'}; "
          f"rejected commands {info['counters']['commands_rejected']}")


if __name__ == "__main__":
    main()
