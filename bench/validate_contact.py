"""Contact-cell validation at the issue's scale: every case on N seeded episodes (default 50).

python bench/validate_contact.py [--episodes 50] [--mode position|spring|both]
    [--time-step-ms T] [--iterations N] [--residual-m-s R] [--sides S]
(defaults: those of ContactCellConfig and PegHoleGeometry, i.e. what the env uses)
Prints per case the pass count and the measured first-contact / jam depths against the rigid
predictions h1 = (R + off - r/cos th)/tan th and h2 = 2(R - r cos th)/sin th. Pass criteria are
those of tests/unit/test_contact_cell.py.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from pdlor.kinematics import ToolGeometry
from pdlor.sim_hardware.contact_cell import (
    ContactCell,
    ContactCellConfig,
    ToolSpec,
    insertion_probe,
)
from pdlor.sim_hardware.tool_geometry import PegHoleGeometry


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--mode", default="both")
    d_cfg, d_geo = ContactCellConfig(), PegHoleGeometry()
    p.add_argument("--time-step-ms", type=float, default=d_cfg.time_step_s * 1e3)
    p.add_argument("--iterations", type=int, default=d_cfg.solver_iterations)
    p.add_argument("--residual-m-s", type=float, default=d_cfg.solver_residual_threshold_m_s)
    p.add_argument("--sides", type=int, default=d_geo.polygon_sides)
    p.add_argument("--verbose", action="store_true", help="print every failing episode")
    p.add_argument("--cases", default="aligned,tilt,offset", help="subset: aligned,tilt,offset")
    a = p.parse_args()
    G = PegHoleGeometry(polygon_sides=a.sides)
    print(f"physics {a.time_step_ms} ms, {a.iterations} solver iterations, residual "
          f"{a.residual_m_s} m/s, {a.sides}-gon holes, {a.episodes} episodes per case")
    modes = ["position", "spring"] if a.mode == "both" else [a.mode]
    for mode in modes:
        cfg = ContactCellConfig(drive_mode=mode, drive_force_limit_n=(100.0, 100.0, 40.0),
                                drive_torque_limit_nm=20.0, time_step_s=a.time_step_ms * 1e-3,
                                solver_iterations=a.iterations,
                                solver_residual_threshold_m_s=a.residual_m_s)
        cell = ContactCell(tools=[ToolSpec(geometry=G)],
                           tool_geometry=ToolGeometry(peg_positions_m=((0.0, 0.0),)), config=cfg)
        t0 = time.perf_counter()
        cases = a.cases.split(",")
        rng = np.random.default_rng(1)
        ok = 0
        for _ in range(a.episodes if "aligned" in cases else 0):
            r = insertion_probe(cell, tilt_rad=0.0, offset_m=rng.uniform(0, 0.05e-3),
                                direction_rad=rng.uniform(0, 2 * np.pi), fast_until_depth_m=0.012,
                                hold_s=0.02)
            good = (r.finite and r.final_depth_m > 0.0118 and r.peak_normal_force_n < 0.5
                    and np.allclose(r.final_wrench_ft, cell.payload_weight_ft(), atol=0.02))
            ok += good
            if a.verbose and not good:
                print(f"  FAIL aligned: final {r.final_depth_m*1e3:.3f} mm, peak F_n {r.peak_normal_force_n:.3f} N, "
                      f"F/T - weight {np.round(r.final_wrench_ft - cell.payload_weight_ft(), 3)}")
        if "aligned" in cases:
            print(f"[{mode}] aligned (off <= 0.05 mm): {ok}/{a.episodes} inserted to 12 mm, F_n < 0.5 N, "
                  "F/T = weight")
        for tilt in (1.0, 2.0) if "tilt" in cases else ():
            th = math.radians(tilt)
            rng = np.random.default_rng(int(tilt * 10))
            ok, e1, jd = 0, [], []
            for _ in range(a.episodes):
                off = rng.uniform(0, 0.05e-3)
                h1, h2 = G.first_contact_depth_m(th, off), G.wedge_depth_m(th)
                r = insertion_probe(cell, tilt_rad=th, offset_m=off, direction_rad=rng.uniform(0, 2 * np.pi),
                                    fast_until_depth_m=h1 - 1.5e-3, target_depth_m=h2 + 2.5e-3)
                e1.append((r.first_contact_depth_m - h1) * 1e3)
                jd.append(r.final_depth_m * 1e3)
                good = (r.finite and abs(r.first_contact_depth_m - h1) < 1e-3 and r.final_depth_m < h2 + 1.5e-3
                        and r.final_depth_m - r.depth_before_hold_m < 0.1e-3 and r.final_force_rise_n > 20
                        and r.max_penetration_m < 0.05e-3)
                ok += good
                if a.verbose and not good:
                    print(f"  FAIL tilt {tilt}: h1 {h1*1e3:.2f} first {r.first_contact_depth_m*1e3:.2f} final "
                          f"{r.final_depth_m*1e3:.2f} (h2 {h2*1e3:.2f}) hold progress "
                          f"{(r.final_depth_m - r.depth_before_hold_m)*1e3:.3f} rise {r.final_force_rise_n:.1f} N "
                          f"pen {r.max_penetration_m*1e3:.4f} mm")
            print(f"[{mode}] tilt {tilt:.0f} deg: {ok}/{a.episodes} pass; first contact - h1 = "
                  f"{np.mean(e1):+.2f} mm [{np.min(e1):+.2f}, {np.max(e1):+.2f}]; jam depth "
                  f"{np.mean(jd):.2f} mm [{np.min(jd):.2f}, {np.max(jd):.2f}] vs h2 {G.wedge_depth_m(th)*1e3:.2f} mm")
        for off_mm in (0.5, 1.0) if "offset" in cases else ():
            rng = np.random.default_rng(int(off_mm * 100))
            ok, sink = 0, []
            for _ in range(a.episodes):
                r = insertion_probe(cell, tilt_rad=0.0, offset_m=off_mm * 1e-3,
                                    direction_rad=rng.uniform(0, 2 * np.pi), target_depth_m=0.002, hold_s=0.03)
                sink.append(r.final_depth_m * 1e3)
                good = (r.finite and r.final_depth_m < 0.02e-3 and r.max_penetration_m < 0.02e-3
                        and r.final_wrench_ft[2] < -30 and r.max_speed_m_s < 0.1)
                ok += good
                if a.verbose and not good:
                    print(f"  FAIL offset {off_mm}: final {r.final_depth_m*1e3:.4f} pen "
                          f"{r.max_penetration_m*1e3:.4f} Fz {r.final_wrench_ft[2]:.1f} v {r.max_speed_m_s:.3f}")
            print(f"[{mode}] offset {off_mm} mm: {ok}/{a.episodes} blocked; max sink {max(sink):.4f} mm")
        print(f"[{mode}] wall {time.perf_counter() - t0:.1f} s")
        cell.close()


if __name__ == "__main__":
    main()
