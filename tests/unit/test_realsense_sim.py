"""The RealSense driver on frames from the simulated D435i (librealsense software_device):
the SDK's own alignment and deprojection of a known plane and box, holes, drops, depth units."""

from __future__ import annotations

import sys

import numpy as np

# pyrealsense2 is a pinned dependency (scripts/setup.sh installs its libusb): a failed import
# must fail the suite, not skip the camera tests.
import pyrealsense2 as rs  # noqa: E402
import pytest

from pdlor.drivers.realsense import RealSenseConfig, RealSenseD435i
from pdlor.errors import DeviceNotAvailableError, DeviceTimeoutError, NotConnectedError
from pdlor.sim_hardware.realsense_sim import D435iCameraModel, PlaneBoxScene, SimRealSenseD435i

SCENE = PlaneBoxScene(plane_z_m=1.0, box_min_m=(-0.10, -0.06, 0.70), box_max_m=(0.10, 0.06, 0.85))


def make(model: D435iCameraModel | None = None, **kw) -> tuple[SimRealSenseD435i, RealSenseD435i]:
    model = model or D435iCameraModel.at(320, 240)
    sim = SimRealSenseD435i(SCENE.renderer(model), model, **kw)
    sim.push()
    sim.push()  # the syncer emits the very first colour frame alone; the driver skips it
    cam = RealSenseD435i(RealSenseConfig(width=model.color.width, height=model.color.height), source=sim.source)
    cam.configure()
    return sim, cam


def deproject(cam: RealSenseD435i, frame, u: int, v: int) -> np.ndarray:
    i = cam.intrinsics
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = i.width, i.height, i.fx, i.fy, i.cx, i.cy
    ri.model, ri.coeffs = rs.distortion.brown_conrady, list(i.coeffs)
    return np.array(rs.rs2_deproject_pixel_to_point(ri, [float(u), float(v)], float(frame.depth_m[v, u])))


def project(cam: RealSenseD435i, p: np.ndarray) -> tuple[int, int]:
    i = cam.intrinsics
    return int(round(i.fx * p[0] / p[2] + i.cx)), int(round(i.fy * p[1] / p[2] + i.cy))


def test_aligned_depth_deprojects_to_plane_and_box_points():
    sim, cam = make(depth_noise_m_per_m2=0.0, hole_fraction=0.0)
    try:
        sim.push()
        f = cam.read()
        assert f.frame == "camera_color_optical" and f.depth_m.dtype == np.float32
        assert f.color_rgb.shape == (240, 320, 3) and f.depth_m.shape == (240, 320)
        assert cam.intrinsics == sim.model.color  # depth is in the colour image now
        # box front face centre and a corner region, plane points left/right of the box
        for p, z in [((0.0, 0.0, 0.70), 0.70), ((0.07, -0.04, 0.70), 0.70),
                     ((-0.30, 0.10, 1.0), 1.0), ((0.25, -0.15, 1.0), 1.0)]:
            u, v = project(cam, np.array(p))
            q = deproject(cam, f, u, v)
            assert abs(q[2] - z) <= 0.0015, (p, q)
            # x, y from the SDK's deprojection match the pixel ray at that depth
            assert np.allclose(q[:2], [(u - cam.intrinsics.cx) / cam.intrinsics.fx * z,
                                       (v - cam.intrinsics.cy) / cam.intrinsics.fy * z], atol=0.002)
        u, v = project(cam, np.array([0.0, 0.0, 0.7]))
        assert tuple(f.color_rgb[v, u]) == SCENE.box_rgb
        # depth seen by the offset depth imager: parallax shadows appear only beside the box
        holes = f.depth_m == 0
        assert 0 < holes.mean() < 0.02
        ys, xs = np.nonzero(holes)
        bu0, bv0 = project(cam, np.array([-0.12, -0.08, 0.7]))
        bu1, bv1 = project(cam, np.array([0.12, 0.08, 0.7]))
        assert np.all((xs >= bu0) & (xs <= bu1) & (ys >= bv0) & (ys <= bv1))
    finally:
        sim.close()


def test_noise_and_random_holes_are_zero_not_garbage():
    sim, cam = make(depth_noise_m_per_m2=0.002, hole_fraction=0.05, seed=4)
    try:
        sim.push()
        f = cam.read()
        assert np.all(np.isfinite(f.depth_m)) and f.depth_m.min() == 0.0
        raw = sim.depth_counts(sim.render()[1])  # what the depth imager sends
        assert 0.04 < (raw == 0).mean() < 0.07
        # rs.align spreads each depth pixel over the (finer) colour pixels it covers, so part
        # of the holes get filled by neighbours; the rest must stay exactly zero
        holes = f.depth_m == 0
        assert 0.002 < holes.mean() < (raw == 0).mean()
        u, v = project(cam, np.array([-0.3, 0.1, 1.0]))
        patch = f.depth_m[v - 5:v + 5, u - 5:u + 5]
        vals = patch[patch > 0]
        # 2 mm noise at 1 m; rs.align keeps the nearest of the depth pixels landing on one
        # colour pixel, which biases noisy depth slightly towards the camera
        assert -0.004 < vals.mean() - 1.0 < 0.001 and 0.0005 < vals.std() < 0.005
    finally:
        sim.close()


