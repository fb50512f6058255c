"""The PyBullet robot cell: frames against the kinematics, arm motion, F/T, camera, safety."""

from __future__ import annotations

import math
import threading
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from pdlor.drivers.base import Lifecycle, RobotMode, SafetyMode
from pdlor.errors import ConfigError, LifecycleError, LimitViolation, NotConnectedError, SafetyStop
from pdlor.geometry import Pose, rotation_angle_rad
from pdlor.sim_hardware.world import (
    FRAME_ONLY_LINKS,
    GRAVITY_M_S2,
    SimWorld,
    SimWorldConfig,
    _lean_urdf,
    _origin,
    rpy_matrix,
)


def _payload_mass(cfg: SimWorldConfig) -> float:
    return cfg.ft_body_mass_kg + cfg.flange_mass_kg + len(cfg.tool_geometry.peg_positions_m) * cfg.peg_mass_kg


# ----------------------------------------------------------------------------- frames and time


def test_steps_advance_the_clock_and_pybullet_frames_equal_kinematics(w):
    t0, n0 = w.clock.now_s(), w.steps
    w.step(250)
    assert w.clock.now_s() == pytest.approx(t0 + 250 * 0.001, abs=1e-12)
    assert w.steps == n0 + 250
    rng = np.random.default_rng(3)
    kin = w.kinematics
    for _ in range(5):
        q = rng.uniform(-2.5, 2.5, 6)
        q[2] = rng.uniform(-2.8, 2.8)
        w.reset(q)
        w.step(1)
        q_now, _ = w.joint_state()
        # tool0, ee_link and base are left out of the physics model: answered from their parents
        for link, frame in [("tool0", "tool0"), ("ft_sensor", "ft_sensor"), ("end_flange", "flange"),
                            ("peg0", "peg0"), ("peg2", "peg2"), ("ee_link", "ee_link"), ("base", "base"),
                            ("base_link", "base_link")]:
            T_pb = w.link_pose_b(link)
            T_kin = kin.fk(q_now, frame)
            assert np.linalg.norm(T_pb[:3, 3] - T_kin[:3, 3]) < 1e-6, link
            assert rotation_angle_rad(T_pb[:3, :3], T_kin[:3, :3]) < 1e-6, link
    assert not set(FRAME_ONLY_LINKS) & set(w.link_index)  # the multibody has none of them
    state = w.devices().arm.read()
    assert state.tcp_pose_b.frame == "base" and state.tcp_pose_b.child == "tool0"
    assert np.allclose(state.tcp_pose_b.matrix(), kin.fk(state.q_rad), atol=1e-9)
    assert state.stamp_s == w.clock.now_s()


_CHAIN = """<robot name="r">
  <link name="world"/>
  <joint name="world_joint" type="fixed"><parent link="world"/><child link="a"/></joint>
  <link name="a"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="{kind}"><parent link="a"/><child link="f1"/><origin xyz="0 0 1" rpy="0 0 1.5707963267948966"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <link name="f1"/>
  <joint name="j2" type="fixed"><parent link="f1"/><child link="f2"/><origin xyz="1 0 0"/></joint>
  <link name="f2"/>
  <joint name="j3" type="fixed"><parent link="f2"/><child link="b"/><origin xyz="0 0 0.5" rpy="0.3 0 0"/></joint>
  <link name="b"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
</robot>"""


def test_lean_urdf_hangs_children_on_the_kept_parent_with_the_composed_origin():
    text, frames = _lean_urdf(_CHAIN.format(kind="fixed"), ("world", "f2", "f1"))
    root = ET.fromstring(text)
    assert sorted(el.get("name") for el in root.findall("link")) == ["a", "b"]
    (j,) = root.findall("joint")
    assert j.find("parent").get("link") == "a" and j.find("child").get("link") == "b"
    T_ab = rpy_matrix((0, 0, 1), (0, 0, math.pi / 2)) @ rpy_matrix((1, 0, 0), (0, 0, 0)) @ \
        rpy_matrix((0, 0, 0.5), (0.3, 0, 0))
    np.testing.assert_allclose(_origin(j.find("origin")), T_ab, atol=1e-12)
    # dropped frames are known relative to the kept ancestor, f2 below f1 included
    assert frames["f1"][0] == "a" and frames["f2"][0] == "a"
    np.testing.assert_allclose(frames["f2"][1], rpy_matrix((0, 0, 1), (0, 0, math.pi / 2)) @
                               rpy_matrix((1, 0, 0), (0, 0, 0)), atol=1e-12)
    with pytest.raises(ConfigError, match="not fixed"):
        _lean_urdf(_CHAIN.format(kind="revolute"), ("f1",))
    with pytest.raises(ConfigError, match="mass"):
        _lean_urdf(_CHAIN.format(kind="fixed"), ("a",))
    with pytest.raises(ConfigError, match="root"):
        _lean_urdf(_CHAIN.format(kind="fixed").replace('<child link="a"/>', '<child link="a"/><origin xyz="1 0 0"/>'),
                   ("world",))


