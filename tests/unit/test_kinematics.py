import numpy as np
import pytest

from pdlor.kinematics import UR10Kinematics, dh_forward


def test_fk_matches_ur_dh_model_over_random_configurations(ur10):
    rng = np.random.default_rng(1)
    qs = [np.zeros(6), np.array([0, -np.pi / 2, 0, -np.pi / 2, 0, 0])] + [
        rng.uniform(ur10.q_min_rad, ur10.q_max_rad) for _ in range(200)
    ]
    for q in qs:
        T_pin = ur10.fk(q, "tool0")
        T_dh = dh_forward(q)
        assert np.abs(T_pin[:3, 3] - T_dh[:3, 3]).max() < 1e-9
        assert np.abs(T_pin[:3, :3] - T_dh[:3, :3]).max() < 1e-9


def test_base_link_is_base_rotated_180_about_z(ur10):
    import pinocchio as pin

    q = np.array([0.3, -1.0, 1.2, -0.5, 0.4, 0.1])
    pin.framesForwardKinematics(ur10.model, ur10.data, q)
    T_world_tool0 = ur10.data.oMf[ur10.model.getFrameId("tool0")].homogeneous
    Rz = np.diag([-1.0, -1.0, 1.0, 1.0])
    assert np.allclose(T_world_tool0, Rz @ dh_forward(q), atol=1e-9)


def test_tool_frames_are_offset_along_tool0_z(ur10):
    q = np.array([0.1, -1.3, 1.6, -1.9, -1.57, 0.2])
    T0 = ur10.fk(q, "tool0")
    for name, off in [("ft_sensor", ur10.tool.ft_offset_m), ("flange", ur10.tool.flange_offset_m)]:
        T = ur10.fk(q, name)
        assert np.allclose(T[:3, :3], T0[:3, :3])
        assert np.allclose(T[:3, 3], T0[:3, 3] + off * T0[:3, 2], atol=1e-12)
    tips = [ur10.fk(q, f"peg{i}")[:3, 3] for i in range(ur10.n_pegs)]
    centroid = np.mean(tips, axis=0)
    depth = ur10.tool.flange_offset_m + ur10.tool.peg_length_m
    assert np.allclose(centroid, T0[:3, 3] + depth * T0[:3, 2], atol=1e-9)


def test_jacobian_matches_finite_differences(ur10):
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        J = ur10.jacobian(q, "peg1")
        dq = 1e-6 * rng.normal(size=6)
        dp = ur10.fk(q + dq, "peg1")[:3, 3] - ur10.fk(q, "peg1")[:3, 3]
        assert np.allclose(dp, J[:3] @ dq, atol=1e-10)


@pytest.mark.parametrize("frame", ["tool0", "peg0", "flange"])
def test_ik_round_trips(ur10, frame):
    rng = np.random.default_rng(3)
    solved = 0
    for _ in range(50):
        q = np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0]) + rng.uniform(-0.5, 0.5, 6)
        T = ur10.fk(q, frame)
        res = ur10.ik(T, q + rng.uniform(-0.1, 0.1, 6), frame)
        assert res.success, res.message
        assert np.allclose(ur10.fk(res.q_rad, frame), T, atol=1e-6)
        solved += 1
    assert solved == 50


def test_ik_reports_unreachable_target(ur10):
    q = np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0])
    T = ur10.fk(q)
    T[:3, 3] = [2.5, 0.0, 0.3]  # beyond the UR10's 1.3 m reach
    res = ur10.ik(T, q)
    assert not res.success
    assert "not converged" in res.message
    assert np.all(res.q_rad >= ur10.q_min_rad) and np.all(res.q_rad <= ur10.q_max_rad)


def test_unknown_frame_is_a_clear_error(ur10):
    from pdlor.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown frame"):
        ur10.fk(np.zeros(6), "gripper")


def test_two_models_are_independent():
    a, b = UR10Kinematics(), UR10Kinematics()
    assert a.data is not b.data


def test_fk_reuses_joint_placements_only_for_the_same_q(ur10):
    """fk keeps the joint placements of the last q it saw (its own workspace): frames at that q
    come out as from a fresh model, a new q (even a view or a float32 copy of the old
    one) or calls of jacobian, ik and pinocchio on ``data`` in between change nothing, and a
    bad q leaves no stale placements behind."""
    import pinocchio as pin

    fresh = UR10Kinematics()
    q1 = np.array([0.1, -1.3, 1.6, -1.9, -1.57, 0.2])
    q2 = q1 + 0.05
    for frame in ("tool0", "ft_sensor", "flange", "peg0"):
        assert np.array_equal(ur10.fk(q1, frame), fresh.fk(q1, frame))
    ur10.jacobian(q2, "flange")
    ur10.ik(ur10.fk(q2, "tool0"), q1)
    pin.forwardKinematics(ur10.model, ur10.data, q2 + 0.3)
    assert np.array_equal(ur10.fk(q1, "flange"), fresh.fk(q1, "flange"))
    assert np.array_equal(ur10.fk(q2, "flange"), fresh.fk(q2, "flange"))
    both = np.stack([q1, q2])
    assert np.array_equal(ur10.fk(both[0], "ft_sensor"), fresh.fk(q1, "ft_sensor"))
    assert np.array_equal(ur10.fk(q2.astype(np.float32), "tool0"), fresh.fk(q2.astype(np.float32), "tool0"))
    with pytest.raises(Exception):  # noqa: B017 - pinocchio's own error type for a wrong size
        ur10.fk(np.zeros(5), "tool0")
    assert np.array_equal(ur10.fk(q1, "tool0"), fresh.fk(q1, "tool0"))
