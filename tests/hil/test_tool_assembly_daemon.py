"""``ToolAssemblyEnv(backend="daemon")``: the task through a lockstep ``pdlor daemon`` (a
subprocess on a free loopback port, real Zenoh) whose simulated world hosts the contact cell.

Measured on the development machine (seed 1, single-tool, 2 mm / 2 deg hand-off error, fixed
action (0.1, 0.1, 0.3, 0, 0, 0), first 55 steps, default arm_limits_scale 10, damping floor 300
N*s/m): Fz traces of the two backends differ by at most 0.83 N (at the first impact, step 9) and
by 0.13 N on average while the force builds up to ~24 N; the daemon's peg depth (forward
kinematics of the arm) is up to 0.12 mm deeper than the in-process one (the cell's 2e5 N/m drive
spring). Multi-tool at 10 ticks per query (seed 4, 40 steps): at most 4.6 N (the first impact,
sampled at another phase), then 0.40 N on average. The tolerances below are about twice that.
(With the former floor of 150 N*s/m the first impact differed by 5.4 N and the mean by 0.5 N.)"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils import env_checker as ec
from gymnasium.utils.passive_env_checker import env_reset_passive_checker, env_step_passive_checker

from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv

pytestmark = [pytest.mark.hil, pytest.mark.slow]

LOW = np.array([0.1, 0.1, 0.3, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def denv():
    e = ToolAssemblyEnv(task="single-tool", backend="daemon")
    yield e
    e.close()


def _run(env, seed, action, n):
    obs, _ = env.reset(seed=seed)
    obs0 = obs
    fz, depth, infos = [], [], []
    for _ in range(n):
        obs, r, term, trunc, info = env.step(action)
        fz.append(obs["observation"][8] * env.cfg.force_limit_n)
        depth.append(float(np.max(info["peg_depths_m"])))
        infos.append((r, term, trunc, info))
        if term or trunc:
            break
    return obs0, np.array(fz), np.array(depth), infos


def test_env_checker_spaces_and_reward_consistency(denv):
    """gymnasium's check_env in full (its step determinism compares info exactly), spaces,
    reward consistency."""
    ec.check_env(denv, skip_render_check=True)
    env_reset_passive_checker(denv, seed=3)
    env_step_passive_checker(denv, denv.action_space.sample())
    obs, info = denv.reset(seed=5)
    assert denv.observation_space.contains(obs)
    obs2, r, term, trunc, info = denv.step(denv.action_space.sample())
    assert denv.observation_space.contains(obs2)
    assert r == float(denv.compute_reward(obs2["achieved_goal"], obs2["desired_goal"], info))
    assert info["peg_depths_m"].shape == (3,)


def test_a_seeded_episode_replays_bit_for_bit_after_others(denv):
    """The daemon's world reset leaves nothing of the episodes before: the same seed and actions
    give the same observations, rewards and infos exactly, here through first contact (the
    pegs land on the face at ~step 7 and press on it)."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(0.0, 1.0, (25, 6))

    def episode(seed):
        obs, _ = denv.reset(seed=seed)
        out = [obs]
        for a in actions:
            obs, r, term, trunc, info = denv.step(a)
            out.append((obs, r, term, trunc, info))
            if term or trunc:
                break
        return out

    first = episode(1)
    episode(4)  # other episodes, one with other actions, in between
    denv.reset(seed=2)
    for _ in range(10):
        denv.step(LOW)
    again = episode(1)
    assert len(first) == len(again) > 1
    for x, y in zip(first[1:], again[1:], strict=True):
        for k in x[0]:
            assert np.array_equal(x[0][k], y[0][k]), k
        assert x[1:4] == y[1:4]
        assert np.array_equal(x[4]["peg_depths_m"], y[4]["peg_depths_m"])
    assert max(abs(float(o[0]["observation"][8])) for o in first[1:]) > 0.05  # it did touch


def test_a_second_env_on_a_held_daemon_is_refused_at_once(denv):
    """An env attaching to a daemon another connected client steps would be refused at its
    first reset; it is refused when it is made, naming the holder, and the holder goes on."""
    from pdlor.errors import LifecycleError

    denv.reset(seed=0)
    with pytest.raises(LifecycleError, match=f"held by client {denv.backend.robot.client_id:016x}"):
        ToolAssemblyEnv(task="single-tool", backend="daemon", daemon_endpoint=denv.backend.endpoint)
    denv.step(np.full(6, 0.5))


def test_aligned_episode_inserts_through_the_daemon(denv):
    """No hand-off error, fixed low stiffness: the pegs go in; success comes from the daemon's
    joint state (FK peg depths), not from anything the env sets itself."""
    cfg = denv.cfg
    # A daemon someone else started: one client at a time steps a lockstep world, so the env
    # that spawned it lets go of it (closes its client) and this one attaches to it.
    host = ToolAssemblyEnv(task="single-tool", backend="daemon")
    host.backend.robot.close()
    e = ToolAssemblyEnv(task="single-tool", backend="daemon", daemon_endpoint=host.backend.endpoint,
                        handoff_position_error_m=0.0, handoff_orientation_error_rad=0.0)
    try:
        assert e.backend.proc is None  # the running daemon is reused, not spawned
        _, fz, depth, infos = _run(e, 0, LOW, cfg.max_episode_steps)
        r, term, trunc, info = infos[-1]
        assert term and info["is_success"] and not info["failure"], info
        assert len(infos) < cfg.max_episode_steps
        assert np.all(info["peg_depths_m"] > 0.0144 - cfg.success_depth_tolerance_m)
        assert np.all(np.diff(depth) > -1e-5)  # monotonic progress
        assert info["episode_stats"]["peak_f_n"] < 5.0
        assert r == 0.0  # in the goal region
    finally:
        e.close()
        host.close()


