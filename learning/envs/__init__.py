"""Gymnasium environments of pdlor."""

from pdlor.learning.envs.tool_assembly import (
    SparseGoalReward,
    ToolAssemblyConfig,
    ToolAssemblyEnv,
)

__all__ = ["SparseGoalReward", "ToolAssemblyConfig", "ToolAssemblyEnv"]
