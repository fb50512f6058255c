"""Simulated D435i through librealsense's software_device: frames per second end to end.

One frame = the sim pushes a rendered colour + depth pair into the ``rs.software_device``
(noise, holes, Z16 quantisation, SDK copy), the SDK syncer pairs them, and
``RealSenseD435i.read()`` runs ``rs.align`` (depth -> colour) and converts depth to metres.
The scene (plane + box) is rendered once and cached, so rendering cost is excluded; the
world's real renderer adds its own cost on top.

    .venv/bin/python bench/bench_camera.py [--frames 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pdlor.drivers.realsense import RealSenseConfig, RealSenseD435i
from pdlor.sim_hardware.realsense_sim import D435iCameraModel, PlaneBoxScene, SimRealSenseD435i


def run(width: int, height: int, frames: int) -> None:
    model = D435iCameraModel.at(width, height)
    sim = SimRealSenseD435i(PlaneBoxScene().renderer(model), model)
    try:
        sim.push()
        sim.push()
        cam = RealSenseD435i(RealSenseConfig(width=width, height=height), source=sim.source)
        cam.configure()
        for _ in range(10):
            sim.push()
            cam.read()
        push, read = np.empty(frames), np.empty(frames)
        t0 = time.perf_counter()
        for i in range(frames):
            a = time.perf_counter()
            sim.push()
            b = time.perf_counter()
            cam.read()
            push[i], read[i] = b - a, time.perf_counter() - b
        total = time.perf_counter() - t0
        print(f"{width}x{height}: {frames / total:6.1f} frames/s | push p50 {1e3 * np.median(push):5.2f} ms "
              f"p99 {1e3 * np.percentile(push, 99):5.2f} ms | read (align + metres) p50 {1e3 * np.median(read):5.2f} ms "
              f"p99 {1e3 * np.percentile(read, 99):5.2f} ms | dropped {cam.frames_dropped}")
        cam.shutdown()
    finally:
        sim.close()


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=200)
    a = p.parse_args()
    for w, h in ((640, 480), (320, 240)):
        run(w, h, a.frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
