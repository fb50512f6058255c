"""``pdlor demo``: the whole stack in a few seconds.

Starts ``pdlor daemon`` (simulated hardware, realtime, camera off) in a subprocess on a free
loopback port, connects a :class:`~pdlor.client.RobotClient`, moves tool0 0.30 m above the
tool rack (the rack pose comes from the daemon's info reply, i.e. from the simulated world's
configuration), prints the arm state (joints, TCP pose, wrench), then stops the daemon with
SIGTERM and checks that it exited cleanly.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from pdlor.client_cli import format_state
from pdlor.errors import PdlorError
from pdlor.geometry import Pose


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def above_rack_pose(rack_T_base: np.ndarray, height_m: float) -> Pose:
    """tool0 ``height_m`` above the rack's top-face centre, its z axis pointing down."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # rotation of pi about base x: tool z = -base z
    T[:3, 3] = np.asarray(rack_T_base)[:3, 3] + np.array([0.0, 0.0, height_m])
    return Pose.from_matrix(T, "base", "tool0")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pdlor demo", description=__doc__.splitlines()[0])
    p.add_argument("--height-m", type=float, default=0.30, help="tool0 height above the rack top (m)")
    p.add_argument("--robot-id", default="demo")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)

    from pdlor.client import RobotClient

    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "pdlor.cli", "daemon", "--robot-id", args.robot_id, "--listen", ep,
           "--hardware", "sim", "--clock", "realtime", "--no-camera", "--log-level", "warning"]
    print(f"[demo] starting: {' '.join(cmd[2:])}", flush=True)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    rc = 1
    try:
        line = proc.stdout.readline().strip() if proc.stdout else ""
        if "ready" not in line:
            print(f"[demo] daemon did not start: {line!r}", file=sys.stderr)
            return 1
        print(f"[demo] {line} ({time.monotonic() - t0:.1f} s)")
        with RobotClient.connect(args.robot_id, [ep], timeout_s=5.0) as robot:
            info = robot.info()
            print(f"[demo] connected: {info['robot_model']} '{info['robot_id']}', schema v{info['schema_version']}, "
                  f"{info['hardware']} {info['clock']} {info['rate_hz']:g} Hz, controller {info['controller']}")
            st = robot.wait_state()
            print("[demo] start state:\n" + format_state(st, robot.wrench()))
            rack = np.asarray(info["hardware_info"]["rack_T_base"])
            target = above_rack_pose(rack, args.height_m)
            print(f"[demo] rack top at {np.round(rack[:3, 3], 3).tolist()} m (base); moving tool0 to "
                  f"{np.round(target.position_m, 3).tolist()} m, pointing down ...")
            t1 = time.monotonic()
            robot.move_pose(target, wait=True, timeout_s=30.0, tol_m=1e-3)
            st = robot.wait_state(newer_than_tick=robot.state().tick)
            err_mm = 1e3 * float(np.linalg.norm(st.tcp_pose_b[:3] - target.position_m))
            print(f"[demo] arrived in {time.monotonic() - t1:.2f} s, position error {err_mm:.2f} mm:")
            print(format_state(st, robot.wrench()))
        rc = 0
    except PdlorError as e:
        print(f"[demo] failed: {type(e).__name__}: {e}", file=sys.stderr)
        rc = 1
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                drc = proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                drc = proc.wait()
            print(f"[demo] daemon stopped (exit {drc}); total {time.monotonic() - t0:.1f} s")
            if drc != 0:
                rc = rc or 1
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
