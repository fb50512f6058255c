"""The hardware-in-the-loop path at 500 Hz: ``pdlor daemon --hardware hil --hil-spawn`` (the
real drivers: ur_rtde over RTDE, the ATI CAN driver over ``pdlor_zenoh``) against ``pdlor sim
robot`` in a child process; a client streams servo_joint at 50 Hz and counts states for the
duration. Camera off unless ``--camera`` (the CPU renderer competes for the cores).

    .venv/bin/python bench/bench_hil.py [--duration-s 20] [--spin-s 0.002] [--camera]

Prints the daemon loop's period and work (info reply ``loop``), ticks/s and missed deadlines
per minute, states received per second, and F/T polls per second with timeouts
(``hardware_counters``); target: the 500 Hz loop and 500 F/T polls/s.
"""

from __future__ import annotations

import argparse
import math
import random
import time

import numpy as np
from _daemon import Daemon, free_port

from pdlor.client import RobotClient


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--spin-s", type=float, default=0.0002, help="daemon [daemon] spin_s")
    p.add_argument("--camera", action="store_true", help="camera on (320x240 at 15 Hz)")
    p.add_argument("--ft-busy-poll-s", type=float, default=0.0, help="[hardware.ft] bus_options busy_poll_s")
    a = p.parse_args()
    host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(2, 254)}"
    n = int(a.duration_s * 500 * 1.2) + 1000
    cfg = (f"[daemon]\nstats_window = {n}\nspin_s = {a.spin_s}\ncamera_rate_hz = 15.0\n"
           "[sim]\ncamera_width_px = 320\ncamera_height_px = 240\n"
           f"[hardware.ft]\nbus_options = {{busy_poll_s = {a.ft_busy_poll_s}}}\n")
    args = ["--hardware", "hil", "--hil-spawn", "--ur-host", host, "--hil-endpoint", f"tcp/127.0.0.1:{free_port()}"]
    if not a.camera:
        args.append("--no-camera")
    with Daemon(*args, config_text=cfg) as d, RobotClient.connect(d.robot_id, [d.endpoint], timeout_s=30.0) as c:
        q0 = c.wait_state(timeout_s=30.0).q_rad
        time.sleep(1.0)
        base = c.info()
        n_states = [0]
        c.subscribe_state(lambda _s: n_states.__setitem__(0, n_states[0] + 1))
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < a.duration_s:
            c.servo_joint(q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.02 * math.sin(2 * math.pi * 0.25 * t)]))
            time.sleep(0.02)
        got = n_states[0]
        info = c.info()
    L = info["loop"]
    ticks = info["counters"]["ticks"] - base["counters"]["ticks"]
    missed = info["counters"]["missed_deadlines"] - base["counters"]["missed_deadlines"]
    hc, hc0 = info.get("hardware_counters", {}), base.get("hardware_counters", {})
    polls = hc.get("ft_polls", 0) - hc0.get("ft_polls", 0)
    tmo = hc.get("ft_poll_timeouts", 0) - hc0.get("ft_poll_timeouts", 0)
    print(f"pdlor daemon --hardware hil (ur_rtde + ATI CAN over pdlor_zenoh) vs pdlor sim robot, 500 Hz, "
          f"spin_s {a.spin_s}, F/T busy poll {a.ft_busy_poll_s} s, camera {'on' if a.camera else 'off'}, {a.duration_s:g} s")
    print(f"  ticks {ticks / a.duration_s:.1f}/s, missed deadlines {missed / (a.duration_s / 60):.0f} per minute")
    print(f"  period p50 {L['period_p50_us']:.0f} us  p99 {L['period_p99_us']:.0f} us  max {L['period_max_us']:.0f} us")
    print(f"  work   p50 {L['work_p50_us']:.0f} us  p99 {L['work_p99_us']:.0f} us")
    print(f"  states received {got / a.duration_s:.1f}/s; F/T polls {polls / a.duration_s:.1f}/s, "
          f"{tmo} timed out; device faults {info['counters']['device_faults']}, "
          f"safety {info['safety']['reason'] or 'ok'}")


if __name__ == "__main__":
    main()
