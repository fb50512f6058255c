"""The simulated arm's motion generators keep the limits they are given: the servo's acceleration
limit on a step target, the protective-stop deceleration at a joint limit, and move_pose's linear
and angular speed caps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pdlor.drivers.base import SafetyMode
from pdlor.geometry import Pose, rotation_angle_rad
from pdlor.sim_hardware.devices import _Servo
from pdlor.sim_hardware.world import SimWorldConfig

DT = 0.001


@pytest.mark.parametrize("step_rad", [0.5, -2.0, 0.01, 1e-4])
def test_a_servo_step_target_is_reached_at_the_acceleration_limit(step_rad):
    """The braking curve is the discrete drive's: the set-point speed never changes by more than
    accel * dt per step, and it stops on the target (the continuous sqrt(2 a e) came in too fast
    and stopped in one step: 90-200 rad/s^2 against 15)."""
    cfg = SimWorldConfig()
    accel = cfg.servo_accel_limit_rad_s2
    dq_max = np.array([2.16, 2.16, 3.15, 3.2, 3.2, 3.2])
    target = np.zeros(6)
    target[0], target[5] = step_rad, -0.7 * step_rad  # two joints, both directions
    s = _Servo(np.zeros(6), np.zeros(6), dq_max, accel, cfg.servo_blend_s, DT)
    s.command(target, 0)
    v_prev, q = np.zeros(6), np.zeros(6)
    worst_dv, worst_over = 0.0, 0.0
    for k in range(3000):
        q, v = (np.asarray(x) for x in s.sample(k, DT))
        worst_dv = max(worst_dv, float(np.max(np.abs(v - v_prev))))
        worst_over = max(worst_over, float(np.max((q - target) * np.sign(target))))
        assert np.all(np.abs(v) <= dq_max)
        v_prev = v
    assert worst_dv <= accel * DT * (1 + 1e-9), worst_dv / DT
    assert worst_over <= 1e-15  # never past the target
    assert np.allclose(q, target, atol=1e-9) and np.allclose(v_prev, 0.0, atol=1e-6)


def _run_into_limit(w, joint: int, q_start: float, dq: np.ndarray, n: int):  # noqa: ANN001, ANN202
    arm = w.devices().arm
    q = np.asarray(w.config.q_home_rad, dtype=np.float64).copy()
    q[joint] = q_start
    w.reset(q)
    w.step(5)
    arm.speed_joint(dq, 20.0)
    tq, tdq, qs, dfs = [], [], [], []
    for _ in range(n):
        w.step(1)
        tq.append(arm.target_q_rad)
        tdq.append(arm.target_dq_rad_s)
        qs.append(w.joint_state()[0])
        dfs.append(float(np.linalg.norm(w.ft_raw_ft()[:3] - w._payload_weight_ft()[:3])))
    return arm, np.array(tq), np.array(tdq), np.array(qs), np.array(dfs)


@pytest.mark.parametrize("v", [1.0, 3.2])
@pytest.mark.parametrize("upper", [True, False])
def test_speed_joint_into_a_joint_limit_stops_at_the_limit_at_the_protective_deceleration(w, v, upper):
    """The stop begins when the braking distance reaches the distance left, so the joint stops
    at its limit (within one step's travel), never past it, at protective_stop_decel_rad_s2
    (noticed only past the limit, the drive stopped in one step: 1000-3200 rad/s^2, 2 mrad past
    the limit and a 128 N jolt in the F/T reading)."""
    kin = w.kinematics
    j = 5
    lim = kin.q_max_rad[j] if upper else kin.q_min_rad[j]
    sgn = 1.0 if upper else -1.0
    # start so far off that the joint cruises at v before it must brake
    a_stop = w.config.protective_stop_decel_rad_s2
    start = lim - sgn * (v * v / 40.0 + v * v / (2 * a_stop) + 0.05)
    dq = np.zeros(6)
    dq[j] = sgn * v
    n = int(1000 * (abs(lim - start) / v + v / a_stop)) + 300
    arm, tq, tdq, qs, dfs = _run_into_limit(w, j, start, dq, n)
    assert arm.safety_mode is SafetyMode.PROTECTIVE_STOP
    assert arm.protective_stop_reason == "joint position limit reached"
    past = sgn * (tq[:, j] - lim)
    assert np.max(past) <= 0.0  # the target never passes the limit
    assert -past[-1] < v * DT + 1e-9  # and stops at it, within one step's travel
    assert np.max(sgn * (qs[:, j] - lim)) < 1e-4  # nor does the joint (drive tracking)
    assert np.max(np.abs(np.diff(tdq[:, j]))) <= max(20.0, a_stop) * DT * (1 + 1e-9)
    i = int(np.argmax(np.diff(np.abs(tdq[:, j])) < 0))  # the stop begins
    assert np.max(np.abs(np.diff(tdq[i:, j]))) <= a_stop * DT * (1 + 1e-9)
    assert np.max(dfs) < 5.0  # no jolt: the payload's inertia at 10 rad/s^2 only


def test_a_slower_joint_running_into_its_limit_stops_the_motion_before_it(w):
    """The stop is synchronised (the fastest joint decelerates at the protective rate, the others
    proportionally), so the joint at its limit brakes more gently than the fastest one: the
    look-ahead uses its own stopping distance."""
    kin = w.kinematics
    dq = np.array([0.0, 0.0, 0.0, 0.0, 0.8, 2.0])  # wrist_2 at 0.8 rad/s runs into its limit
    start = kin.q_max_rad[4] - 0.3
    arm, tq, tdq, qs, _ = _run_into_limit(w, 4, start, dq, 1500)
    assert arm.safety_mode is SafetyMode.PROTECTIVE_STOP
    assert arm.protective_stop_reason == "joint position limit reached"
    assert np.max(tq[:, 4]) <= kin.q_max_rad[4]
    assert kin.q_max_rad[4] - tq[-1, 4] < 0.8 * DT + 1e-9  # at it, within one step's travel
    assert np.max(np.abs(np.diff(tdq, axis=0))) <= 20.0 * DT * (1 + 1e-9)


@pytest.mark.parametrize(("dp_m", "rot_rad", "speed", "accel"), [
    (0.04, 1.0, 0.25, 0.1),  # the translation is slower (triangular), the rotation not
    (0.10, 0.2, 0.25, 10.0),  # the rotation is slower (triangular), the translation not
])
def test_move_pose_keeps_the_linear_and_the_angular_speed_caps(w, dp_m, rot_rad, speed, accel):
    """One path parameter under the tighter of the two caps: neither speed passes its cap (the
    slower one's profile rescaled once drove the other to twice its cap), and the tighter cap
    is reached (the move is not slower than it must be)."""
    arm, kin, cfg = w.devices().arm, w.kinematics, w.config
    q0, _ = w.joint_state()
    T0 = kin.fk(q0, "tool0")
    T1 = T0.copy()
    T1[0, 3] += dp_m
    c, s = math.cos(rot_rad), math.sin(rot_rad)
    T1[:3, :3] = T0[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    arm.move_pose(Pose.from_matrix(T1), speed, accel)
    Ts = [T0]
    while not arm.motion_done and len(Ts) < 5000:
        w.step(1)
        Ts.append(kin.fk(arm.target_q_rad, "tool0"))
    lin = max(float(np.linalg.norm(b[:3, 3] - a[:3, 3])) for a, b in zip(Ts[:-1], Ts[1:], strict=True)) / DT
    ang = max(rotation_angle_rad(a[:3, :3], b[:3, :3]) for a, b in zip(Ts[:-1], Ts[1:], strict=True)) / DT
    w_cap = cfg.move_pose_rot_speed_rad_s
    assert lin <= speed * 1.01, lin
    assert ang <= w_cap * 1.01, ang
    assert max(lin / speed, ang / w_cap) > 0.98, (lin, ang)
    assert np.linalg.norm(kin.fk(w.joint_state()[0], "tool0")[:3, 3] - T1[:3, 3]) < 1e-3
