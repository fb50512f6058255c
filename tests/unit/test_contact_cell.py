"""Contact cell physics (perf_probe.md 4b): geometry-true insertion, jamming and blocking at
0.07 mm clearance, F/T correctness, no tunnelling/NaN, admittance stability against the face.

Each case runs ``PDLOR_CONTACT_EPISODES`` seeded episodes (default 50, the issue's count; about
a minute on 2 cores) and must hold on every one of them. ``bench/validate_contact.py`` prints
the same cases as a table."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest

from pdlor.kinematics import ToolGeometry
from pdlor.sim_hardware.contact_cell import (
    ContactCell,
    ContactCellConfig,
    ToolSpec,
    insertion_probe,
)
from pdlor.sim_hardware.tool_geometry import (
    FACE_RECESS_M,
    FACE_ROW_M,
    PegHoleGeometry,
    face_boxes,
    hole_boxes,
)

N_EP = int(os.environ.get("PDLOR_CONTACT_EPISODES", "50"))
ONE_PEG = ToolGeometry(peg_positions_m=((0.0, 0.0),))
# the probe's stiff, force-limited position-controlled gantry (40 N push, 100 N lateral)
STIFF = ContactCellConfig(drive_mode="position", drive_force_limit_n=(100.0, 100.0, 40.0),
                          drive_torque_limit_nm=20.0)
SPRING = ContactCellConfig(drive_mode="spring", drive_force_limit_n=(100.0, 100.0, 40.0),
                           drive_torque_limit_nm=20.0)
GEOM = PegHoleGeometry()


@pytest.fixture(scope="module", params=["position", "spring"])
def cell(request):
    c = ContactCell(tool_geometry=ONE_PEG, config=STIFF if request.param == "position" else SPRING)
    yield c
    c.close()


def test_geometry_table2_and_hole_is_exact_polygon():
    assert GEOM.radial_clearance_m == pytest.approx(0.07e-3)
    # every box lies outside the inscribed polygon: its inner face plane is at >= R
    boxes = hole_boxes(GEOM, (0.0, 0.0))
    assert len(boxes) == GEOM.polygon_sides + 1
    # rigid predictions quoted by the probe
    assert GEOM.first_contact_depth_m(math.radians(1), 0.05e-3) * 1e3 == pytest.approx(6.8, abs=0.05)
    assert GEOM.wedge_depth_m(math.radians(2)) * 1e3 == pytest.approx(4.2, abs=0.05)


def test_hole_wall_is_closed_all_round(cell):
    """Regression: PyBullet caps compound shapes at 16 children; a ring of 33 boxes in one
    compound silently lost half its walls. Every direction must be blocked at the hole radius."""
    import pybullet as pb

    T = cell.goal_flange_pose_cell(0)
    T[2, 3] += 0.05
    cell.reset_flange(T, "cell")
    n = cell.geometry.polygon_sides
    R_mm = cell.geometry.hole_diameter_m / 2 * 1e3
    for az in np.linspace(0, 2 * np.pi, 64, endpoint=False):
        hit = pb.rayTest([0, 0, -5.0], [20 * np.cos(az), 20 * np.sin(az), -5.0],
                         physicsClientId=cell._cid)[0]
        r_mm = math.hypot(hit[3][0], hit[3][1])
        # the wall is the regular polygon of inradius R: the ray meets the face of the nearest
        # normal (angle alpha off it) at R / cos(alpha)
        alpha = abs((az + math.pi / n) % (2 * math.pi / n) - math.pi / n)
        assert hit[0] >= 0 and r_mm == pytest.approx(R_mm / math.cos(alpha), abs=0.01), (az, r_mm)


def test_rest_reading_is_payload_weight_and_matches_contact_sum(cell):
    T = cell.goal_flange_pose_cell(0)
    T[2, 3] += 0.02
    cell.reset_flange(T, "cell")
    w = cell.step_physics(200)
    assert np.allclose(w, cell.payload_weight_ft(), atol=1e-3)
    assert w[2] == pytest.approx(cell.cfg.payload_mass_kg * 9.80665, rel=1e-3)
    # pressing on the face (blocked, static): sensor == weight + independently summed contacts
    r = insertion_probe(cell, tilt_rad=0.0, offset_m=1.0e-3, direction_rad=0.3, hold_s=0.1)
    w = cell.wrench_ft
    expect = cell.payload_weight_ft() + cell.contact_wrench_ft()
    assert np.allclose(w[:3], expect[:3], atol=1.0), (w, expect)  # 2 % of the 44 N
    assert np.allclose(w[3:], expect[3:], atol=0.05), (w, expect)
    assert w[2] < -30.0 and r.final_depth_m < 0.05e-3


def test_the_summed_contact_wrench_is_each_points_force_and_moment_added_in_turn(cell):
    """contact_wrench_ft sums every contact point at once (a loop with np.cross per point took
    up to 1.8 ms, twice per daemon tick: bench/bench_contact_sum.py); it must equal, bit for
    bit, the definition: each point's normal and friction force, and its moment about the
    sensor origin, added one point after the other."""
    from pdlor.sim_hardware.contact_cell import contact_wrench_ft_per_point

    insertion_probe(cell, tilt_rad=0.0, offset_m=1.0e-3, direction_rad=0.3, hold_s=0.05)
    pts = cell._pb.getContactPoints(bodyA=cell._gantry, linkIndexA=cell._payload_link,
                                    physicsClientId=cell._cid)
    assert len(pts) > 3
    expect = contact_wrench_ft_per_point(cell)
    got = cell.contact_wrench_ft()
    assert np.array_equal(got, expect), got - expect
    assert np.linalg.norm(got[:3]) > 10.0  # pressing


def _cruise(c: ContactCell, v: float) -> tuple[float, float, float]:
    """Command the flange from 5 cm above tool 0 along the cell's x, up to ``v`` at 5 m/s^2, a
    command every 2 ms; while cruising: (largest |F - payload weight| in N, largest distance
    of the flange from the command in m, the flange's mean speed in m/s)."""
    T0 = c.goal_flange_pose_cell(0)
    T0[2, 3] += 0.05  # free space
    c.reset_flange(T0, "cell")
    weight = c.payload_weight_ft()
    T = T0.copy()
    x, speed, worst_f, worst_lag, x60 = 0.0, 0.0, 0.0, 0.0, 0.0
    for k in range(150):
        speed = min(v, speed + 5.0 * 0.002)
        x += speed * 0.002
        T[0, 3] = T0[0, 3] + x
        c.set_flange_command(T, "cell")
        w = c.step_physics(2)
        if k == 60:
            x60 = float(c.flange_pose_cell()[0, 3])
        if k >= 60:  # cruising (for 0.18 s)
            worst_f = max(worst_f, float(np.linalg.norm(w[:3] - weight[:3])))
            worst_lag = max(worst_lag, abs(float(c.flange_pose_cell()[0, 3] - T[0, 3])))
    return worst_f, worst_lag, (float(c.flange_pose_cell()[0, 3]) - x60) / (89 * 0.002)


@pytest.mark.parametrize("mode", ["position", "spring"])
def test_free_space_motion_at_arm_speeds_reads_only_the_payload_and_follows(mode):
    """The gantry moves as fast as it is driven: Bullet's default joint speed clamp (100 cell
    units/s = 0.1 m/s) once held it back, and the sensor read the drive pushing against the
    clamp (-67 N in free space) while the flange fell behind."""
    cfg = dataclasses.replace(STIFF if mode == "position" else SPRING, max_flange_speed_m_s=0.5,
                              position_drive_speed_m_s=0.5)
    c = ContactCell(tool_geometry=ONE_PEG, config=cfg)
    try:
        for v in (0.2, 0.25):
            worst_f, worst_lag, _ = _cruise(c, v)
            assert worst_f < 0.05, (v, worst_f)
            assert worst_lag < 0.5e-3, (v, worst_lag)  # one physics step's travel, about
    finally:
        c.close()


def test_the_position_drive_keeps_its_top_speed_without_a_phantom_force():
    """'position' mode's motors drive no faster than position_drive_speed_m_s: commanded
    faster, the flange falls behind at that speed, and the sensor reads the payload only."""
    c = ContactCell(tool_geometry=ONE_PEG, config=STIFF)
    try:
        worst_f, worst_lag, speed = _cruise(c, 0.2)
        assert worst_f < 0.05, worst_f
        assert speed == pytest.approx(STIFF.position_drive_speed_m_s, rel=0.01)
        assert worst_lag > 0.01  # behind the command
    finally:
        c.close()


@pytest.mark.slow
def test_aligned_within_clearance_inserts_without_force(cell):
    rng = np.random.default_rng(1)
    for ep in range(N_EP):
        off = rng.uniform(0.0, 0.05e-3)
        az = rng.uniform(0, 2 * np.pi)
        r = insertion_probe(cell, tilt_rad=0.0, offset_m=off, direction_rad=az,
                            fast_until_depth_m=0.012, hold_s=0.02)
        assert r.finite, ep
        assert r.final_depth_m > 0.0118, (ep, r)
        assert r.peak_normal_force_n < 0.5, (ep, r)
        assert np.allclose(r.final_wrench_ft, cell.payload_weight_ft(), atol=0.02), (ep, r)


@pytest.mark.slow
@pytest.mark.parametrize("tilt_deg", [1.0, 2.0])
def test_tilt_touches_at_predicted_depth_then_jams(cell, tilt_deg):
    rng = np.random.default_rng(int(tilt_deg * 10))
    th = math.radians(tilt_deg)
    for ep in range(N_EP):
        off = rng.uniform(0.0, 0.05e-3)
        az = rng.uniform(0, 2 * np.pi)
        h1 = GEOM.first_contact_depth_m(th, off)
        h2 = GEOM.wedge_depth_m(th)
        r = insertion_probe(cell, tilt_rad=th, offset_m=off, direction_rad=az,
                            fast_until_depth_m=h1 - 1.5e-3, target_depth_m=h2 + 2.5e-3)
        assert r.finite, ep
        assert abs(r.first_contact_depth_m - h1) < 1.0e-3, (ep, h1, r)
        # jammed: short of the free 12 mm, within the wedge depth + 1.5 mm, no progress while
        # the drive keeps pushing, and the force rose far above the payload weight
        assert r.final_depth_m < h2 + 1.5e-3, (ep, h2, r)
        assert r.final_depth_m - r.depth_before_hold_m < 0.1e-3, (ep, r)
        assert r.final_force_rise_n > 20.0, (ep, r)
        assert r.max_penetration_m < 0.05e-3, (ep, r)


@pytest.mark.slow
@pytest.mark.parametrize("offset_mm", [0.5, 1.0])
def test_offset_beyond_clearance_is_blocked_at_surface(cell, offset_mm):
    rng = np.random.default_rng(int(offset_mm * 100))
    for ep in range(N_EP):
        az = rng.uniform(0, 2 * np.pi)
        r = insertion_probe(cell, tilt_rad=0.0, offset_m=offset_mm * 1e-3, direction_rad=az,
                            target_depth_m=0.002, hold_s=0.03)
        assert r.finite, ep
        assert r.final_depth_m < 0.02e-3, (ep, r)  # no sinking over a rounded edge
        assert r.max_penetration_m < 0.02e-3, (ep, r)  # no tunnelling
        assert r.final_wrench_ft[2] < -30.0, (ep, r)  # the 40 N push shows as -Fz
        assert r.max_speed_m_s < 0.1, (ep, r)


@pytest.mark.parametrize("offset_mm", [21.0, 30.0])
def test_a_peg_far_from_every_hole_lands_on_the_face(cell, offset_mm):
    """Outside the holes' rings of wall boxes the tool face is a floor of boxes whose top lies
    FACE_RECESS_M below the rings' (before it, such a peg fell through the tool)."""
    rng = np.random.default_rng(int(offset_mm))
    for ep in range(10):
        az = rng.uniform(0, 2 * np.pi)
        r = insertion_probe(cell, tilt_rad=0.0, offset_m=offset_mm * 1e-3, direction_rad=az,
                            target_depth_m=0.002, hold_s=0.03)
        assert r.finite, ep
        assert FACE_RECESS_M - 0.02e-3 < r.final_depth_m < FACE_RECESS_M + 0.02e-3, (ep, r)
        assert r.max_penetration_m < FACE_RECESS_M + 0.02e-3, (ep, r)
        assert r.final_wrench_ft[2] < -30.0, (ep, r)  # the 40 N push shows as -Fz


@pytest.mark.parametrize("direction_deg", [0.0, 45.0, 68.8, 90.0])
def test_a_peg_driven_sideways_into_the_tool_stops_at_its_side(direction_deg):
    """The face strips are blocks down to the holes' depth, so their ends are the tool's side
    there too: a peg 5 mm below the face top, driven towards the axis from 65 mm out, stops
    with its surface at the face radius (45 mm)."""
    c = ContactCell(tool_geometry=ONE_PEG)
    try:
        G = c.goal_flange_pose_cell(0)  # mated: the one peg on the hole's axis, the tool's centre
        L = c.geometry.peg_length_m
        a = math.radians(direction_deg)
        u = np.array([math.cos(a), math.sin(a), 0.0])

        def pose(r):
            T = G.copy()
            T[:3, 3] = G[:3, 3] - G[:3, 2] * (L - 0.005) + u * r
            return T

        c.reset_flange(pose(0.065), frame="cell")
        for k in range(1, 151):  # 30 mm inwards in 0.3 s
            c.set_flange_command(pose(0.065 - 0.03 * k / 150), frame="cell")
            w = c.step_physics(2)
        r = float((c.flange_pose_cell()[:3, 3] - G[:3, 3]) @ u)
        edge = GEOM.face_radius_m + GEOM.peg_diameter_m / 2
        assert edge - 0.0005 < r < edge + 0.0015, r
        assert np.linalg.norm(w[:2]) > 20.0, w  # pushing against the side
    finally:
        c.close()


def test_face_boxes_cover_the_face_outside_the_rings_and_never_reach_into_them():
    holes = [(0.03, 0.0), (-0.015, 0.026), (-0.015, -0.026)]
    boxes = face_boxes(GEOM, holes)
    Ro = GEOM.wall_outer_radius_m
    for b in boxes:
        (hx, hy, hz), (cx, cy, cz) = b.half_extents_m, b.center_m
        assert cz + hz == pytest.approx(-FACE_RECESS_M) and cz - hz == pytest.approx(-GEOM.hole_depth_m)
        for px, py in holes:  # the box's nearest point to each hole axis lies outside its ring
            assert math.hypot(max(abs(px - cx) - hx, 0.0), max(abs(py - cy) - hy, 0.0)) >= Ro - 1e-9
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.045, 0.045, (20000, 2))
    r = np.hypot(pts[:, 0], pts[:, 1])
    d_ring = np.min([np.hypot(pts[:, 0] - px, pts[:, 1] - py) for px, py in holes], axis=0)
    face = (r < 0.0425) & (d_ring > Ro + FACE_ROW_M + 0.0005)  # away from the rim and the slivers
    inside = np.zeros(len(pts), dtype=bool)
    for b in boxes:
        (hx, hy, _), (cx, cy, _) = b.half_extents_m, b.center_m
        inside |= (np.abs(pts[:, 0] - cx) <= hx) & (np.abs(pts[:, 1] - cy) <= hy)
    assert face.sum() > 5000 and np.all(inside[face])
    assert face_boxes(dataclasses.replace(GEOM, face_radius_m=0.0), holes) == []