def test_seeded_episode_matches_in_process(denv):
    """2 mm / 2 deg hand-off error: the pegs land on the face and the force builds up as the
    reference moves on; the first 55 steps (1.1 s) of both backends agree."""
    N = 55
    inproc = ToolAssemblyEnv(task="single-tool")
    try:
        o_a, fz_a, d_a, inf_a = _run(inproc, 1, LOW, N)
    finally:
        inproc.close()
    o_b, fz_b, d_b, inf_b = _run(denv, 1, LOW, N)
    # same sampled episode: identical goals, start pose within the IK tolerance
    assert np.allclose(o_a["desired_goal"], o_b["desired_goal"], atol=1e-6)
    assert np.allclose(o_a["observation"][:6], o_b["observation"][:6], atol=1e-3)
    assert len(fz_a) == len(fz_b) == N  # neither fails nor succeeds
    diff = np.abs(fz_a - fz_b)
    assert np.max(diff) < 2.0, np.round(fz_a - fz_b, 2)  # the first impact (through the arm)
    assert np.mean(diff) < 0.3, np.round(fz_a - fz_b, 2)
    assert diff[-1] < 1.0
    assert np.min(fz_b) < -15.0  # the pegs press on the face (the force builds up)
    assert np.max(np.abs(d_a - d_b)) < 0.0003
    assert np.max(d_b) < 0.0005  # blocked on the face, like in process
    assert not inf_b[-1][3]["failure"]


def test_batched_ticks_and_multi_tool_frames_match_in_process():
    """multi-tool (the episode's jittered tool is mapped onto the daemon's fixed tool) with one
    query per 9 ticks: same goals and start, similar force build-up; the daemon goes on close()."""
    d = ToolAssemblyEnv(task="multi-tool", backend="daemon", daemon_ticks_per_query=10)
    proc = d.backend.proc
    try:
        inproc = ToolAssemblyEnv(task="multi-tool")
        try:
            o_a, fz_a, _, inf_a = _run(inproc, 4, LOW, 40)
        finally:
            inproc.close()
        o_b, fz_b, _, inf_b = _run(d, 4, LOW, 40)
        assert inf_a[0][3]["tool_index"] == inf_b[0][3]["tool_index"]
        assert np.allclose(o_a["desired_goal"], o_b["desired_goal"], atol=1e-6)
        assert np.abs(o_a["desired_goal"]).max() > 0.05  # the tool really was jittered
        assert np.allclose(o_a["observation"][:6], o_b["observation"][:6], atol=1e-3)
        assert len(fz_a) == len(fz_b) == 40
        # one sample per 9 ticks: the first impact is caught at a different phase; afterwards close
        assert np.max(np.abs(fz_a - fz_b)) < 8.0, np.round(fz_a - fz_b, 2)
        assert np.mean(np.abs(fz_a[5:] - fz_b[5:])) < 1.0, np.round(fz_a - fz_b, 2)
        assert d.backend.stats["queries"] < 3 * d.backend.stats["ticks"] / 10 + 5
    finally:
        d.close()
    assert proc is not None and proc.poll() is not None  # stopped
    assert proc.returncode == 0


def test_face_contact_through_the_daemon_does_not_depend_on_the_query_cadence():
    """One peg on the face beside its hole (seed 1), mid stiffness: through the daemon, one query
    per tick and one per 9 ticks both follow the in-process force build-up. With the former
    damping floor (150 N*s/m, below k_env*dt/2 for the cell's 2e5 N/m drive) the loop through
    the arm was marginal: at 1 tick per query it fell into a 60 Hz limit cycle (9-38 N), at 10 it
    bounced to a 206 N failure at step 37, depending only on when the target poses came."""
    N = 60
    mid = np.full(6, 0.5)
    inproc = ToolAssemblyEnv(task="single-tool", one_peg=True)
    try:
        _, fz_a, _, _ = _run(inproc, 1, mid, N)
    finally:
        inproc.close()
    assert np.min(fz_a) < -25.0  # pressing on the face, the force built up

    def check(env: ToolAssemblyEnv) -> None:
        _, fz_b, _, infos = _run(env, 1, mid, N)
        assert len(fz_b) == N and not infos[-1][3]["failure"], env.backend.ticks_per_query
        # after the first impact: the same smooth build-up, no limit cycle
        assert np.max(np.abs(fz_a[10:] - fz_b[10:])) < 3.0, (env.backend.ticks_per_query, np.round(fz_a - fz_b, 1))

    d1 = ToolAssemblyEnv(task="single-tool", backend="daemon", one_peg=True)
    try:
        check(d1)
        d1.backend.robot.close()  # one client at a time steps the world: d10 takes it over
        d10 = ToolAssemblyEnv(task="single-tool", backend="daemon", one_peg=True,
                              daemon_endpoint=d1.backend.endpoint, daemon_ticks_per_query=10)
        try:
            check(d10)
        finally:
            d10.close()
    finally:
        d1.close()
