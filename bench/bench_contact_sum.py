"""What summing the contact cell's contact points costs: ``ContactCell.contact_wrench_ft`` (all
points at once) against the per-point loop it replaced (one ``np.cross`` per point, the
definition the unit test checks it against bit for bit).

The hosted cell calls it once per daemon tick, after the second of its two physics steps (after
each of them until ``ContactCell.advance``: ``bench/bench_hosted_cell.py``). Episodes of the
in-process task with a fixed stiffness action press the pegs on the tool face; after each
policy step both are timed on the same contact state.

    .venv/bin/python bench/bench_contact_sum.py [--task single-tool] [--one-peg] [--seeds 0,1,2]
        [--action 0.5] [--steps 40]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="single-tool", choices=["single-tool", "multi-tool"])
    p.add_argument("--one-peg", action="store_true")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--action", type=float, default=0.5)
    p.add_argument("--steps", type=int, default=40)
    a = p.parse_args()

    from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv
    from pdlor.sim_hardware.contact_cell import contact_wrench_ft_per_point

    env = ToolAssemblyEnv(task=a.task, one_peg=a.one_peg)
    cell = env.backend.cell
    points, t_new, t_loop, same = [], [], [], 0
    try:
        for seed in (int(s) for s in a.seeds.split(",")):
            env.reset(seed=seed)
            for _ in range(a.steps):
                _, _, term, trunc, _ = env.step(np.full(6, a.action))
                points.append(len(cell._pb.getContactPoints(bodyA=cell._gantry, linkIndexA=cell._payload_link,
                                                            physicsClientId=cell._cid)))
                t = time.perf_counter()
                w = cell.contact_wrench_ft()
                t_new.append(time.perf_counter() - t)
                t = time.perf_counter()
                w_loop = contact_wrench_ft_per_point(cell)
                t_loop.append(time.perf_counter() - t)
                same += bool(np.array_equal(w, w_loop))
                if term or trunc:
                    break
    finally:
        env.close()
    n = len(points)
    print(f"{a.task}, {'one peg' if a.one_peg else 'three pegs'}, action {a.action:g}: {n} contact states, "
          f"contact points median {np.median(points):.0f} (max {max(points)})")
    print(f"  contact_wrench_ft   median {np.median(t_new) * 1e6:6.0f} us  p99 {np.percentile(t_new, 99) * 1e6:6.0f} us")
    print(f"  per-point loop      median {np.median(t_loop) * 1e6:6.0f} us  p99 {np.percentile(t_loop, 99) * 1e6:6.0f} us")
    print(f"  bit for bit the same: {same} of {n}")


if __name__ == "__main__":
    main()
