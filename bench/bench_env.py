"""Policy steps per second of pdlor/ToolAssembly-v0 in-process, and contact-cell physics speed.

python bench/bench_env.py [--episodes 3] [--one-peg]
Prints, per task: policy steps/s (20 ms policy steps), simulated seconds per wall second, and
the p50/p99 of the wall time of one policy step, with a fixed mid stiffness action (which spends
most of the episode blocked on the face under a 2 mm hand-off error: the slow, many-contact case)
and with no hand-off error (free insertion).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def run(task: str, episodes: int, one_peg: bool, **kw) -> dict:
    from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv

    env = ToolAssemblyEnv(task=task, one_peg=one_peg, **kw)
    a = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.5], np.float32)
    dts = []
    for ep in range(episodes):
        env.reset(seed=ep)
        while True:
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            dts.append(time.perf_counter() - t0)
            if term or trunc:
                break
    env.close()
    dts = np.asarray(dts)
    sps = len(dts) / dts.sum()
    return {"steps": len(dts), "policy_steps_per_s": sps, "sim_s_per_wall_s": sps * env.cfg.policy_dt_s,
            "p50_ms": 1e3 * float(np.percentile(dts, 50)), "p99_ms": 1e3 * float(np.percentile(dts, 99))}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=3)
    a = p.parse_args()
    for one_peg in (True, False):
        for task in ("single-tool", "multi-tool"):
            for label, kw in (("2mm/2deg hand-off", {}),
                              ("no hand-off error", {"handoff_position_error_m": 0.0,
                                                     "handoff_orientation_error_rad": 0.0})):
                r = run(task, a.episodes, one_peg, **kw)
                print(f"{task:11s} pegs={'1' if one_peg else '3'} {label:18s} steps={r['steps']:4d} "
                      f"{r['policy_steps_per_s']:6.1f} policy steps/s  {r['sim_s_per_wall_s']:5.2f} sim-s/wall-s  "
                      f"p50 {r['p50_ms']:5.1f} ms  p99 {r['p99_ms']:5.1f} ms")


if __name__ == "__main__":
    main()