def test_home_pose_holds_still_above_the_rack(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    w.step(1000)
    s = arm.read()
    assert np.max(np.abs(s.q_rad - q0)) < 1e-4  # gravity does not make it sag
    poses = w.object_poses_b()
    p_tcp = s.tcp_pose_b.position_m
    p_tool = poses["tool_flange1"][:3, 3]
    assert np.linalg.norm(p_tcp[:2] - p_tool[:2]) < 0.02
    assert p_tcp[2] - p_tool[2] > 0.15
    assert s.tcp_pose_b.matrix()[2, 2] < -0.99  # tool0 z points down


# ----------------------------------------------------------------------------- arm motion


def test_servo_at_500hz_tracks_within_a_milliradian(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    dq = np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.4])
    T = 1.5
    worst_moving = 0.0
    n = int(T / 0.002)
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * k / n)  # smooth from 0 to 1
        target = q0 + s * dq
        arm.servo_joint(target)
        w.step(2)
        if k > 25:
            worst_moving = max(worst_moving, float(np.max(np.abs(arm.read().q_rad - target))))
    w.step(300)
    err = np.max(np.abs(arm.read().q_rad - (q0 + dq)))
    assert err < 1e-3
    # Peak speed 0.42 rad/s: within 1 mrad of the latest target while moving too.
    assert worst_moving < 1e-3
    assert arm.mode == "servo"


