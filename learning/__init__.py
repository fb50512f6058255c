"""pdlor.learning: environments, rewards, reference policies, evaluation.

Importing this package registers ``pdlor/ToolAssembly-v0`` with Gymnasium
(``gymnasium.make("pdlor/ToolAssembly-v0", task="single-tool" | "multi-tool")``)."""

import gymnasium as _gym

ENV_ID = "pdlor/ToolAssembly-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="pdlor.learning.envs.tool_assembly:ToolAssemblyEnv",
                  max_episode_steps=None)

__all__ = ["ENV_ID"]
