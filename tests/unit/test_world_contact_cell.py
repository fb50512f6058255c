"""SimWorld hosting the millimetre contact cell (``SimWorldConfig.contact_cell``): the F/T sensor
of the UR10 world reads the cell's contact wrench, and the cell's holes coincide with the world's
tool flanges (the arm drives the cell's flange)."""

from __future__ import annotations

import numpy as np
import pytest

from pdlor.drivers.base import Lifecycle
from pdlor.errors import ConfigError
from pdlor.sim_hardware.contact_cell import StepOnlyModel
from pdlor.sim_hardware.tool_geometry import FACE_RECESS_M
from pdlor.sim_hardware.world import GRAVITY_M_S2, SimWorld, SimWorldConfig

TOOL = 1  # the middle tool flange (home is above it)


@pytest.fixture(scope="module")
def world():
    w = SimWorld(SimWorldConfig(contact_cell=True))
    yield w
    w.close()


def _payload_mass(cfg: SimWorldConfig) -> float:
    return cfg.ft_body_mass_kg + cfg.flange_mass_kg + len(cfg.tool_geometry.peg_positions_m) * cfg.peg_mass_kg


def _q_for_flange(w: SimWorld, T_base_flange: np.ndarray) -> np.ndarray:
    res = w.kinematics.ik(T_base_flange, np.asarray(w.config.q_home_rad), "flange")
    assert res.success, res.message
    return res.q_rad


def _start(w: SimWorld, lateral_m: float, height_m: float) -> np.ndarray:
    """Flange pose with the peg tips ``height_m`` above the tool face, shifted ``lateral_m`` along
    the tool's x (T_base_flange)."""
    T = w.object_poses_b()[f"tool_flange{TOOL}"].copy()  # mated flange pose (z down, into the holes)
    T[:3, 3] -= T[:3, 2] * (w.config.tool_geometry.peg_length_m + height_m)
    T[:3, 3] += T[:3, 0] * lateral_m
    return T


def _active_arm(w: SimWorld):  # noqa: ANN202
    """The world's simulated arm, activated if it is not yet."""
    arm = w.devices().arm
    if arm.lifecycle is not Lifecycle.ACTIVE:
        arm.activate()
    return arm


def _drive_down(w: SimWorld, T0: np.ndarray, depth_m: float, speed_m_s: float = 0.01, hold_s: float = 0.1) -> None:
    """Servo the arm so that the flange descends ``depth_m`` along its z (2 ms servo period)."""
    arm = _active_arm(w)
    q = np.asarray(w.joint_state()[0])
    n = int(round(depth_m / (speed_m_s * 0.002)))
    for k in range(1, n + int(hold_s / 0.002) + 1):
        T = T0.copy()
        T[:3, 3] += T0[:3, 2] * depth_m * min(1.0, k / n)
        q = w.kinematics.ik(T, q, "flange").q_rad
        arm.servo_joint(q)
        w.step(2)


def test_config_flag_builds_an_aligned_cell_and_rejects_a_tilted_rack(world):
    cell = world.hosted_contact_cell
    assert cell is not None and world.contact_model is cell
    poses = world.object_poses_b()
    for i in range(len(world.config.tools)):
        # the cell's mated flange pose of tool i is the world's tool flange frame (z down)
        assert np.allclose(cell.goal_flange_pose_b(i), poses[f"tool_flange{i}"], atol=1e-9)
    with pytest.raises(ConfigError, match="level rack"):
        SimWorldConfig(contact_cell=True, rack_pose_b=((0.45, 0.25, 0.10), (0.05, 0.0, 0.0)))
    assert SimWorldConfig().contact_cell is False