def test_servo_step_is_rate_limited_and_settles(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    target = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    arm.servo_joint(target)
    peak = 0.0
    for _ in range(600):
        w.step(1)
        peak = max(peak, float(np.max(np.abs(arm.read().dq_rad_s))))
    assert peak <= arm.limits.dq_max_rad_s[5] * 1.02
    assert np.max(np.abs(arm.read().q_rad - target)) < 1e-3


def test_move_joint_is_synchronised_respects_speed_and_arrives(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    d = np.array([0.6, -0.3, 0.4, 0.2, -0.5, 0.3])
    q1 = q0 + d
    speed, accel = 0.8, 2.0
    arm.move_joint(q1, speed, accel)
    assert arm.is_moving
    peak, steps, fractions = 0.0, 0, []
    while not arm.motion_done and steps < 5000:
        w.step(1)
        steps += 1
        s = arm.read()
        peak = max(peak, float(np.max(np.abs(s.dq_rad_s))))
        if steps == 500:
            fractions = (s.q_rad - q0) / d
    assert np.max(np.abs(arm.read().q_rad - q1)) < 1e-3
    assert peak <= speed * 1.02
    # Trapezoid: 0.6 rad at 0.8 rad/s, 2 rad/s^2 -> 0.6/0.8 + 0.4 = 1.15 s (plus settling).
    assert 1.1 < steps * 0.001 < 1.35
    assert np.ptp(fractions) < 0.01  # all joints the same fraction of the way mid-move


def test_move_pose_goes_in_a_straight_line_to_the_pose(w):
    arm = w.devices().arm
    s0 = arm.read()
    T0 = s0.tcp_pose_b.matrix()
    T1 = T0.copy()
    T1[:3, 3] += [0.10, -0.12, -0.08]
    c, s = math.cos(0.3), math.sin(0.3)
    T1[:3, :3] = T0[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    arm.move_pose(Pose.from_matrix(T1), 0.2, 1.0)
    p0, p1 = T0[:3, 3], T1[:3, 3]
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    dev = 0.0
    for _ in range(4000):
        w.step(1)
        p = arm.read().tcp_pose_b.position_m
        r = p - p0
        dev = max(dev, float(np.linalg.norm(r - np.dot(r, u) * u)))
        if arm.motion_done:
            break
    T = arm.read().tcp_pose_b.matrix()
    assert np.linalg.norm(T[:3, 3] - p1) < 1e-3
    assert rotation_angle_rad(T[:3, :3], T1[:3, :3]) < 1e-3
    assert dev < 1e-3


def test_move_pose_of_the_peg_frame_and_unreachable_pose(w):
    arm = w.devices().arm
    kin = w.kinematics
    q0 = arm.read().q_rad
    T = kin.fk(q0, "peg0")
    T[:3, 3] += [0.0, 0.0, -0.05]
    arm.move_pose(Pose.from_matrix(T, "base", "peg0"), 0.1, 1.0)
    for _ in range(3000):
        w.step(1)
        if arm.motion_done:
            break
    assert np.linalg.norm(kin.fk(arm.read().q_rad, "peg0")[:3, 3] - T[:3, 3]) < 1e-3
    q_before = arm.read().q_rad
    far = Pose(np.array([2.5, 0.0, 0.5]), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(LimitViolation):
        arm.move_pose(far)
    with pytest.raises(LimitViolation):
        arm.move_pose(Pose(np.zeros(3), np.array([0, 0, 0, 1.0]), frame="camera_color_optical"))
    w.step(200)
    assert np.max(np.abs(arm.read().q_rad - q_before)) < 1e-4  # nothing was applied


def test_speed_joint_ramps_and_stop_decelerates(w):
    arm = w.devices().arm
    v = np.array([0.4, 0.0, 0.0, 0.0, 0.0, -0.2])
    arm.speed_joint(v, 2.0)
    w.step(100)  # 0.1 s at 2 rad/s^2: leading joint at 0.2 rad/s
    assert arm.read().dq_rad_s[0] == pytest.approx(0.2, abs=0.01)
    w.step(400)
    assert np.allclose(arm.read().dq_rad_s, v, atol=5e-3)
    arm.stop(4.0)
    steps = 0
    while not arm.motion_done and steps < 2000:
        w.step(1)
        steps += 1
    assert 0.08 < steps * 0.001 < 0.2  # 0.4 rad/s at 4 rad/s^2 = 0.1 s
    q = arm.read().q_rad
    w.step(200)
    assert np.max(np.abs(arm.read().q_rad - q)) < 1e-4


def test_speed_into_a_joint_limit_protective_stops(w):
    arm = w.devices().arm
    q = arm.read().q_rad
    q[2] = 2.9  # elbow limit is +-pi
    w.reset(q)
    arm.speed_joint(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), 5.0)
    w.step(1000)
    s = arm.read()
    assert s.safety_mode is SafetyMode.PROTECTIVE_STOP
    assert s.q_rad[2] <= math.pi + 2e-3
    with pytest.raises(SafetyStop):
        arm.speed_joint(np.zeros(6))


def test_commands_refused_unless_active_and_bad_values_rejected(world):
    world.reset()
    arm = world.devices().arm
    if arm.lifecycle is Lifecycle.ACTIVE:
        arm.deactivate()
    assert arm.read().robot_mode is RobotMode.IDLE
    q = arm.read().q_rad
    for call in (lambda: arm.servo_joint(q), lambda: arm.move_joint(q), lambda: arm.speed_joint(np.zeros(6)),
                 lambda: arm.stop()):
        with pytest.raises(LifecycleError):
            call()
    arm.activate()
    assert arm.read().robot_mode is RobotMode.RUNNING
    bad = q.copy()
    bad[2] = 3.5  # beyond the elbow limit
    with pytest.raises(LimitViolation):
        arm.servo_joint(bad)
    with pytest.raises(LimitViolation):
        arm.move_joint(np.full(6, np.nan))
    with pytest.raises(LimitViolation):
        arm.move_joint(q + 0.1, speed_rad_s=10.0)
    with pytest.raises(LimitViolation):
        arm.speed_joint(np.zeros(5))
    with pytest.raises(LimitViolation):
        arm.speed_joint(np.zeros(6), accel_rad_s2=0.0)
    world.step(100)
    assert np.max(np.abs(arm.read().q_rad - q)) < 1e-4


def test_protective_stop_halts_blocks_and_unlocks(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    q1 = q0 + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    arm.move_joint(q1, 1.0, 2.0)
    w.step(700)  # moving at full speed
    assert abs(arm.read().dq_rad_s[0]) > 0.9
    arm.protective_stop("test: F/T limit")
    w.step(300)  # 1 rad/s at 10 rad/s^2 stops in 0.1 s
    s = arm.read()
    assert s.safety_mode is SafetyMode.PROTECTIVE_STOP
    assert np.max(np.abs(s.dq_rad_s)) < 1e-2
    assert abs(s.q_rad[0] - q1[0]) > 0.2  # did not finish the move
    q_stop = s.q_rad
    w.step(500)
    assert np.max(np.abs(arm.read().q_rad - q_stop)) < 1e-4
    for call in (lambda: arm.move_joint(q1), lambda: arm.servo_joint(q1),
                 lambda: arm.move_pose(arm.read().tcp_pose_b)):
        with pytest.raises(SafetyStop):
            call()
    arm.reset_protective_stop()
    assert arm.read().safety_mode is SafetyMode.NORMAL
    arm.move_joint(q1, 1.0, 2.0)
    w.step(1500)
    assert np.max(np.abs(arm.read().q_rad - q1)) < 1e-3


def test_reset_restores_arm_and_tools(w):
    arm = w.devices().arm
    home = np.asarray(w.config.q_home_rad)
    before = w.object_poses_b()
    arm.move_joint(home + 0.3, 1.0, 3.0)
    T = before["tool_flange0"].copy()
    T[:3, 3] += [0.02, -0.01, 0.0]
    w.set_tool_pose(0, T)
    w.step(800)
    assert np.allclose(w.object_poses_b()["tool_flange0"], T, atol=1e-6)
    assert np.max(np.abs(arm.read().q_rad - home)) > 0.1
    w.reset()
    s = arm.read()
    assert np.allclose(s.q_rad, home, atol=1e-9)
    assert np.allclose(s.dq_rad_s, 0.0)
    assert not arm.is_moving
    after = w.object_poses_b()
    for k in ("tool_flange0", "hole0_1", "rack"):
        assert np.allclose(after[k], before[k], atol=1e-6), k
    w.step(300)
    assert np.max(np.abs(arm.read().q_rad - home)) < 1e-4


def test_a_moved_tool_flange_takes_its_holes_along_in_the_camera(world):
    """Each hole is a visual body of its own (its own segmentation instance): set_tool_pose
    moves it with its flange."""
    world.reset()
    cam = world.devices().camera
    if cam.lifecycle is Lifecycle.UNCONFIGURED:
        cam.configure()

    def centres():
        _, boxes = cam.read_labelled()
        return {b.name: np.array([(b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2]) for b in boxes}

    before = centres()
    T = world.object_poses_b()["tool_flange0"].copy()
    T[:3, 3] += [0.0, 0.03, 0.0]
    world.set_tool_pose(0, T)
    after = centres()
    world.reset()
    shift = after["tool_flange0"] - before["tool_flange0"]
    assert np.linalg.norm(shift) > 5.0  # pixels
    holes = [k for k in before if k.startswith("hole0_") and k in after]
    assert holes
    for k in holes:
        assert np.linalg.norm((after[k] - before[k]) - shift) < 3.0, k
    for k in ("tool_flange1", "hole1_0"):
        assert np.linalg.norm(after[k] - before[k]) < 0.5, k  # the others stay


def test_the_floor_stops_the_tool(w):
    """The floor (a static slab whose top face is z = floor_height_m) holds the pegs up when
    the arm presses them down on it, away from the rack."""
    arm = w.devices().arm
    kin = w.kinematics
    q = arm.read().q_rad
    T = kin.fk(q, "peg0")
    T[:3, 3] = (0.2, -0.6, 0.03)
    arm.move_pose(Pose.from_matrix(T, "base", "peg0"), 0.3, 1.0)
    for _ in range(6000):
        w.step(1)
        if arm.motion_done:
            break
    assert arm.motion_done
    f0 = w.ft_raw_ft()[:3]  # the payload's weight, nothing touching
    T[2, 3] = -0.01  # 1 cm into the floor
    arm.move_pose(Pose.from_matrix(T, "base", "peg0"), 0.01, 0.5)
    z_min = np.inf
    for _ in range(5000):
        w.step(1)
        z_min = min(z_min, kin.fk(arm.read().q_rad, "peg0")[2, 3])
        if arm.motion_done or arm.read().safety_mode is not SafetyMode.NORMAL:
            break
    tips = [kin.fk(arm.read().q_rad, f"peg{j}")[2, 3] for j in range(kin.n_pegs)]
    assert z_min > -0.002 and min(tips) > -0.002  # the pegs rest on it
    assert np.linalg.norm(w.ft_raw_ft()[:3] - f0) > 20.0  # and the sensor feels the floor push back


def test_arm_commands_from_another_thread_while_stepping(w):
    arm = w.devices().arm
    q0 = arm.read().q_rad
    errors: list[BaseException] = []
    stop = threading.Event()

    def rtde_like() -> None:
        try:
            k = 0
            while not stop.is_set():
                arm.servo_joint(q0 + 0.05 * math.sin(k * 0.01))
                arm.read()
                k += 1
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    t = threading.Thread(target=rtde_like)
    t.start()
    for _ in range(200):
        w.step(5)
    stop.set()
    t.join(5)
    assert not errors


# ----------------------------------------------------------------------------- F/T sensor


def test_static_ft_reads_the_payload_weight_in_the_sensor_frame_and_zero_removes_it(w):
    cfg = w.config
    devs = w.devices()
    ft, arm = devs.ft, devs.arm
    if ft.lifecycle is Lifecycle.UNCONFIGURED:
        ft.configure()
    ft._bias = np.zeros(6)  # noqa: SLF001 - start unbiased
    m = _payload_mass(cfg)
    kin = w.kinematics
    g = cfg.tool_geometry
    # Payload centre of mass relative to the sensor frame (z along tool0): sensor half, flange, pegs.
    flange_h = g.flange_offset_m - 2 * g.ft_offset_m
    z_flange = g.flange_offset_m - g.ft_offset_m - flange_h / 2
    z_peg = g.flange_offset_m - g.ft_offset_m + g.peg_length_m / 2
    r_com = np.array([0.0, 0.0, (cfg.ft_body_mass_kg * g.ft_offset_m / 2 + cfg.flange_mass_kg * z_flange
                                 + len(g.peg_positions_m) * cfg.peg_mass_kg * z_peg) / m])
    q = arm.read().q_rad
    for dq5 in (0.0, 0.9):  # tool pointing down, then tilted
        q_test = q.copy()
        q_test[4] += dq5
        q_test[5] += 0.7 * dq5
        w.reset(q_test)
        w.step(300)
        wr = ft.read()
        assert wr.frame == "ft_sensor"
        R = kin.fk(arm.read().q_rad, "ft_sensor")[:3, :3]
        f_expected = R.T @ np.array([0.0, 0.0, -m * GRAVITY_M_S2])  # weight pulls on the sensor
        assert np.linalg.norm(wr.force_n) == pytest.approx(m * GRAVITY_M_S2, rel=1e-3)
        assert np.linalg.norm(wr.force_n - f_expected) < 0.01
        assert np.linalg.norm(wr.torque_nm - np.cross(r_com, f_expected)) < 2e-3
    ft.zero()
    w.step(10)
    assert np.linalg.norm(ft.read().as_array()) < 1e-3
    # After zeroing, tilting back shows only the change of the gravity wrench.
    w.reset(q)
    w.step(300)
    assert np.linalg.norm(ft.read().force_n) > 1.0


def test_the_tool_is_one_link_and_a_lopsided_tool_reads_its_weight_about_its_own_centre():
    """The tool beyond the sensing element (sensor half, end flange, pegs) is one PyBullet link
    with the parts' combined mass and inertia. Pegs off the flange's centre make the inertia
    tensor non-diagonal, and PyBullet turns the link's inertial frame onto the principal axes;
    the static reading is still the tool's weight in the sensor frame, with the moment about
    the centre of mass worked out here from the parts."""
    from dataclasses import replace

    from pdlor.kinematics import ToolGeometry

    pegs = ((0.030, 0.0), (-0.015, 0.020), (-0.010, -0.028))
    cfg = replace(SimWorldConfig(), tool_geometry=ToolGeometry(peg_positions_m=pegs))
    with SimWorld(cfg) as w:
        import pybullet as pb

        # 6 joints + the tool; end_flange and the pegs are frames of the tool link
        assert pb.getNumJoints(w.arm_id, physicsClientId=w.cid) == 7
        assert {"end_flange", "peg0", "peg1", "peg2"}.isdisjoint(w.link_index)
        assert w._ft_R_link_inertial is not None  # noqa: SLF001 - the rotated case is the one tested
        devs = w.devices()
        ft, arm = devs.ft, devs.arm
        ft.configure()
        arm.configure()
        ft._bias = np.zeros(6)  # noqa: SLF001 - unbiased
        g = cfg.tool_geometry
        m = _payload_mass(cfg)
        flange_h = g.flange_offset_m - 2 * g.ft_offset_m
        z_flange = g.flange_offset_m - g.ft_offset_m - flange_h / 2
        z_peg = g.flange_offset_m - g.ft_offset_m + g.peg_length_m / 2
        r_com = (cfg.ft_body_mass_kg * np.array([0.0, 0.0, g.ft_offset_m / 2])
                 + cfg.flange_mass_kg * np.array([0.0, 0.0, z_flange])
                 + sum(cfg.peg_mass_kg * np.array([x, y, z_peg]) for x, y in pegs)) / m
        assert np.hypot(r_com[0], r_com[1]) > 2e-4  # off the axis
        q = np.asarray(cfg.q_home_rad)
        for dq in (np.zeros(6), np.array([0.0, 0.0, 0.0, 0.3, 0.9, 0.6])):
            w.reset(q + dq)
            w.step(300)
            wr = ft.read()
            R = w.kinematics.fk(arm.read().q_rad, "ft_sensor")[:3, :3]
            f_expected = R.T @ np.array([0.0, 0.0, -m * GRAVITY_M_S2])
            assert np.linalg.norm(wr.force_n - f_expected) < 1e-3
            assert np.linalg.norm(wr.torque_nm - np.cross(r_com, f_expected)) < 2e-5
            # the frames of the folded links are where the kinematics puts them
            q_now = arm.read().q_rad
            for name, frame in (("end_flange", "flange"), ("peg1", "peg1"), ("peg2", "peg2")):
                T_pb, T_kin = w.link_pose_b(name), w.kinematics.fk(q_now, frame)
                assert np.linalg.norm(T_pb[:3, 3] - T_kin[:3, 3]) < 1e-6, name
                assert rotation_angle_rad(T_pb[:3, :3], T_kin[:3, :3]) < 1e-6, name


def test_the_camera_sees_the_end_flange_and_each_peg_where_the_arm_holds_them(world):
    """The end flange and the pegs are drawn by visual bodies that follow the tool link: each
    one's box holds the projection of its frame (peg tips, the flange's peg face), and the
    boxes move with the arm."""
    cam = world.devices().camera
    if cam.lifecycle is Lifecycle.UNCONFIGURED:
        cam.configure()
    home = np.asarray(world.config.q_home_rad)
    centres = []
    for dq in (np.zeros(6), np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.5])):
        world.reset(home + dq)
        _, boxes = cam.read_labelled()
        poses = world.object_poses_b()
        tool = {b.name: b for b in boxes if b.name == "end_flange" or b.label == "peg"}
        assert "end_flange" in tool and tool["end_flange"].label == "flange"
        assert sum(1 for b in tool.values() if b.label == "peg") >= 2
        for name, bx in tool.items():
            u, v, _ = world.project_points(poses[name][:3, 3])[0]
            assert bx.x0 - 1 <= u <= bx.x1 + 1 and bx.y0 - 1 <= v <= bx.y1 + 1, (name, bx, u, v)
        b = tool["end_flange"]
        centres.append(np.array([(b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2]))
    assert np.linalg.norm(centres[1] - centres[0]) > 10.0  # pixels: the drawing followed the arm


def test_one_state_request_per_step_gives_what_pybullet_reports_for_joints_and_sensor(w):
    """The world asks PyBullet for the arm joints and the sensor joint in one request per
    physics step: while the arm moves, q, dq and the F/T reading are bit for bit PyBullet's
    own per-joint answers, and a step later they are the new step's."""
    import pybullet as pb

    devs = w.devices()
    ft, arm = devs.ft, devs.arm
    if ft.lifecycle is Lifecycle.UNCONFIGURED:
        ft.configure()
    if ft.lifecycle is not Lifecycle.ACTIVE:
        ft.activate()
    q0 = arm.read().q_rad
    seen = set()
    for k in range(1, 61):
        arm.servo_joint(q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0005 * k, 0.001 * k]))
        w.step(2)
        q, dq = w.joint_state()
        ref = pb.getJointStates(w.arm_id, w.joint_ids, physicsClientId=w.cid)
        assert np.array_equal(q, [s[0] for s in ref]) and np.array_equal(dq, [s[1] for s in ref])
        fx, fy, fz, tx, ty, tz = pb.getJointState(w.arm_id, w.ft_joint, physicsClientId=w.cid)[2]
        cx, cy, cz = w._ft_com_xyz  # noqa: SLF001 - the moment goes to the sensor origin
        fx, fy, fz = -fx, -fy, -fz
        expected = np.array((fx, fy, fz, cy * fz - cz * fy - tx, cz * fx - cx * fz - ty, cx * fy - cy * fx - tz))
        raw = w.ft_raw_ft()
        assert np.array_equal(raw, expected), (k, raw, expected)
        assert np.array_equal(ft.read_array(), ft.read().as_array())  # no noise at the defaults
        seen.add(raw.tobytes())
    assert len(seen) > 50  # the readings changed from step to step: no stale cache


def test_the_ft_reading_right_after_a_reset_is_the_payload_weight_at_the_new_pose(w):
    """PyBullet computes joint reactions only in a step: before one, the sensor would repeat the
    last episode's. A reset's reading is the weight at the new pose, and the physics agrees."""
    cfg = w.config
    devs = w.devices()
    ft, arm = devs.ft, devs.arm
    if ft.lifecycle is Lifecycle.UNCONFIGURED:
        ft.configure()
    ft._bias = np.zeros(6)  # noqa: SLF001 - unbiased
    m = _payload_mass(cfg)
    home = np.asarray(cfg.q_home_rad)
    arm.move_joint(home + np.array([0.0, 0.0, 0.0, 0.3, 0.9, 0.0]), 1.0, 3.0)
    w.step(400)  # the tool tilted, reacting to the move
    before = ft.read().as_array()
    q = home + np.array([0.2, -0.1, 0.2, -0.4, 0.6, 1.1])
    w.reset(q)
    at_reset = ft.read().as_array()
    R = w.kinematics.fk(q, "ft_sensor")[:3, :3]
    f_expected = R.T @ np.array([0.0, 0.0, -m * GRAVITY_M_S2])
    assert np.linalg.norm(at_reset[:3] - f_expected) < 1e-5  # PyBullet link frames: ~1e-7
    assert np.linalg.norm(before[:3] - f_expected) > 1.0  # the stale reading would be far off
    w.step(1)
    assert np.linalg.norm(ft.read().as_array() - at_reset) < 0.01  # PyBullet's, as the drives take the load
    w.step(300)
    assert np.linalg.norm(ft.read().as_array() - at_reset) < 2e-3


def test_motion_after_a_reset_replays_bit_for_bit_whatever_ran_before(w):
    """Servo streams and joint moves time themselves in whole physics steps: after a reset the
    same commands give the same joint states exactly, however long the world ran (the clock
    keeps running, and differences of large clock readings round differently)."""
    arm = w.devices().arm
    home = np.asarray(w.config.q_home_rad)
    dq = np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.4])

    def episode():
        w.reset()
        out = []
        for k in range(1, 151):
            arm.servo_joint(home + (0.5 - 0.5 * math.cos(math.pi * k / 150)) * dq)
            w.step(2)
            out.append(w.joint_state()[0])
        arm.move_joint(home, 0.8, 2.0)
        for _ in range(100):
            w.step(3)
            out.append(w.joint_state()[0])
        return np.array(out)

    first = episode()
    arm.move_joint(home - 0.2, 1.0, 3.0)
    w.step(3777)
    assert w.clock.now_s() > 4.0
    again = episode()
    assert np.max(np.abs(first - home)) > 0.2
    assert np.array_equal(first, again)


