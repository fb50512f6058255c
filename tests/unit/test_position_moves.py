"""POSITION mode moves with their own speed and acceleration, over the real UR10 kinematics
and a perfectly tracking arm (the measured state is the previous command): a joint move's
caps (UR ``movej`` v, a), a straight-line move of a frame (UR ``movel``) at its linear speed
and acceleration, checked before it starts, stopped safely when it cannot go on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdlor.control.pipeline import (
    LINEAR_JOINT_SPEED_FRACTION,
    ControlMode,
    ControlPipeline,
    PipelineConfig,
)
from pdlor.control.safety import SafetyConfig
from pdlor.errors import LifecycleError, LimitViolation
from pdlor.geometry import rotation_angle_rad, rotvec_to_matrix

Q0 = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
DT = 0.002


@pytest.fixture
def pipe(ur10) -> ControlPipeline:
    return ControlPipeline(PipelineConfig(), ur10)


def _joint_profile(outs) -> tuple[np.ndarray, np.ndarray]:
    dq = np.array([o.dq_cmd_rad_s for o in outs])
    return dq, np.diff(dq, axis=0) / DT


@pytest.mark.parametrize(("v", "a"), [(0.3, 0.8), (0.6, 3.0)])
def test_a_joint_move_keeps_to_its_speed_and_acceleration(pipe, v, a, track) -> None:
    loop = track(pipe)
    loop.tick()
    goal = Q0 + np.array([0.8, -0.3, 0.4, 0.2, 0.0, -0.5])
    pipe.set_joint_target(goal, speed_rad_s=v, accel_rad_s2=a)
    outs = loop.run(3000)
    dq, ddq = _joint_profile(outs)
    assert np.max(np.abs(dq)) <= v * (1 + 1e-6)
    assert np.max(np.abs(dq)) >= 0.99 * v  # the leading joint (0.8 rad) cruises at v
    assert np.max(np.abs(ddq)) <= a * (1 + 1e-6) + 1e-9
    assert np.allclose(loop.q, goal, atol=1e-9) and np.allclose(loop.dq, 0.0)
    # time synchronised: the joints arrive together, the leading one sets the pace
    moving = np.abs(dq) > 1e-9
    last = [int(np.max(np.nonzero(moving[:, j])[0])) for j in range(6) if moving[:, j].any()]
    assert max(last) - min(last) <= 1


def test_without_caps_a_joint_move_uses_the_smoother_limits_and_a_new_target_drops_the_caps(pipe, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.set_joint_target(Q0 + np.array([1.0, 0, 0, 0, 0, 0]), speed_rad_s=0.2)
    slow = np.max(np.abs(_joint_profile(loop.run(400))[0]))
    assert slow == pytest.approx(0.2, rel=1e-6)
    pipe.set_joint_target(Q0 - np.array([1.0, 0, 0, 0, 0, 0]))  # a servo target: no caps
    fast = np.max(np.abs(_joint_profile(loop.run(1500))[0]))
    assert fast > 1.5  # the base joint's smoother limit is 1.99 rad/s
    assert pipe.smoother.goal_limits == (None, None)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), 5e-324, 1e-9])
def test_bad_joint_move_caps_are_refused_and_nothing_changes(pipe, bad, track) -> None:
    loop = track(pipe)
    loop.tick()
    with pytest.raises(LimitViolation):
        pipe.set_joint_target(Q0 + 0.1, speed_rad_s=bad)
    with pytest.raises(LimitViolation):
        pipe.set_joint_target(Q0 + 0.1, accel_rad_s2=bad)
    loop.run(50)
    assert np.allclose(loop.q, Q0) and pipe.smoother.goal_limits == (None, None)


def _line_check(ur10, outs, frame, p0, p1):
    """Per tick: the frame's distance from the segment p0-p1 and its speed (m, m/s)."""
    P = np.array([ur10.fk(o.q_cmd_rad, frame)[:3, 3] for o in outs])
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    rel = P - p0
    off = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    speed = np.linalg.norm(np.diff(P, axis=0), axis=1) / DT
    return off, speed, P