@pytest.mark.slow
@pytest.mark.parametrize("action", [0.0, 0.5, 1.0])
def test_admittance_on_stiff_face_is_stable_over_k_range(action):
    """Flange face pushed onto the tool face (aligned pegs inside) by the admittance controller,
    reference 3 mm below the seat: the force settles at K*3 mm, with no growing oscillation."""
    from pdlor.control.admittance import AdmittanceConfig, AdmittanceController
    from pdlor.control.wrench import WrenchProcessor, WrenchProcessorConfig

    cell = ContactCell(tool_geometry=ONE_PEG)
    try:
        G = cell.goal_flange_pose_cell(0)
        T0 = G.copy()
        T0[2, 3] += 0.0005
        cell.reset_flange(T0, "cell")
        ctrl = AdmittanceController(AdmittanceConfig())
        T_ref = G.copy()
        T_ref[2, 3] -= 0.003
        ctrl.reset(T0)
        ctrl.set_reference(T_ref)
        ctrl.set_stiffness_action(np.full(6, action))
        wp = WrenchProcessor(WrenchProcessorConfig(
            payload_mass_kg=cell.cfg.payload_mass_kg, payload_com_ft_m=tuple(cell._com_link_m),
            ctrl_position_ft_m=(0.0, 0.0, -cell.ft_in_flange_m)))
        fz = []
        for _ in range(600):  # 1.2 s at 2 ms (at K_min and the 400 N*s/m floor the 0.5 mm gap
            # closes at ~0.6 s: in 0.8 s the contact began in the window checked for growth)
            we = wp.process(cell.wrench_ft, cell.ft_pose_b()[:3, :3], 0.002)
            cell.set_flange_command(ctrl.update(we, 0.002), "cell")
            cell.step_physics(4)
            fz.append(we[2])
        fz = np.asarray(fz)
        k_z = ctrl.stiffness[2]
        expected = k_z * 0.003
        late, mid = fz[-100:], fz[-200:-100]
        assert np.all(np.isfinite(fz))
        assert late.std() <= max(mid.std(), 0.05) * 1.05 + 1e-6  # not growing
        assert late.std() < 0.5
        if k_z * 0.003 > 1.0:  # settled at the spring force (low K is still creeping)
            assert late.mean() == pytest.approx(expected, rel=0.15)
        assert np.max(np.abs(fz)) < 100.0
    finally:
        cell.close()


