"""pdlor/ToolAssembly-v0: registration, spaces, seeding, termination semantics, HER reward."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import pdlor.learning  # noqa: F401  (registers the env)
from pdlor.errors import LimitViolation
from pdlor.learning.envs.tool_assembly import SparseGoalReward, ToolAssemblyConfig, ToolAssemblyEnv


@pytest.fixture(scope="module")
def env():
    e = gym.make("pdlor/ToolAssembly-v0", task="single-tool", one_peg=True)
    yield e
    e.close()


def test_registered_and_spaces(env):
    assert pdlor.learning.ENV_ID in gym.registry
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert obs["observation"].shape == (12,) and obs["observation"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (6,)
    assert float(env.action_space.low.min()) == 0.0 and float(env.action_space.high.max()) == 1.0


@pytest.mark.slow
def test_gymnasium_and_sb3_env_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check

    e = ToolAssemblyEnv(one_peg=True)
    try:
        check_env(e, skip_render_check=True)
        sb3_check(e, warn=True)
    finally:
        e.close()


def test_seeding_is_reproducible(env):
    a, _ = env.reset(seed=42)
    b, _ = env.reset(seed=42)
    c, _ = env.reset(seed=43)
    for k in a:
        assert np.array_equal(a[k], b[k])
    assert not np.array_equal(a["observation"], c["observation"])


def test_handoff_error_within_configured_bounds(env):
    cfg = env.unwrapped.cfg
    for s in range(10):
        obs, _ = env.reset(seed=s)
        err = obs["observation"]
        dxy = np.linalg.norm(err[:2]) * cfg.obs_position_scale_m
        rot = np.linalg.norm(err[3:6]) * cfg.obs_rotation_scale_rad
        assert dxy <= cfg.handoff_position_error_m + 2 * 0.0144 * math.sin(rot) + 1e-6
        assert rot <= cfg.handoff_orientation_error_rad + 1e-9
        # pegs start above the face, never inside material
        assert np.all(env.unwrapped.backend.cell.peg_depths_m(0) < 0.0)


def test_compute_reward_vectorised_and_consistent():
    cfg = ToolAssemblyConfig()
    r = SparseGoalReward(cfg)
    g = np.zeros((5, 6))
    a = np.zeros((5, 6))
    a[1, 0] = 2 * cfg.goal_position_tolerance_m / cfg.obs_position_scale_m
    a[2, 4] = 2 * cfg.goal_rotation_tolerance_rad / cfg.obs_rotation_scale_rad
    out = r(a, g, [{}] * 5)
    assert out.shape == (5,)
    assert list(out) == [0.0, -1.0, -1.0, 0.0, 0.0]


def test_a_reward_function_sees_each_steps_wrench_in_si_units():
    """The seam for the fuzzy reward: ``reward_fn`` gets (achieved, desired, info), and info
    carries the external wrench at the sensor, unscaled and unclipped, that the observation
    shows divided by the force and torque limits."""
    seen = []

    def reward(achieved, desired, info):  # noqa: ANN001, ANN202
        seen.append(info["wrench_ext_ft"].copy())
        return -float(np.linalg.norm(info["wrench_ext_ft"][:3]))

    e = ToolAssemblyEnv(one_peg=True, reward_fn=reward)
    try:
        e.reset(seed=1)
        for _ in range(30):
            obs, rew, term, trunc, info = e.step(np.full(6, 0.5))
            w = info["wrench_ext_ft"]
            assert w.shape == (6,) and w.dtype == np.float64
            cfg = e.cfg
            assert np.allclose(obs["observation"][6:9], np.clip(w[:3] / cfg.force_limit_n, -10, 10), atol=1e-6)
            assert np.allclose(obs["observation"][9:12], np.clip(w[3:] / cfg.torque_limit_nm, -10, 10), atol=1e-6)
            assert rew == pytest.approx(-np.linalg.norm(w[:3]))
            if term or trunc:
                break
        assert len(seen) >= 20 and max(np.linalg.norm(v[:3]) for v in seen) > 5.0  # it touched
    finally:
        e.close()


@pytest.mark.slow
def test_aligned_episode_succeeds_and_misaligned_truncates_not_terminates():
    # no hand-off error: the fixed-stiffness drive inserts every peg -> terminated with success
    e = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0,
                        handoff_orientation_error_rad=0.0)
    try:
        obs, _ = e.reset(seed=0)
        a = np.array([0.1, 0.1, 0.5, 0.0, 0.0, 0.0], np.float32)
        for _ in range(e.cfg.max_episode_steps):
            obs, rew, term, trunc, info = e.step(a)
            if term or trunc:
                break
        assert term and not trunc and info["is_success"]
        assert rew == 0.0 and e.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == 0.0
        st = info["episode_stats"]
        assert st["success"] == 1.0 and st["peak_abs_fz_n"] < 100.0
        assert np.all(info["peg_depths_m"] > 0.0144 - e.cfg.success_depth_tolerance_m)
    finally:
        e.close()
    # 1.5 mm offset (beyond clearance, no chamfer), 10 steps: blocked, truncated not terminated
    e = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0015,
                        handoff_orientation_error_rad=0.0, max_episode_steps=10)
    try:
        e.reset(seed=3)
        for _ in range(10):
            obs, rew, term, trunc, info = e.step(np.full(6, 0.5, np.float32))
            if term or trunc:
                break
        assert trunc and not term and not info["is_success"] and rew == -1.0
        assert "episode_stats" in info
    finally:
        e.close()


@pytest.mark.slow
def test_force_limit_breach_terminates_as_failure():
    # a very low force limit: the first contact breaches it
    e = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0015,
                        handoff_orientation_error_rad=0.0, force_limit_n=5.0)
    try:
        e.reset(seed=1)
        for _ in range(100):
            _, rew, term, trunc, info = e.step(np.ones(6, np.float32))
            if term or trunc:
                break
        assert term and info["failure"] and not info["is_success"]
    finally:
        e.close()


def test_multi_tool_randomises_tool_and_pose():
    e = ToolAssemblyEnv(task="multi-tool", one_peg=True)
    try:
        seen = set()
        goals = []
        for s in range(8):
            _, info = e.reset(seed=s)
            seen.add(info["tool_index"])
            goals.append(e.backend.T_goal[:3, 3].copy())
        assert len(seen) > 1
        assert np.std(np.asarray(goals)[:, 1]) > 1e-4
    finally:
        e.close()


def test_backend_options_are_validated():
    from pdlor.errors import ConfigError

    with pytest.raises(ConfigError, match="backend"):
        ToolAssemblyEnv(backend="ros")
    with pytest.raises(ConfigError, match="daemon"):
        ToolAssemblyEnv(daemon_endpoint="tcp/127.0.0.1:1")  # in-process backend
    with pytest.raises(ConfigError, match="ticks_per_query"):
        ToolAssemblyEnv(backend="daemon", daemon_ticks_per_query=0)
    with pytest.raises(ConfigError, match="arm_limits_scale"):
        ToolAssemblyEnv(backend="daemon", daemon_arm_limits_scale=0.5)


@pytest.mark.parametrize("task", ["single-tool", "multi-tool"])
def test_daemon_config_is_a_valid_daemon_file_whose_payload_model_matches_the_world(tmp_path, task):
    """The generated daemon config loads with the daemon's own loader; the payload it gives the
    wrench processing is what the world's F/T sensor really carries (static reading, any pose)."""
    from pdlor.daemon import load_config
    from pdlor.learning.envs.daemon_backend import daemon_config_toml
    from pdlor.sim_hardware.world import GRAVITY_M_S2, SimWorld, world_payload_ft

    cfg = ToolAssemblyConfig(task=task)
    path = tmp_path / "d.toml"
    path.write_text(daemon_config_toml(cfg, "envtest", "tcp/127.0.0.1:7999"))
    f = load_config(path)
    assert f.daemon.clock == "lockstep" and f.daemon.robot_id == "envtest" and not f.daemon.camera
    assert f.sim.contact_cell and len(f.sim.tools) == (3 if task == "multi-tool" else 1)
    assert f.pipeline.admittance == cfg.admittance
    assert f.pipeline.safety.force_limit_n > cfg.force_limit_n
    mass, com = world_payload_ft(f.sim)
    assert f.pipeline.wrench.payload_mass_kg == pytest.approx(mass)
    with SimWorld(f.sim) as w:
        q = np.asarray(w.config.q_home_rad) + np.array([0.0, 0.2, -0.3, 0.4, 0.3, 0.5])
        w.reset(q)
        w.step(50)
        R = w.kinematics.fk(w.joint_state()[0], "ft_sensor")[:3, :3]
        g_ft = R.T @ np.array([0.0, 0.0, -mass * GRAVITY_M_S2])
        expect = np.concatenate([g_ft, np.cross(com, g_ft)])
        assert np.allclose(w.ft_raw_ft(), expect, atol=0.02), (w.ft_raw_ft(), expect)


