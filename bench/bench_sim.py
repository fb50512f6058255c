"""Benchmark the PyBullet robot cell: physics rate with the arm servoed, camera frame rate.

Run: ``.venv/bin/python bench/bench_sim.py [--seconds 5] [--frames 20]``

Prints, for a 1 kHz world:
* lockstep physics with a 500 Hz servo_joint stream (no rendering): physics steps per wall
  second and simulated seconds per wall second, p50/p99 of the wall time of one 2 ms servo
  tick (servo_joint + read + 2 physics steps);
* the same with a contact model attached (forward kinematics of the flange every step);
* camera read() (render + depth conversion + noise) at 640x480 and 320x240: fps, p50/p99 ms.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from pdlor.sim_hardware.world import SimWorld, SimWorldConfig


class _NullContact:
    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray:
        return np.zeros(6)


def _pct(a: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(a), p))


def bench_physics(seconds: float, contact: bool) -> None:
    with SimWorld(SimWorldConfig()) as w:
        if contact:
            w.set_contact_model(_NullContact())
        arm = w.devices().arm
        arm.activate()
        q0 = arm.read().q_rad
        ticks = int(seconds / 0.002)
        dts = []
        t_start = time.perf_counter()
        for k in range(ticks):
            t0 = time.perf_counter()
            arm.servo_joint(q0 + 0.2 * math.sin(2 * math.pi * 0.5 * k * 0.002))
            arm.read()
            w.step(2)
            dts.append(time.perf_counter() - t0)
        wall = time.perf_counter() - t_start
        steps = 2 * ticks
        label = "servo 500 Hz + contact model" if contact else "servo 500 Hz"
        print(f"physics 1 kHz, {label}: {steps / wall:,.0f} steps/s = {steps * 0.001 / wall:.1f}x real time; "
              f"tick (2 steps) p50 {1e6 * _pct(dts, 50):.0f} us, p99 {1e6 * _pct(dts, 99):.0f} us "
              f"({steps} steps)")


def bench_step_only(seconds: float) -> None:
    with SimWorld(SimWorldConfig()) as w:
        arm = w.devices().arm
        arm.activate()
        q0 = arm.read().q_rad
        arm.servo_joint(q0 + 0.1)
        n = int(seconds / 0.001)
        t0 = time.perf_counter()
        w.step(n)
        wall = time.perf_counter() - t0
        print(f"physics 1 kHz, world.step({n}) after one servo target (settling): {n / wall:,.0f} steps/s = "
              f"{n * 0.001 / wall:.1f}x real time")


def bench_camera(width: int, height: int, frames: int) -> None:
    cfg = SimWorldConfig(camera_width_px=width, camera_height_px=height, depth_noise_z2_1_m=0.003,
                         depth_hole_fraction=0.01)
    with SimWorld(cfg) as w:
        cam = w.devices().camera
        cam.configure()
        cam.read()  # warm-up (mesh upload)
        dts = []
        for _ in range(frames):
            t0 = time.perf_counter()
            cam.read()
            w.step(33)
            dts.append(time.perf_counter() - t0)
        print(f"camera {width}x{height} read(): {1.0 / np.mean(dts):.1f} fps; p50 {1e3 * _pct(dts, 50):.0f} ms, "
              f"p99 {1e3 * _pct(dts, 99):.0f} ms ({frames} frames)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per physics run")
    ap.add_argument("--frames", type=int, default=20, help="frames per camera resolution")
    a = ap.parse_args()
    t0 = time.perf_counter()
    SimWorld().close()
    print(f"world construction: {time.perf_counter() - t0:.2f} s")
    bench_step_only(a.seconds)
    bench_physics(a.seconds, contact=False)
    bench_physics(a.seconds, contact=True)
    bench_camera(640, 480, a.frames)
    bench_camera(320, 240, a.frames)


if __name__ == "__main__":
    main()