@pytest.mark.parametrize(("frame", "v", "a"), [("tool0", 0.1, 1.2), ("flange", 0.25, 0.5), ("peg0", 0.05, 2.0)])
def test_a_linear_move_goes_straight_at_its_speed_and_arrives_at_rest(pipe, ur10, frame, v, a, track) -> None:
    loop = track(pipe)
    loop.tick()
    T0 = ur10.fk(Q0, frame)
    T1 = T0.copy()
    T1[:3, 3] += np.array([0.12, -0.08, -0.10])
    q_goal = pipe.move_linear(T1, frame, v, a)
    assert pipe.moving_linear
    L = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    t_min = L / v + v / a  # the trapezoid at exactly v and a
    outs = loop.run(int(t_min / DT) + 400)
    assert all(o.status == "ok" for o in outs)
    off, speed, _ = _line_check(ur10, outs, frame, T0[:3, 3], T1[:3, 3])
    assert np.max(off) < 1e-6  # on the line, to the IK's tolerance
    assert np.max(speed) <= v * (1 + 1e-3) and np.max(speed) >= 0.99 * v
    acc = np.diff(speed) / DT
    assert np.max(np.abs(acc)) <= a * 1.01 and np.max(acc) >= 0.95 * a
    T_end = ur10.fk(loop.q, frame)
    assert np.allclose(T_end[:3, 3], T1[:3, 3], atol=1e-6) and rotation_angle_rad(T_end[:3, :3], T1[:3, :3]) < 1e-5
    assert np.allclose(loop.q, q_goal, atol=1e-5) and np.allclose(loop.dq, 0.0, atol=1e-9)
    assert not pipe.moving_linear
    moving = np.nonzero(speed > 1e-6)[0]
    assert (moving[-1] - moving[0]) * DT == pytest.approx(t_min, abs=0.06)


def test_a_linear_move_turns_within_its_rotation_limits(ur10, track) -> None:
    cfg = PipelineConfig(linear_rot_speed_rad_s=0.5, linear_rot_accel_rad_s2=2.0)
    pipe = ControlPipeline(cfg, ur10)
    loop = track(pipe)
    loop.tick()
    T0 = ur10.fk(Q0, "tool0")
    T1 = T0.copy()
    T1[:3, :3] = T0[:3, :3] @ rotvec_to_matrix(np.array([0.0, 0.0, 1.2]))  # a turn in place
    pipe.move_linear(T1, "tool0", 0.25, 1.2)
    outs = loop.run(1600)
    R = [ur10.fk(o.q_cmd_rad, "tool0")[:3, :3] for o in outs]
    w = np.array([rotation_angle_rad(a, b) for a, b in zip(R[:-1], R[1:], strict=True)]) / DT
    P = np.array([ur10.fk(o.q_cmd_rad, "tool0")[:3, 3] for o in outs])
    assert np.max(np.linalg.norm(P - T0[:3, 3], axis=1)) < 1e-6  # the origin stays put
    assert np.max(w) <= 0.5 * (1 + 1e-3) and np.max(w) >= 0.99 * 0.5
    assert rotation_angle_rad(R[-1], T1[:3, :3]) < 1e-5