def test_daemon_config_overrides_reach_the_world_and_the_hosted_cell(tmp_path):
    """sim_overrides: scalar [sim] keys, and the hosted cell's own keys under
    contact_cell_config (a nested dict was written as an inline table next to the
    [sim.contact_cell_config] table: invalid TOML); unknown cell keys are refused."""
    from pdlor.daemon import load_config
    from pdlor.errors import ConfigError
    from pdlor.learning.envs.daemon_backend import daemon_config_toml

    cfg = ToolAssemblyConfig()
    path = tmp_path / "d.toml"
    path.write_text(daemon_config_toml(cfg, sim_overrides={
        "joint_position_gain": 0.2, "contact_cell_config": {"friction": 0.1}}))
    f = load_config(path)
    assert f.sim.joint_position_gain == 0.2
    assert f.sim.contact_cell_config.friction == 0.1
    assert f.sim.contact_cell_config.solver_iterations == cfg.solver_iterations  # the task's kept
    path.write_text(daemon_config_toml(cfg, sim_overrides={"contact_cell_config": {"frictoin": 0.1}}))
    with pytest.raises(ConfigError, match="frictoin"):
        load_config(path)
    with pytest.raises(ConfigError, match="must be a table"):
        daemon_config_toml(cfg, sim_overrides={"contact_cell_config": 0.1})


