"""Stable-Baselines3 DDPG + HerReplayBuffer trains on pdlor/ToolAssembly-v0 unchanged."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.slow
def test_ddpg_her_trains_a_few_hundred_steps():
    import gymnasium as gym
    import torch
    from stable_baselines3 import DDPG, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    import pdlor.learning  # noqa: F401

    torch.set_num_threads(1)
    env = gym.make("pdlor/ToolAssembly-v0", task="single-tool", one_peg=True,
                   max_episode_steps=25)
    model = DDPG(
        "MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=100, batch_size=64, buffer_size=5000, train_freq=25, gradient_steps=10,
        action_noise=NormalActionNoise(np.zeros(6), 0.2 * np.ones(6)),
        policy_kwargs={"net_arch": [64, 64]}, seed=0, verbose=0)
    model.learn(total_timesteps=300)
    assert model.num_timesteps >= 300
    assert model.replay_buffer.size() > 0
    a, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert a.shape == (6,) and np.all((a >= 0) & (a <= 1))
    env.close()