def test_a_linear_move_slows_down_where_the_joints_would_exceed_their_limits(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    T0 = ur10.fk(Q0, "tool0")
    T1 = T0.copy()
    T1[:3, 3] += np.array([0.0, 0.0, 0.3])
    pipe.move_linear(T1, "tool0", 5.0, 50.0)  # asks for more than the joints can give
    outs = loop.run(1500)
    dq, _ = _joint_profile(outs)
    vmax = np.asarray(pipe.smoother.cfg.v_max_rad_s)
    assert np.all(np.max(np.abs(dq), axis=0) <= vmax * (LINEAR_JOINT_SPEED_FRACTION + 0.05))
    off, speed, _ = _line_check(ur10, outs, "tool0", T0[:3, 3], T1[:3, 3])
    assert np.max(off) < 1e-6  # still on the line, only slower
    assert np.max(speed) < 1.0
    assert np.allclose(ur10.fk(loop.q, "tool0")[:3, 3], T1[:3, 3], atol=1e-6)


def test_an_unreachable_or_outside_line_is_refused_before_anything_moves(ur10, track) -> None:
    safety = SafetyConfig(workspace_min_b_m=(-1.5, -1.5, 0.05), workspace_max_b_m=(1.5, 1.5, 1.5))
    pipe = ControlPipeline(PipelineConfig(safety=safety), ur10)
    loop = track(pipe)
    loop.tick()
    goal = Q0 + np.array([0.3, 0, 0, 0, 0, 0])
    pipe.set_joint_target(goal, speed_rad_s=0.5)
    loop.run(10)
    T0 = ur10.fk(loop.q, "tool0")
    far = T0.copy()
    far[:3, 3] = (3.0, 0.0, 0.5)  # beyond the arm's reach
    with pytest.raises(LimitViolation, match="unreachable"):
        pipe.move_linear(far, "tool0", 0.1, 1.0)
    low = T0.copy()
    low[2, 3] = 0.0  # below the workspace box's floor
    with pytest.raises(LimitViolation, match="workspace|box"):
        pipe.move_linear(low, "tool0", 0.1, 1.0)
    with pytest.raises(LimitViolation, match="speed_m_s"):
        pipe.move_linear(T0, "tool0", float("nan"), 1.0)
    # the joint move goes on as before
    assert not pipe.moving_linear and pipe.smoother.goal_limits == (0.5, None)
    loop.run(1500)
    assert np.allclose(loop.q, goal, atol=1e-9)
    for frame in ("camera_color_optical", "base", "nope"):
        with pytest.raises(LimitViolation, match="cannot move frame"):
            pipe.move_linear(T0, frame, 0.1, 1.0)
    pipe.select(ControlMode.ADMITTANCE)
    with pytest.raises(LifecycleError):
        pipe.move_linear(T0, "tool0", 0.1, 1.0)


def test_a_linear_move_to_where_the_frame_already_is_holds_still(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    q_goal = pipe.move_linear(ur10.fk(Q0, "flange"), "flange", 0.1, 1.0)
    assert np.allclose(q_goal, Q0, atol=1e-7)
    outs = loop.run(20)
    assert all(o.status == "ok" for o in outs) and not pipe.moving_linear
    assert np.allclose(loop.q, Q0, atol=1e-7) and np.allclose(loop.dq, 0.0, atol=1e-6)


def test_a_protective_stop_ends_a_linear_move_and_a_reset_does_not_resume_it(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    T1 = ur10.fk(Q0, "tool0")
    T1[:3, 3] += np.array([0.0, 0.2, 0.0])
    pipe.move_linear(T1, "tool0", 0.1, 1.0)
    loop.run(200)
    pipe.safety.emergency_stop("test")
    loop.run(100)
    assert not pipe.moving_linear and np.allclose(loop.dq, 0.0)
    assert pipe.reset_safety()
    q_stop = loop.q.copy()
    loop.run(300)
    assert np.allclose(loop.q, q_stop, atol=1e-9)  # holds where it stopped


def test_a_linear_move_started_while_the_arm_moves_joins_the_line(pipe, ur10, track) -> None:
    loop = track(pipe)
    loop.tick()
    pipe.set_joint_target(Q0 + np.array([0.5, 0, 0, 0, 0, 0]))
    loop.run(150)
    assert np.max(np.abs(loop.dq)) > 0.5  # under way
    T0 = ur10.fk(pipe.smoother.position, "tool0")
    T1 = T0.copy()
    T1[:3, 3] += np.array([0.0, 0.0, 0.15])
    pipe.move_linear(T1, "tool0", 0.1, 1.0)
    outs = loop.run(2500)
    _assert_within_smoother_limits(pipe, outs)
    off, _, _ = _line_check(ur10, outs, "tool0", T0[:3, 3], T1[:3, 3])
    assert np.max(off[-1000:]) < 1e-6  # once ruckig has braked the old motion, on the line
    assert np.allclose(ur10.fk(loop.q, "tool0")[:3, 3], T1[:3, 3], atol=1e-6)


def _assert_within_smoother_limits(pipe, outs) -> None:
    q = np.array([o.q_cmd_rad for o in outs])
    c = pipe.smoother.cfg
    assert np.all(np.abs(np.diff(q, axis=0)) <= np.asarray(c.v_max_rad_s) * DT * (1 + 1e-6))
    assert np.all(np.abs(np.diff(q, 2, axis=0)) <= np.asarray(c.a_max_rad_s2) * DT**2 * (1 + 1e-6))


class _IkHole:
    """The UR10's kinematics, except that the IK of a pose whose z lies in (z0, z1) fails (a
    stand-in for an unreachable stretch between the points a linear move checks)."""

    def __init__(self, kin, z0: float, z1: float) -> None:
        self.kin, self.z0, self.z1 = kin, z0, z1

    def fk(self, q, frame="tool0"):
        return self.kin.fk(q, frame)

    def ik(self, T, q0, frame="tool0", **kw):
        r = self.kin.ik(T, q0, frame, **kw)
        if self.z0 < T[2, 3] < self.z1:
            return dataclasses.replace(r, success=False, message="no solution here")
        return r

    def __getattr__(self, name):
        return getattr(self.kin, name)


def test_an_ik_failure_on_the_way_stops_the_arm_on_the_line(ur10, track) -> None:
    z = ur10.fk(Q0, "tool0")[2, 3]
    # the line rises 0.1 m, checked every 5 mm (21 points): the hole lies between two of them
    kin = _IkHole(ur10, z + 0.0413, z + 0.0438)  # the ticks' points lie 0.2 mm apart at 0.1 m/s
    pipe = ControlPipeline(PipelineConfig(), kin)
    loop = track(pipe)
    loop.tick()
    T0 = ur10.fk(Q0, "tool0")
    T1 = T0.copy()
    T1[2, 3] += 0.1
    pipe.move_linear(T1, "tool0", 0.1, 1.0)  # the check passes
    outs = loop.run(2000)
    bad = [o for o in outs if not o.ik_ok]
    assert len(bad) == 1 and bad[0].status.startswith("ik_failed: linear move")
    assert not pipe.moving_linear
    _assert_within_smoother_limits(pipe, outs)
    zs = np.array([ur10.fk(o.q_cmd_rad, "tool0")[2, 3] for o in outs]) - z
    assert np.max(zs) < 0.0413 + 0.003  # it brakes (overshooting by its braking distance)
    assert zs[-1] == pytest.approx(0.0412, abs=1e-6)  # and goes back to the last good point
    off, _, _ = _line_check(ur10, outs, "tool0", T0[:3, 3], T1[:3, 3])
    assert np.max(off) < 1e-4 and np.allclose(loop.dq, 0.0, atol=1e-9)  # braking in joint space: near the line


@pytest.mark.parametrize("speed, accel", [(5e-324, 0.5), (0.1, 5e-324), (1e-9, 1e-9)])
def test_linear_move_limits_below_the_minimum_are_refused(pipe, ur10, track, speed, accel) -> None:
    """5e-324 used to reach ruckig, whose RuckigError came out as an internal error."""
    loop = track(pipe)
    loop.tick()
    T1 = ur10.fk(Q0, "tool0")
    T1[:3, 3] += [0.0, 0.0, 0.05]
    with pytest.raises(LimitViolation, match=">="):
        pipe.move_linear(T1, "tool0", speed, accel)