def test_episodes_do_not_depend_on_history():
    """Episode ``seed`` must play out the same whatever ran before it in the same env (PyBullet
    keeps contact caches across a teleport; the cell rebuilds its world on reset)."""
    def run(env, seed, n=30):
        obs, _ = env.reset(seed=seed)
        out = [obs["observation"].copy()]
        for k in range(n):
            a = np.array([1, 1, 0.3, 0, 0, 1] if k < 15 else [0.2, 0.2, 0.3, 0, 0, 0], np.float32)
            obs, *_ = env.step(a)
            out.append(obs["observation"].copy())
        return np.asarray(out)

    fresh = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0008)
    used = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0008)
    try:
        a = run(fresh, 5)
        run(used, 4)
        b = run(used, 5)
        assert np.array_equal(a, b)
    finally:
        fresh.close()
        used.close()


def test_reference_offset_seam_rejects_bad_input_and_applies_nothing(env):
    env.reset(seed=0)
    ref0 = env.unwrapped.robot_state()["T_reference"]
    for bad in (np.array([np.nan, 0, 0]), np.zeros(2), [0.0, 0.0, np.inf]):
        with pytest.raises(LimitViolation):
            env.unwrapped.set_reference_offset(bad)
    with pytest.raises(LimitViolation):
        env.unwrapped.set_reference_offset(np.zeros(3), np.array([0.5, 0.0, 0.0]))  # > 0.2 rad
    assert np.array_equal(env.unwrapped.robot_state()["T_reference"], ref0)
    env.unwrapped.set_reference_offset(np.array([0.001, 0.0, 0.0]))
    ref1 = env.unwrapped.robot_state()["T_reference"]
    assert ref1[0, 3] - ref0[0, 3] == pytest.approx(0.001)


@pytest.mark.slow
def test_scripted_spiral_policy_inserts_three_pegs():
    """The scripted baseline (contact, spiral search, drop detection, compliant insertion) puts
    all three pegs to full depth from a 0.5 mm / 2 degree hand-off error on about half of the
    seeded episodes (13-14 of seeds 0-23), without breaching a limit. Per-episode outcomes are
    chaotic (contact: a rounding change in the controller flips single episodes), so the claim
    is a count over 12 episodes with margin (at least 4), not a seed list. (At the default 2 mm
    error the 2 s episode is too short for the search to cover the disc; see the README's
    insertion tasks section.)"""
    from pdlor.learning.reference_policies import ContactSpiralPolicy

    e = ToolAssemblyEnv(handoff_position_error_m=0.0005)
    try:
        spiral = ContactSpiralPolicy()
        infos = []
        for seed in range(12):
            obs, _ = e.reset(seed=seed)
            spiral.reset()
            while True:
                obs, _, term, trunc, info = e.step(spiral(obs, e))
                if term or trunc:
                    infos.append(info)
                    break
        wins = [i for i in infos if i["is_success"]]
        assert len(wins) >= 4, [i["episode_stats"] for i in infos]
        assert not any(i["failure"] for i in infos)
        for i in wins:
            assert np.all(i["peg_depths_m"] > 0.0144 - e.cfg.success_depth_tolerance_m)
            assert i["episode_stats"]["peak_f_n"] < e.cfg.force_limit_n
            assert i["episode_stats"]["peak_t_nm"] < e.cfg.torque_limit_nm
    finally:
        e.close()


# ---------------------------------------------------------------- found by fuzzing (2026-12-15)