class _PushUp:
    """A contact model that pushes back along the flange z once the flange is below a plane."""

    def __init__(self, z_plane_m: float, k_n_m: float) -> None:
        self.z, self.k = z_plane_m, k_n_m
        self.calls = 0
        self.last_T: np.ndarray | None = None

    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray:
        self.calls += 1
        self.last_T = T_base_flange.copy()
        pen = max(0.0, self.z - T_base_flange[2, 3])
        f_b = np.array([0.0, 0.0, -self.k * pen])  # the tool is pushed up, so it pushes the sensor down... in base
        R = T_base_flange[:3, :3]
        return np.concatenate([R.T @ f_b, np.zeros(3)])


def test_contact_model_wrench_is_added_to_the_ft_reading(w):
    devs = w.devices()
    ft, arm = devs.ft, devs.arm
    if ft.lifecycle is Lifecycle.UNCONFIGURED:
        ft.configure()
    w.step(200)
    ft.zero()
    T_fl = w.kinematics.fk(arm.read().q_rad, "flange")
    model = _PushUp(T_fl[2, 3] - 0.01, 2000.0)
    w.set_contact_model(model)
    w.step(100)
    assert model.calls == 100
    assert np.allclose(model.last_T, w.kinematics.fk(arm.read().q_rad, "flange"), atol=1e-9)
    assert np.linalg.norm(ft.read().force_n) < 1e-2  # above the plane: nothing
    T_goal = arm.read().tcp_pose_b.matrix()
    T_goal[2, 3] -= 0.02  # 1 cm below the plane
    arm.move_pose(Pose.from_matrix(T_goal), 0.1, 1.0)
    w.step(800)
    f = ft.read().force_n
    # Flange z points down: pressing 1 cm into a 2 kN/m plane reads +20 N along sensor z.
    assert f[2] == pytest.approx(20.0, abs=0.5)
    w.set_contact_model(None)
    w.step(2)
    assert np.linalg.norm(ft.read().force_n) < 0.5