def test_static_reading_is_the_payload_and_pressing_on_the_face_gives_contact_force(world):
    w = world
    T0 = _start(w, lateral_m=0.004, height_m=0.001)  # pegs 4 mm beside the holes: they land on the face
    w.reset(_q_for_flange(w, T0))
    w.step(100)
    ft = w.ft_raw_ft()
    m = _payload_mass(w.config)
    assert np.linalg.norm(ft[:3]) == pytest.approx(m * GRAVITY_M_S2, rel=0.02)
    assert np.linalg.norm(w._contact_wrench_ft[:3]) < 0.05  # no contact yet
    # the cell's flange sits where the arm's flange is
    assert np.linalg.norm(w.hosted_contact_cell.flange_pose_b()[:3, 3] - T0[:3, 3]) < 2e-5
    # press 0.3 mm into the face (the arm goes there; the cell's flange is blocked by the face)
    _drive_down(w, T0, 0.0013)
    c = w._contact_wrench_ft
    f = np.linalg.norm(c[:3])
    assert f > 5.0, c  # drive spring 2e5 N/m x ~0.3 mm, minus the arm's sag
    assert abs(c[2]) > 0.9 * f  # along the flange axis
    depths = w.hosted_contact_cell.peg_depths_m(TOOL)
    assert np.all(depths < 5e-5)  # blocked on the face
    # reset: back home, no contact, the cell rebuilt
    w.reset()
    w.step(20)
    assert np.linalg.norm(w._contact_wrench_ft[:3]) < 0.05