def test_depth_units_are_applied_at_the_driver_edge():
    model = D435iCameraModel.at(320, 240, depth_unit_m=0.0001)  # 100 um per count
    sim, cam = make(model, depth_noise_m_per_m2=0.0, hole_fraction=0.0)
    try:
        sim.push()
        f = cam.read()
        assert cam.depth_scale_m == pytest.approx(1e-4)
        u, v = project(cam, np.array([0.0, 0.0, 0.7]))
        # rs.align keeps the depth imager's z (0.3 mm behind the colour optical frame here)
        assert f.depth_m[v, u] == pytest.approx(0.70 - 0.0003, abs=1.5e-4)
    finally:
        sim.close()


def test_dropped_frames_are_counted():
    sim, cam = make()
    try:
        sim.push()
        first = cam.read()
        assert first.dropped_before == 0
        sim.skip(3)  # lost upstream
        sim.push()
        f = cam.read()
        assert f.dropped_before == 3 and f.sequence == first.sequence + 4
        sim.push()
        sim.push()  # the consumer is late: the syncer keeps only the newest
        f = cam.read()
        assert f.dropped_before == 1
        assert cam.frames_dropped == 4
    finally:
        sim.close()


def test_streaming_thread_and_timeout():
    sim, cam = make(model=D435iCameraModel.at(320, 240, fps=60))
    try:
        sim.start_streaming()
        seqs = [cam.read().sequence for _ in range(5)]
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        sim.stop_streaming()
        cam2 = RealSenseD435i(RealSenseConfig(frame_timeout_s=0.2), source=sim.source)
        with pytest.raises(DeviceTimeoutError):
            cam2.configure()
    finally:
        sim.close()


def test_real_camera_absent_is_a_clear_error():
    cam = RealSenseD435i(RealSenseConfig(serial="000000000000"))
    with pytest.raises(NotConnectedError, match="RealSense"):
        cam.configure()


def test_missing_sdk_raises_device_not_available(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if it were not installed
    with pytest.raises(DeviceNotAvailableError, match="pyrealsense2"):
        RealSenseD435i().configure()


def test_single_view_model_aligns_as_identity():
    from pdlor.drivers.base import CameraIntrinsics

    K = CameraIntrinsics(160, 120, 140.0, 140.0, 79.5, 59.5)
    model = D435iCameraModel.single_view(K)
    _, z_true = SCENE.render_view(K, np.eye(4))
    sim, cam = make(model, depth_noise_m_per_m2=0.0, hole_fraction=0.0)
    try:
        sim.push()
        f = cam.read()
        assert cam.intrinsics == K
        got = f.depth_m > 0
        np.testing.assert_allclose(f.depth_m[got], (np.round(z_true * 1000) / 1000)[got], atol=1e-6)
        # librealsense 2.59 quirk: rs.align between identical intrinsics rounds some pixel
        # footprints away and leaves ~1.5-2 % of pixels (stripes) empty
        assert (~got).mean() < 0.03
    finally:
        sim.close()


def test_image_sizes_that_crash_librealsense_align_are_refused_up_front():
    """librealsense 2.59's rs.align aborts the process (SIGSEGV / heap corruption) on images
    whose pixel count is not a multiple of 8 (100x75 here, in a subprocess, before the check);
    the camera model refuses them, every D435i mode passes."""
    from pdlor.drivers.base import CameraIntrinsics
    from pdlor.errors import ConfigError

    for w, h in ((100, 75), (10, 10), (7, 5), (0, 480), (640, -1)):
        with pytest.raises(ConfigError, match="multiple of 8|positive"):
            D435iCameraModel.at(w, h)
    for w, h in ((640, 480), (424, 240), (1280, 720), (848, 480), (320, 240), (100, 76)):
        D435iCameraModel.at(w, h)
    with pytest.raises(ConfigError, match="intrinsics"):
        D435iCameraModel.single_view(CameraIntrinsics(320, 240, float("nan"), 300.0, 160.0, 120.0))


def test_camera_model_and_simulator_settings_are_checked():
    from pdlor.errors import ConfigError, LimitViolation

    for kw in ({"depth_unit_m": 0.0}, {"depth_unit_m": float("nan")}, {"depth_unit_m": -0.001}, {"fps": 0},
               {"fps": 2.5}):
        with pytest.raises(ConfigError):
            D435iCameraModel.at(320, 240, **kw)
    with pytest.raises(ConfigError, match="T_color_depth"):
        D435iCameraModel(T_color_depth=np.full((4, 4), np.nan))
    model = D435iCameraModel.at(320, 240)
    for kw in ({"queue_size": 0}, {"hole_fraction": 1.5}, {"depth_noise_m_per_m2": float("nan")}):
        with pytest.raises(ConfigError):
            SimRealSenseD435i(SCENE.renderer(model), model, **kw)
    sim = SimRealSenseD435i(SCENE.renderer(model), model)
    try:
        with pytest.raises(LimitViolation):
            sim.skip(-5)
        for fps in (0.0, -1.0, float("nan"), 1e9):
            with pytest.raises(LimitViolation):
                sim.start_streaming(fps)
    finally:
        sim.close()


def test_driver_settings_are_checked():
    from pdlor.errors import ConfigError

    for kw in ({"width": 640.0}, {"fps": float("nan")}, {"frame_timeout_s": float("inf")},
               {"frame_timeout_s": 1e10}, {"color_format": "yuyv"}, {"height": True}):
        with pytest.raises(ConfigError):
            RealSenseConfig(**kw)