# ----------------------------------------------------------------------------- camera


def _pixel_depth_on_plane(K, T_cam_plane: np.ndarray, u: int, v: int) -> float:
    """Exact z (camera frame) of the ray through pixel (u, v) hitting the plane z=0 of T_cam_plane."""
    d = np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0])
    n = T_cam_plane[:3, 2]
    p0 = T_cam_plane[:3, 3]
    return float(n @ p0 / (n @ d))


def test_camera_sees_the_rack_with_exact_depth(world):
    world.reset()
    cam = world.devices().camera
    assert cam is not None
    if cam.lifecycle is Lifecycle.UNCONFIGURED:
        cam.configure()
    K = cam.intrinsics
    assert (K.width, K.height) == (640, 480)
    assert 2 * math.degrees(math.atan(K.width / 2 / K.fx)) == pytest.approx(69.0, abs=0.1)
    frame, boxes = cam.read_labelled()
    assert frame.frame == "camera_color_optical" and frame.stamp_s == world.clock.now_s()
    assert frame.depth_m.dtype == np.float32 and frame.color_rgb.shape == (480, 640, 3)
    poses = world.object_poses_b()
    T_cam_b = np.linalg.inv(world.camera_pose_b)
    T_top = poses["tool_flange1"]  # top face, z down into the flange (plane z = 0)
    # A point on the flange top between the holes.
    p = T_top @ np.array([-0.03, 0.0, 0.0, 1.0])
    u, v, z = world.project_points(p[:3])[0]
    ui, vi = int(round(u)), int(round(v))
    expected = _pixel_depth_on_plane(K, T_cam_b @ T_top, ui, vi)
    assert 0.6 < expected < 1.6
    assert frame.depth_m[vi, ui] == pytest.approx(expected, abs=2e-4)
    # Colour there is the flange's orange.
    r, g, b = frame.color_rgb[vi, ui].astype(int)
    assert r > 150 and 50 < g < 160 and b < 60
    labels = {b.label for b in boxes}
    assert labels == {"flange", "peg", "hole", "rack"}
    # Each visible hole's box contains the projection of its centre.
    for bx in boxes:
        if bx.label == "hole":
            hu, hv, _ = world.project_points(poses[bx.name][:3, 3])[0]
            assert bx.x0 - 1 <= hu <= bx.x1 + 1 and bx.y0 - 1 <= hv <= bx.y1 + 1, bx
    n_holes = sum(1 for b in boxes if b.label == "hole")
    assert n_holes == 3 * len(world.config.tools)
    assert frame.sequence + 1 == cam.read().sequence