def test_a_peg_that_misses_the_tool_is_not_a_success():
    """A 10 cm hand-off error puts the peg (seed 0) 80 mm from its hole, off the 45 mm tool
    face, and it sinks its full length in free air. Success used to look at depth alone and
    ended this episode as inserted once the peg was 14.4 mm below the face plane."""
    e = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.1, handoff_orientation_error_rad=0.0)
    try:
        e.reset(seed=0)
        for _ in range(e.cfg.max_episode_steps):
            _, rew, term, trunc, info = e.step(np.full(6, 0.2, np.float32))
            if term or trunc:
                break
        assert np.all(info["peg_depths_m"] > 0.0144 - e.cfg.success_depth_tolerance_m)  # deep...
        assert np.all(info["peg_offsets_m"] > 0.045)  # ...but off the tool
        assert not info["is_success"] and trunc and not term and rew == -1.0
    finally:
        e.close()


def test_the_episode_lifecycle_and_actions_are_checked():
    from pdlor.errors import LifecycleError

    e = ToolAssemblyEnv(one_peg=True, handoff_position_error_m=0.0, handoff_orientation_error_rad=0.0,
                        max_episode_steps=2)
    try:
        with pytest.raises(LifecycleError, match="reset"):
            e.step(np.zeros(6, np.float32))  # used to run on an uninitialised episode
        e.reset(seed=0)
        for bad in (np.zeros(5), np.zeros((6, 1)), np.full(6, np.nan), [0.1] * 5 + [np.inf], "abcdef", None):
            with pytest.raises(LimitViolation, match="action"):
                e.step(bad)
        for _ in range(2):
            _, _, term, trunc, _ = e.step(np.full(6, 0.5, np.float32))
        assert trunc or term
        with pytest.raises(LifecycleError, match="ended"):
            e.step(np.full(6, 0.5, np.float32))
        e.reset(seed=1)
        e.step(np.full(6, 0.5, np.float32))  # a reset opens the next one
    finally:
        e.close()


def test_an_absurd_reference_offset_is_refused_and_the_episode_goes_on(env):
    env.reset(seed=0)
    ref0 = env.unwrapped.robot_state()["T_reference"]
    for bad in ([1e200, 0.0, 0.0], [0.2, 0.0, 0.0], "xyz"):
        with pytest.raises(LimitViolation, match="reference offset"):
            env.unwrapped.set_reference_offset(bad)
    assert np.array_equal(env.unwrapped.robot_state()["T_reference"], ref0)
    env.step(np.full(6, 0.5, np.float32))  # used to raise on every later step


def test_task_settings_are_checked():
    from pdlor.errors import ConfigError

    for kw in ({"force_limit_n": math.nan}, {"control_dt_s": 0.0}, {"policy_dt_s": math.inf},
               {"handoff_position_error_m": -1.0}, {"hole_polygon_sides": 0}):
        with pytest.raises(ConfigError):
            ToolAssemblyConfig(**kw)
    with pytest.raises(ConfigError, match="overrides"):
        ToolAssemblyEnv(no_such_setting=1)


def test_reset_options_and_a_closed_env_are_refused():
    from pdlor.errors import ConfigError, LifecycleError

    e = ToolAssemblyEnv(one_peg=True)
    e.reset(seed=0, options={})  # empty is fine (wrappers pass it)
    with pytest.raises(ConfigError, match="no options"):
        e.reset(seed=0, options={"hole_pose": [0, 0, 0]})  # was ignored in silence
    e.close()
    e.close()  # idempotent
    for call in (lambda: e.reset(seed=0), lambda: e.step(np.zeros(6, np.float32)), e.unwrapped.robot_state):
        with pytest.raises(LifecycleError, match="closed"):  # a raw pybullet.error before
            call()


def test_the_step_means_divide_by_the_samples_taken() -> None:
    """They divided by n_ctrl: a step that failed after 3 samples, or the daemon backend
    sampling every 10th tick (2 of 10), reported a fraction of the true mean |Fz| and |Tz|
    (the paper's Table 3 figures)."""
    from pdlor.learning.envs.tool_assembly import StepAccumulator, ToolAssemblyConfig

    cfg = ToolAssemblyConfig(task="single-tool")
    acc = StepAccumulator(cfg)
    for fz, tz in ((4.0, 0.1), (6.0, 0.3)):
        assert not acc.add(np.array([0.0, 0.0, fz, 0.0, 0.0, tz]))
    r = acc.result(np.eye(4), np.zeros(3), 0.0186, np.zeros(3), 0.0065)
    assert r["mean_abs_fz_n"] == pytest.approx(5.0) and r["mean_abs_tz_nm"] == pytest.approx(0.2)