def test_tools_on_rack_and_flange_pose_roundtrip():
    tools = [ToolSpec((0.0, 0.0, 0.0)), ToolSpec((0.2, 0.0, 0.0), yaw_rad=0.3)]
    T_base_cell = np.eye(4)
    T_base_cell[:3, 3] = (0.6, -0.2, 0.1)
    cell = ContactCell(tools=tools, T_base_cell=T_base_cell)
    try:
        assert cell.n_pegs == 3
        G = cell.goal_flange_pose_b(1)
        T = G.copy()
        T[2, 3] += 0.001  # pegs 13.4 mm inside tool 1's holes
        cell.reset_flange(T, "base")
        assert np.allclose(cell.flange_pose_b(), T, atol=1e-9)
        d = cell.peg_depths_m(1)
        assert np.allclose(d, 0.0134, atol=1e-6)
        assert np.allclose(cell.peg_offsets_m(1), 0.0, atol=1e-6)
        w = cell.step(T, 0.01)  # host interface: 20 physics steps, contact wrench only
        assert np.allclose(w, 0.0, atol=0.05)
        T_press = T.copy()
        T_press[2, 3] -= 0.0015  # 0.5 mm into the face: the spring drive pushes ~100 N
        for _ in range(50):
            w = cell.step(T_press, 0.002)
        assert w[2] < -20.0  # the face pushes the tool back (-z of the sensor)
        with pytest.raises(ValueError):
            cell.step(np.full((4, 4), np.nan), 0.001)
    finally:
        cell.close()