def test_camera_noise_and_holes_at_320x240():
    cfg = SimWorldConfig(camera_width_px=320, camera_height_px=240, depth_noise_z2_1_m=0.004,
                         depth_hole_fraction=0.1, seed=7)
    with SimWorld(cfg) as w:
        cam = w.devices().camera
        cam.configure()
        K = cam.intrinsics
        assert (K.width, K.height) == (320, 240)
        _, clean, _ = w.render(320, 240)
        f = cam.read()
        valid = clean > 0
        holes = valid & (f.depth_m == 0)
        assert holes.sum() / valid.sum() == pytest.approx(0.1, abs=0.02)
        both = valid & (f.depth_m > 0) & (clean > 0.6) & (clean < 1.2)
        err = (f.depth_m[both] - clean[both]) / (clean[both] ** 2)
        assert np.std(err) == pytest.approx(0.004, rel=0.15)
        assert abs(np.mean(err)) < 5e-4
    with pytest.raises(NotConnectedError):
        w.step()
    w.close()  # idempotent


def test_the_ft_noise_does_not_depend_on_what_the_camera_rendered():
    """Each sensor has its own noise stream: a frame rendered in between leaves the F/T noise
    as it was, and the seed fixes both."""
    cfg = SimWorldConfig(camera_width_px=80, camera_height_px=60, depth_noise_z2_1_m=0.004,
                         ft_noise_force_std_n=0.2, ft_noise_torque_std_nm=0.01, seed=3)
    readings = []
    for render in (False, True):
        with SimWorld(cfg) as w:
            devs = w.devices()
            devs.ft.configure()
            devs.camera.configure()
            r = [devs.ft.raw()]
            if render:
                devs.camera.read()
            r += [devs.ft.raw() for _ in range(3)]
            readings.append(np.array(r))
    assert np.array_equal(readings[0], readings[1])
    assert np.std(readings[0][:, 0]) > 0.01  # the noise is on


