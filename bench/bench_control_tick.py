"""Cost of one control tick (ADMITTANCE mode): wrench processing + safety + admittance + IK +
ruckig (v/a/j-limited stream following), through ControlPipeline.tick, plus each stage alone;
then POSITION mode's straight-line move (``move_pose``): the check when a line is commanded
(0.01 to 0.6 m long), and a tick on the line.

    .venv/bin/python bench/bench_control_tick.py [--ticks 5000]

The arm follows the command exactly; a slowly varying contact wrench keeps the admittance
and IK busy (the IK is warm-started, as in the loop). Prints p50/p99/max in microseconds, and
how far ruckig's command lags the IK target (max over joints, mrad).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pdlor.control.admittance import AdmittanceController
from pdlor.control.pipeline import ControlMode, ControlPipeline, PipelineConfig
from pdlor.control.safety import SafetySupervisor
from pdlor.control.smoothing import JointSmoother
from pdlor.control.wrench import WrenchProcessor
from pdlor.drivers.base import ArmState, Wrench
from pdlor.geometry import Pose
from pdlor.kinematics import UR10Kinematics

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
DT = 0.002


def _stats(name: str, us: np.ndarray) -> None:
    print(f"{name:<34} p50 {np.percentile(us, 50):7.1f} us   p99 {np.percentile(us, 99):7.1f} us   "
          f"max {us.max():8.1f} us   (n={len(us)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=5000)
    args = ap.parse_args()
    n = max(args.ticks, 5000)
    kin = UR10Kinematics()
    pipe = ControlPipeline(PipelineConfig(), kin)
    q, dq = Q0.copy(), np.zeros(6)
    st = ArmState(0.0, q, dq, Pose.identity())
    pipe.tick(st, Wrench(0.0, np.zeros(3), np.zeros(3)), 0.0)
    pipe.select(ControlMode.ADMITTANCE)
    t = np.arange(n + 200) * DT
    f = np.stack([5 * np.sin(2 * np.pi * 0.5 * t), 4 * np.cos(2 * np.pi * 0.3 * t), -10 + 3 * np.sin(t),
                  0.1 * np.sin(t), 0.05 * np.cos(t), 0.02 * np.sin(2 * t)], axis=1)
    us = np.empty(n)
    lag = np.empty(n)
    statuses: dict[str, int] = {}
    for k in range(n + 200):
        st = ArmState(t[k], q, dq, Pose.identity())
        w = Wrench(t[k], f[k, :3], f[k, 3:])
        pipe.feed_watchdog(t[k])
        t0 = time.perf_counter_ns()
        out = pipe.tick(st, w, t[k])
        t1 = time.perf_counter_ns()
        q, dq = out.q_cmd_rad, out.dq_cmd_rad_s
        if k >= 200:
            us[k - 200] = (t1 - t0) / 1e3
            lag[k - 200] = float(np.abs(q - pipe._q_ik).max())
            key = out.status.split(":")[0]
            statuses[key] = statuses.get(key, 0) + 1
    print(f"pdlor control tick bench: {n} ticks, ADMITTANCE mode, dt {DT * 1e3:.0f} ms, "
          f"{os.cpu_count()} CPUs visible, statuses {statuses}")
    _stats("ControlPipeline.tick (all stages)", us)
    print(f"  command lag behind the IK target: p50 {np.percentile(lag, 50) * 1e3:.4f} mrad, "
          f"max {lag.max() * 1e3:.4f} mrad")

    # stages alone, same inputs
    wp = WrenchProcessor()
    R = kin.fk(Q0, "ft_sensor")[:3, :3]
    adm = AdmittanceController()
    adm.reset(kin.fk(Q0, "flange"))
    sup = SafetySupervisor(pipe.cfg.safety, kin)
    sm = JointSmoother()
    sm.reset(Q0)
    stage = {k: np.empty(n) for k in ("fk ft_sensor + wrench.process", "safety.check", "admittance.update",
                                       "ik (warm start)", "smoother.track (ruckig)")}
    qk = Q0.copy()
    for k in range(n):
        a = time.perf_counter_ns()
        R = kin.fk(qk, "ft_sensor")[:3, :3]
        wp.process(f[k], R, DT)
        b = time.perf_counter_ns()
        sup.check(st, f[k], t[k])
        c = time.perf_counter_ns()
        T = adm.update(f[k], DT)
        d = time.perf_counter_ns()
        ik = kin.ik(T, qk, "flange", tol_m=1e-6, tol_rad=1e-5, max_iter=30)
        e = time.perf_counter_ns()
        sm.track(ik.q_rad)
        g = time.perf_counter_ns()
        qk = ik.q_rad
        for name, v in zip(stage, (b - a, c - b, d - c, e - d, g - e), strict=True):
            stage[name][k] = v / 1e3
    for name, v in stage.items():
        _stats("  " + name, v)
    _linear(kin)


def _linear(kin: UR10Kinematics) -> None:
    """POSITION mode's linear move: the check's cost by line length, then the tick on a line."""
    pipe = ControlPipeline(PipelineConfig(), kin)
    st = ArmState(0.0, Q0, np.zeros(6), Pose.identity())
    w0 = Wrench(0.0, np.zeros(3), np.zeros(3))
    pipe.tick(st, w0, 0.0)
    T0 = kin.fk(Q0, "tool0")
    print("straight-line move (move_pose), tool0 from the same start, 0.25 m/s, 1.2 m/s^2:")
    for d in (0.01, 0.05, 0.25, 0.6):
        T1 = T0.copy()
        T1[0, 3] += d
        us = np.empty(30)
        for i in range(len(us)):
            a = time.perf_counter_ns()
            pipe.move_linear(T1, "tool0", 0.25, 1.2)
            us[i] = (time.perf_counter_ns() - a) / 1e3
        _stats(f"  move_linear check, {d:g} m", us)
    q, dq = Q0.copy(), np.zeros(6)
    T1 = T0.copy()
    T1[:3, 3] += (0.3, -0.2, 0.1)
    pipe.move_linear(T1, "tool0", 0.25, 1.2)
    us = []
    k = 0
    while pipe.moving_linear:
        st = ArmState(k * DT, q, dq, Pose.identity())
        a = time.perf_counter_ns()
        out = pipe.tick(st, w0, k * DT)
        us.append((time.perf_counter_ns() - a) / 1e3)
        q, dq = out.q_cmd_rad, out.dq_cmd_rad_s
        k += 1
    _stats("  ControlPipeline.tick on a 0.37 m line", np.asarray(us))


if __name__ == "__main__":
    main()
