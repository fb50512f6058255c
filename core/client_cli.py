"""``pdlor client``: talk to a running daemon from the shell.

    pdlor client info                       # the info reply (JSON)
    pdlor client state [--follow 2]         # one arm state + wrench (or stream for N s)
    pdlor client move --joints q1 .. q6     # joint move (rad), waits for arrival
    pdlor client move --delta-joints dq1 .. dq6
    pdlor client move --pose x y z qx qy qz qw   # tool0 in base (m, quaternion)
    pdlor client stop | reset | estop [REASON]
    pdlor client controller position|admittance|pd_force
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from pdlor import messages as m
from pdlor.errors import PdlorError
from pdlor.transport import DEFAULT_ENDPOINT


def format_state(st: m.ArmStateMsg, w: m.WrenchMsg | None = None) -> str:
    """A readable multi-line rendering of an arm state (and wrench)."""
    from pdlor.drivers.base import RobotMode, SafetyMode

    def f(a: np.ndarray, nd: int = 4) -> str:
        return "[" + ", ".join(f"{x:+.{nd}f}" for x in a) + "]"

    flags = [n for n, b in (("PROTECTIVE_STOP", m.STATUS_PROTECTIVE_STOP), ("EMERGENCY_STOP", m.STATUS_EMERGENCY_STOP),
                            ("DEVICE_FAULT", m.STATUS_DEVICE_FAULT), ("LOCKSTEP", m.STATUS_LOCKSTEP),
                            ("MOVING", m.STATUS_MOVING)) if st.status & b]
    try:
        rmode = RobotMode(st.robot_mode).name
    except ValueError:
        rmode = str(st.robot_mode)
    try:
        smode = SafetyMode(st.safety_mode).name
    except ValueError:
        smode = str(st.safety_mode)
    lines = [
        f"t = {st.stamp_s:.3f} s  tick {st.tick}  robot {rmode}  safety {smode}  "
        f"controller {m.ControllerMode(st.controller_mode).name.lower()}  {' '.join(flags) or '-'}",
        f"q_rad         {f(st.q_rad)}",
        f"q_deg         {f(np.rad2deg(st.q_rad), 2)}",
        f"dq_rad_s      {f(st.dq_rad_s)}",
        f"tcp (tool0 in base) xyz_m {f(st.tcp_pose_b[:3])}  quat_xyzw {f(st.tcp_pose_b[3:])}",
    ]
    if w is not None:
        lines.append(f"wrench_ft     F_n {f(w.wrench_ft[:3], 3)}  T_nm {f(w.wrench_ft[3:], 4)}  ({w.ft_frame})")
        lines.append(f"wrench_ctrl   F_n {f(w.wrench_ctrl[:3], 3)}  T_nm {f(w.wrench_ctrl[3:], 4)}  ({w.ctrl_frame})")
    return "\n".join(lines)


def _finite(text: str) -> float:
    v = float(text)
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not > 0")
    return v


def _seconds(text: str) -> float:
    """A duration in (0, 3600] s: NaN or inf would wait for ever."""
    v = _positive(text)
    if v > 3600.0:
        raise argparse.ArgumentTypeError(f"{text!r} s is over an hour")
    return v


def _seconds_or_zero(text: str) -> float:
    return 0.0 if _finite(text) == 0.0 else _seconds(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pdlor client", description="Talk to a running pdlor daemon.")
    p.add_argument("--robot-id", default=m.DEFAULT_ROBOT_ID)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"daemon endpoint, repeatable (default {DEFAULT_ENDPOINT})")
    p.add_argument("--timeout-s", type=_seconds, default=5.0, help="connect timeout (s)")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("info", help="print the daemon's info reply (JSON)")
    s = sub.add_parser("state", help="print the arm state and wrench")
    s.add_argument("--follow", type=_seconds_or_zero, default=0.0, metavar="S",
                   help="stream for S seconds and report the rate")
    mv = sub.add_parser("move", help="move the arm (waits for arrival)")
    g = mv.add_mutually_exclusive_group(required=True)
    g.add_argument("--joints", type=_finite, nargs=6, metavar="Q", help="joint target (rad)")
    g.add_argument("--delta-joints", type=_finite, nargs=6, metavar="DQ", help="joint offset from now (rad)")
    g.add_argument("--pose", type=_finite, nargs=7, metavar="P", help="tool0 in base: x y z (m) qx qy qz qw")
    mv.add_argument("--speed", type=_positive, default=None, help="rad/s (joints) or m/s (pose)")
    mv.add_argument("--no-wait", action="store_true")
    mv.add_argument("--move-timeout-s", type=_seconds, default=30.0)
    sub.add_parser("stop", help="decelerate and hold")
    sub.add_parser("reset", help="reset a latched protective / emergency stop")
    e = sub.add_parser("estop", help="emergency stop")
    e.add_argument("reason", nargs="?", default="operator")
    c = sub.add_parser("controller", help="select the controller")
    c.add_argument("mode", choices=["position", "admittance", "pd_force"])
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    from pdlor.client import RobotClient

    try:
        with RobotClient.connect(args.robot_id, args.connect or [DEFAULT_ENDPOINT], args.timeout_s) as r:
            return _run(r, args)
    except PdlorError as e:
        print(f"pdlor client: {e}", file=sys.stderr)
        return 1


def _run(r, args: argparse.Namespace) -> int:  # noqa: ANN001
    if args.cmd == "info":
        print(json.dumps(r.info(), indent=2))
        return 0
    if args.cmd == "state":
        st = r.wait_state()
        if args.follow > 0:
            n0, t0 = st.tick, time.monotonic()
            count = [0]
            unsub = r.subscribe_state(lambda s: count.__setitem__(0, count[0] + 1))
            time.sleep(args.follow)
            unsub()
            st = r.state()
            dt = time.monotonic() - t0
            print(f"{count[0]} states in {dt:.2f} s = {count[0] / dt:.1f} Hz (daemon ticks {st.tick - n0})")
        time.sleep(0.01)
        print(format_state(r.state(), r.wrench()))
        return 0
    if args.cmd == "move":
        st = r.wait_state()
        wait = not args.no_wait
        if args.pose is not None:
            r.move_pose(np.array(args.pose), speed_m_s=0.25 if args.speed is None else args.speed, wait=wait, timeout_s=args.move_timeout_s)
        else:
            q = np.array(args.joints) if args.joints is not None else st.q_rad + np.array(args.delta_joints)
            r.move_joint(q, speed_rad_s=1.05 if args.speed is None else args.speed, wait=wait, timeout_s=args.move_timeout_s)
        if wait:
            time.sleep(0.01)
            print(format_state(r.state(), r.wrench()))
        return 0
    if args.cmd == "stop":
        r.stop(wait=True)
        return 0
    if args.cmd == "reset":
        ack = r.reset_protective_stop(wait=True)
        print(ack.reason if ack is not None else "ok")
        return 0
    if args.cmd == "estop":
        r.emergency_stop(args.reason, wait=True)
        print("emergency stop latched")
        return 0
    if args.cmd == "controller":
        r.select_controller(args.mode, wait=True)
        return 0
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