def test_pegs_away_from_every_hole_stop_on_the_face(world):
    """The tool turned 60 degrees: each peg lands 30 mm from the nearest hole, outside its ring
    of wall boxes, on the face's floor of boxes (before it, the pegs sank into the tool with no
    force: the coarse tool collisions are off while the cell is hosted)."""
    w = world
    T0 = _start(w, lateral_m=0.0, height_m=0.001)
    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
    T0[:3, :3] = T0[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    w.reset(_q_for_flange(w, T0))
    w.step(20)
    _drive_down(w, T0, 0.003)  # 2 mm into the face
    cw = w._contact_wrench_ft
    assert np.linalg.norm(cw[:3]) > 20.0, cw
    assert abs(cw[2]) > 0.9 * np.linalg.norm(cw[:3])
    sunk = float((w.hosted_contact_cell.flange_pose_b()[:3, 3] - T0[:3, 3]) @ T0[:3, 2])
    assert 0.0009 < sunk < 0.0011 + FACE_RECESS_M + 1e-4, sunk  # the 1 mm gap, then the face


def test_the_rack_still_stops_the_tool_while_the_cell_is_hosted():
    """The hosted cell replaces the coarse contacts of the tool flanges only: pegs driven onto
    the rack beside them meet it (before, with every coarse tool contact off, they sank into
    the rack with no force)."""
    from pdlor.sim_hardware.world import ToolPlacement

    with SimWorld(SimWorldConfig(contact_cell=True, tools=(ToolPlacement(-0.15),))) as w:
        T_rack = w.T_base_rack
        T0 = np.eye(4)
        T0[:3, :3] = np.diag([1.0, -1.0, -1.0])  # flange z down
        T0[:3, 3] = T_rack[:3, 3] + T_rack[:3, 0] * 0.12  # on the rack, 0.27 m from the tool
        T0[2, 3] += w.config.tool_geometry.peg_length_m + 0.004  # peg tips 4 mm above the top
        w.reset(_q_for_flange(w, T0))
        w.step(20)
        assert np.linalg.norm(w.ft_raw_ft()[:3]) == pytest.approx(_payload_mass(w.config) * GRAVITY_M_S2, rel=0.02)
        _drive_down(w, T0, 0.008)  # 4 mm into the rack
        f = np.linalg.norm(w.ft_raw_ft()[:3] - w._payload_weight_ft()[:3])
        tips_z = [w.link_pose_b(f"peg{j}")[2, 3] for j in range(3)]
        assert f > 20.0, f
        assert min(tips_z) > T_rack[2, 3] - 0.002, tips_z  # stopped at the top, within the margin


def test_aligned_pegs_enter_the_holes_when_the_arm_drives_them(world):
    w = world
    T0 = _start(w, lateral_m=0.0, height_m=0.001)
    w.reset(_q_for_flange(w, T0))
    w.step(20)
    _drive_down(w, T0, 0.009)
    depths = w.hosted_contact_cell.peg_depths_m(TOOL)
    assert np.all(depths > 0.007), depths  # 8 mm commanded below the face
    assert np.linalg.norm(w._contact_wrench_ft[:3]) < 20.0


def test_the_hosted_cell_follows_fast_arm_moves_and_adds_no_force_in_free_space(world):
    """The cell's flange is where the arm's flange is at the arm's own speeds (it once lagged
    behind a 0.2 m/s command rate limit and then jerked to a stop: 29 mm and a 42 N spike), and
    in free space the cell contributes nothing: the arm's sensor already reads its payload's
    inertia (the cell's reading minus its payload's weight added the cell payload's again)."""
    from pdlor.geometry import Pose, rotation_angle_rad

    w = world
    arm = w.devices().arm
    cell, kin = w.hosted_contact_cell, w.kinematics
    home = np.asarray(w.config.q_home_rad)
    T_up = kin.fk(home, "tool0")
    T_up[:3, 3] += [0.25, 0.0, 0.10]  # up and sideways, clear of the tools
    q_wrist = home.copy()
    q_wrist[5] += 1.5  # the flange spinning at 3 rad/s (above the cell's 2 rad/s command limit)
    moves = [lambda: arm.move_pose(Pose.from_matrix(T_up), 0.25, 1.2),
             lambda: arm.move_joint(q_wrist, 3.0, 20.0)]
    for start in moves:
        w.reset()
        _active_arm(w)
        w.step(5)
        start()
        worst_pos = worst_rot = worst_f = 0.0
        for _ in range(2000):
            w.step(1)
            T_arm, T_cell = kin.fk(w.joint_state()[0], "flange"), cell.flange_pose_b()
            worst_pos = max(worst_pos, float(np.linalg.norm(T_cell[:3, 3] - T_arm[:3, 3])))
            worst_rot = max(worst_rot, rotation_angle_rad(T_cell[:3, :3], T_arm[:3, :3]))
            worst_f = max(worst_f, float(np.linalg.norm(w._contact_wrench_ft)))
            if arm.motion_done:
                break
        assert arm.motion_done
        assert worst_pos < 0.5e-3, worst_pos  # one physics step's travel at 0.25 m/s, about
        assert worst_rot < 5e-3, worst_rot  # 3 rad/s: 3 mrad per step
        assert worst_f < 0.02, worst_f


def test_skipping_the_contact_sum_of_unread_steps_changes_nothing_bit_for_bit():
    """``SimWorld.step(2)`` sums the cell's contact points only after its last physics step
    (``ContactCell.advance`` for the first): pressing three pegs on the face, every reading,
    joint state and cell pose is the one of a world whose model sums after every step."""
    worlds = [SimWorld(SimWorldConfig(contact_cell=True)) for _ in range(2)]
    try:
        fast, full = worlds
        bare = StepOnlyModel(full.hosted_contact_cell)
        full.set_contact_model(bare)
        cell = fast.hosted_contact_cell
        sums = []
        contact_sum = cell.contact_wrench_ft
        cell.contact_wrench_ft = lambda: (sums.append(1), contact_sum())[1]
        T0 = _start(fast, lateral_m=0.004, height_m=0.0005)  # pegs land on the face beside the holes
        q0 = _q_for_flange(fast, T0)
        for w in worlds:
            w.reset(q0)
        arms = [_active_arm(w) for w in worlds]
        q = q0.copy()
        n = 300
        peak = 0.0
        for k in range(1, n + 1):
            T = T0.copy()
            T[:3, 3] += T0[:3, 2] * 0.002 * min(1.0, k / 200)  # 1.5 mm into the face, then hold
            q = fast.kinematics.ik(T, q, "flange").q_rad
            for w, arm in zip(worlds, arms, strict=True):
                arm.servo_joint(q)
                w.step(2)
            a, b = fast.ft_raw_ft(), full.ft_raw_ft()
            assert np.array_equal(a, b), (k, a, b)
            assert np.array_equal(fast.joint_state()[0], full.joint_state()[0]), k
            assert np.array_equal(cell.flange_pose_b(), full.hosted_contact_cell.flange_pose_b()), k
            peak = max(peak, float(np.linalg.norm(fast._contact_wrench_ft[:3])))
        assert peak > 10.0, peak  # the pegs pressed on the face: there were contact points to sum
        assert len(sums) == n and bare.steps == 2 * n  # one sum per step(2), against two
    finally:
        for w in worlds:
            w.close()
