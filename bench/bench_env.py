"""Policy steps per second of pdlor/ToolAssembly-v0, in process (one process, one core) or
through a lockstep daemon (``--backend daemon``: a spawned ``pdlor daemon`` hosting the contact
cell, over Zenoh on loopback; two processes).

python bench/bench_env.py [--episodes 3] [--repeats 3] [--pegs 1,3] [--legacy] [--workloads ...]
                          [--backend inprocess|daemon] [--ticks-per-query 1,10] [--tasks ...]
Prints, per task and peg count, the median over ``--repeats`` runs of: policy steps/s (20 ms
policy steps), simulated seconds per wall second, and the p50/p99 wall time of one policy step
(through the daemon also the daemon's mean time per control tick, info ``lockstep.tick_us``).
Three workloads: a fixed mid stiffness action under the default 2 mm / 2 deg hand-off error
(pegs blocked on the face, then usually the torque limit ends the episode), the scripted spiral
policy under the default error (pegs sliding on the face under 10 N: the slow, many-contact
case that dominates training), and no hand-off error (free insertion). The machine is shared:
run it on an idle core and read the spread of the repeats. Daemon: the daemon's start (1-3 s) is
not timed; the reset time (reset query + 26 settle ticks) is reported separately.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

LEGACY = {"time_step_s": 0.0005, "solver_iterations": 50, "solver_residual_threshold_m_s": 0.0,
          "hole_polygon_sides": 32}
"""The contact-cell settings before the speed work (--legacy), for a same-machine comparison."""


def run(task: str, episodes: int, one_peg: bool, workload: str, legacy: bool = False,
        backend: str = "inprocess", ticks_per_query: int = 1) -> dict:
    from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv
    from pdlor.learning.reference_policies import ContactSpiralPolicy

    kw = {}
    if workload == "free":
        kw = {"handoff_position_error_m": 0.0, "handoff_orientation_error_rad": 0.0}
    if legacy:
        kw.update(LEGACY)
    if backend == "daemon":
        kw.update(backend="daemon", daemon_ticks_per_query=ticks_per_query)
    env = ToolAssemblyEnv(task=task, one_peg=one_peg, **kw)
    fixed = np.full(6, 0.5, np.float32)
    spiral = ContactSpiralPolicy()
    dts = []
    resets = []
    daemon_ticks_us = None
    for ep in range(episodes):
        t0 = time.perf_counter()
        obs, _ = env.reset(seed=ep)
        resets.append(time.perf_counter() - t0)
        spiral.reset()
        while True:
            t0 = time.perf_counter()
            a = spiral(obs, env) if workload == "spiral" else fixed
            obs, _, term, trunc, _ = env.step(a)
            dts.append(time.perf_counter() - t0)
            if term or trunc:
                break
    if backend == "daemon":  # the daemon's own time per control tick over the whole run
        daemon_ticks_us = env.unwrapped.backend.robot.info()["lockstep"]["tick_us"]
    env.close()
    dts = np.asarray(dts)
    sps = len(dts) / dts.sum()
    return {"steps": len(dts), "policy_steps_per_s": sps, "sim_s_per_wall_s": sps * env.cfg.policy_dt_s,
            "p50_ms": 1e3 * float(np.percentile(dts, 50)), "p99_ms": 1e3 * float(np.percentile(dts, 99)),
            "reset_ms": 1e3 * float(np.median(resets)), "daemon_tick_us": daemon_ticks_us}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--pegs", default="1,3")
    p.add_argument("--legacy", action="store_true",
                   help="0.5 ms / 50 iterations / no residual stop / 32-gon holes (old defaults)")
    p.add_argument("--workloads", default="fixed,spiral,free")
    p.add_argument("--tasks", default="single-tool,multi-tool")
    p.add_argument("--backend", choices=["inprocess", "daemon"], default="inprocess")
    p.add_argument("--ticks-per-query", default="1", help="daemon: comma list (1: a query per tick)")
    a = p.parse_args()
    labels = {"fixed": "fixed 0.5, 2mm/2deg", "spiral": "spiral, 2mm/2deg", "free": "fixed 0.5, no error"}
    tpqs = [int(v) for v in a.ticks_per_query.split(",")] if a.backend == "daemon" else [1]
    for pegs, task, workload, tpq in [(pg, t, w, q) for pg in [int(v) for v in a.pegs.split(",")]
                                      for t in a.tasks.split(",") for w in a.workloads.split(",")
                                      for q in tpqs]:
        rs = [run(task, a.episodes, pegs == 1, workload, a.legacy, a.backend, tpq)
              for _ in range(a.repeats)]
        sps = [r["policy_steps_per_s"] for r in rs]
        med = rs[int(np.argsort(sps)[len(sps) // 2])]
        where = a.backend if a.backend == "inprocess" else f"daemon tpq={tpq}"
        print(f"{where:14s} {task:11s} pegs={pegs} {labels[workload]:20s} steps={med['steps']:4d} "
              f"median {med['policy_steps_per_s']:6.1f} policy steps/s [{min(sps):.0f}-{max(sps):.0f}] "
              f"{med['sim_s_per_wall_s']:5.2f} sim-s/wall-s  p50 {med['p50_ms']:5.1f} ms  "
              f"p99 {med['p99_ms']:5.1f} ms  reset {med['reset_ms']:5.1f} ms"
              + (f"  daemon tick {med['daemon_tick_us']:.0f} us" if med["daemon_tick_us"] is not None else ""),
              flush=True)


if __name__ == "__main__":
    main()