# ----------------------------------------------------------------------------- geometry


def test_generated_tool_flange_is_a_closed_surface_with_the_holes_where_the_pegs_are():
    from pdlor.kinematics import ToolGeometry
    from pdlor.sim_hardware.meshes import Mesh, flange_with_holes

    g = ToolGeometry()
    body, holes = flange_with_holes(0.045, 0.025, list(g.peg_positions_m), 0.0065, 0.0186)
    solid = Mesh()
    solid.extend(body)
    for h in holes:
        solid.extend(h)
    V = np.round(np.asarray(solid.vertices) * 1e7).astype(np.int64)
    edges: dict[tuple, int] = {}
    for f in solid.faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            key = tuple(sorted((tuple(V[a]), tuple(V[b]))))
            edges[key] = edges.get(key, 0) + 1
    assert set(edges.values()) == {2}  # watertight: every edge has exactly two triangles
    for (x, y), h in zip(g.peg_positions_m, holes, strict=True):
        P = np.asarray(h.vertices)
        wall = P[np.abs(P[:, 2]) < 1e-12]
        r = np.hypot(wall[:, 0] - x, wall[:, 1] - y)
        assert np.allclose(r, 0.0065, atol=1e-9)
        assert P[:, 2].max() == pytest.approx(0.0186)


def test_rendered_depth_of_the_floor_is_the_exact_ray_plane_distance():
    with SimWorld(SimWorldConfig(camera_width_px=320, camera_height_px=240)) as w:
        K = w.camera_intrinsics()
        _, z, seg = w.render(segmentation=True)
        vs, us = np.nonzero((seg & ((1 << 24) - 1)) == w.floor_id)
        assert len(vs) > 1000
        T = np.linalg.inv(w.camera_pose_b)  # floor plane: z = 0 in base
        n, p0 = T[:3, 2], T[:3, 3]
        d = np.stack([(us - K.cx) / K.fx, (vs - K.cy) / K.fy, np.ones(len(us))], axis=1)
        expected = (n @ p0) / (d @ n)
        assert np.percentile(np.abs(z[vs, us] - expected), 99) < 5e-5
