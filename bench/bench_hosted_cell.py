"""What one daemon tick's physics costs with the contact cell hosted (``[sim] contact_cell =
true``): ``SimWorld.step(2)``, the arm's two 1 ms physics steps, each driving the cell's flange,
and the cell's contact wrench summed for the F/T reading.

Two worlds run the same motion tick by tick, alternating, so both see the same moments of a
noisy host: ``advance`` (the world's own hosted cell: the contact points are summed only after
the last step of each ``step(2)``, as in the daemon) and ``sum every step`` (the same cell
behind the bare ContactModel interface, ``step`` only: summed after both steps, as before
``ContactCell.advance``). The arm servos (2 ms period, IK of the flange pose, not timed) three
pegs 4 mm beside their holes down onto the tool face, 1.5 mm into it, then slides them 2 mm
sideways while pressing, then holds. Per phase: the median and p99 of each world's
``step(2)``, the median of the paired differences, and the mean number of contact points.
The two worlds' F/T readings are compared bit for bit each tick.

    .venv/bin/python bench/bench_hosted_cell.py [--ticks 300]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ticks", type=int, default=300, help="ticks per phase")
    a = p.parse_args()
    from pdlor.drivers.base import Lifecycle
    from pdlor.sim_hardware.contact_cell import StepOnlyModel
    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    worlds = [SimWorld(SimWorldConfig(contact_cell=True)) for _ in range(2)]
    try:
        fast, full = worlds
        full.set_contact_model(StepOnlyModel(full.hosted_contact_cell))
        cell, kin = fast.hosted_contact_cell, fast.kinematics
        T0 = fast.object_poses_b()["tool_flange1"].copy()  # flange pose with the pegs home (z down)
        T0[:3, 3] -= T0[:3, 2] * (fast.config.tool_geometry.peg_length_m + 0.0005)
        T0[:3, 3] += T0[:3, 0] * 0.004  # beside the holes: the pegs land on the face
        ik = kin.ik(T0, np.asarray(fast.config.q_home_rad), "flange")
        assert ik.success, ik.message
        q = ik.q_rad
        arms = []
        for w in worlds:
            w.reset(q)
            arm = w.devices().arm
            if arm.lifecycle is not Lifecycle.ACTIVE:
                arm.activate()
            arms.append(arm)
        print("SimWorld.step(2) with the contact cell hosted, three pegs on the tool face; two worlds, "
              "alternating tick by tick")
        n, k_total, same, ticks = a.ticks, 0, 0, 0
        for phase in ("descend and press", "slide 2 mm", "hold"):
            t_fast, t_full, pts = [], [], []
            for _ in range(n):
                k_total += 1
                T = T0.copy()
                T[:3, 3] += T0[:3, 2] * 0.002 * min(1.0, k_total / n)
                if k_total > n:
                    T[:3, 3] += T0[:3, 1] * 0.002 * min(1.0, (k_total - n) / n)
                q = kin.ik(T, q, "flange").q_rad
                for w, arm, rec in ((fast, arms[0], t_fast), (full, arms[1], t_full)):
                    arm.servo_joint(q)
                    t = time.perf_counter()
                    w.step(2)
                    rec.append(time.perf_counter() - t)
                ticks += 1
                same += bool(np.array_equal(fast.ft_raw_ft(), full.ft_raw_ft()))
                pts.append(len(cell._pb.getContactPoints(bodyA=cell._gantry, linkIndexA=cell._payload_link,
                                                         physicsClientId=cell._cid)))
            f, g = np.array(t_fast) * 1e6, np.array(t_full) * 1e6
            print(f"  {phase:18s} {np.mean(pts):4.1f} contact points: advance median {np.median(f):5.0f} us "
                  f"(p99 {np.percentile(f, 99):5.0f}), sum every step {np.median(g):5.0f} us (p99 "
                  f"{np.percentile(g, 99):5.0f}); paired difference median {np.median(g - f):4.0f} us")
        print(f"  F/T readings bit for bit the same: {same} of {ticks} ticks")
    finally:
        for w in worlds:
            w.close()


if __name__ == "__main__":
    main()
