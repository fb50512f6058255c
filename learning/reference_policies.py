"""Scripted reference policies for ``pdlor/ToolAssembly-v0`` (baselines, not learned).

* :class:`FixedStiffnessPolicy`: constant stiffness action (fixed-gain admittance insertion).
* :class:`SpiralSearchPolicy`: fixed stiffness plus an Archimedean spiral of the admittance
  reference in the tool plane once the pegs are blocked on the face (classic hole search,
  Chhatpar & Branicky). The spiral moves the reference through
  ``ToolAssemblyEnv.set_reference_offset``, which is outside the RL action space: it is a
  scripted baseline, like the paper's PD force controller.

A policy is called as ``action = policy(obs, env)`` after ``policy.reset()`` each episode.
"""

from __future__ import annotations

import math

import numpy as np


class FixedStiffnessPolicy:
    """Always the same 6-D stiffness action in [0, 1]."""

    def __init__(self, action: np.ndarray | tuple[float, ...]) -> None:
        self.action = np.clip(np.asarray(action, dtype=np.float32), 0.0, 1.0)
        if self.action.shape != (6,):
            raise ValueError("action must have 6 values")

    def reset(self) -> None:
        pass

    def __call__(self, obs: dict[str, np.ndarray], env: object = None) -> np.ndarray:
        return self.action.copy()


class SpiralSearchPolicy:
    """Fixed stiffness; once blocked (|Fz| above ``contact_force_n`` and the pegs not deeper
    than ``blocked_depth_m`` below the face, judged from the observation), the reference
    follows r = pitch * theta / (2 pi) at tangential speed ``search_speed_m_s`` out to
    ``max_radius_m``; it freezes as soon as the pegs drop in."""

    def __init__(self, action: tuple[float, ...] = (1.0, 1.0, 0.05, 0.0, 0.0, 0.0),
                 pitch_m: float = 0.0005, search_speed_m_s: float = 0.02,
                 max_radius_m: float = 0.003, contact_force_n: float = 3.0,
                 policy_dt_s: float = 0.02) -> None:
        self.action = np.asarray(action, dtype=np.float32)
        self.pitch_m = pitch_m
        self.speed = search_speed_m_s
        self.max_radius_m = max_radius_m
        self.contact_force_n = contact_force_n
        self.dt = policy_dt_s
        self.reset()

    def reset(self) -> None:
        self.theta = 0.0
        self.searching = False
        self.dropped = False

    def __call__(self, obs: dict[str, np.ndarray], env: object = None) -> np.ndarray:
        o = obs["observation"]
        cfg = env.unwrapped.cfg  # type: ignore[union-attr]
        fz = abs(float(o[8])) * cfg.force_limit_n
        # depth-to-go along z of the base/cell frame from the pose error (flange above goal > 0)
        above_goal_m = float(o[2]) * cfg.obs_position_scale_m
        in_hole = above_goal_m < 0.0144 - 0.0015
        if in_hole:
            self.dropped = True
        if not self.dropped and fz > self.contact_force_n:
            self.searching = True
        if self.searching and not self.dropped:
            r = max(self.pitch_m * self.theta / (2 * math.pi), 1e-4)
            if r < self.max_radius_m:
                self.theta += self.speed * self.dt / r
            r = min(self.pitch_m * self.theta / (2 * math.pi), self.max_radius_m)
            env.unwrapped.set_reference_offset(  # type: ignore[union-attr]
                np.array([r * math.cos(self.theta), r * math.sin(self.theta), 0.0]))
        return self.action.copy()


def make_policy(name: str) -> FixedStiffnessPolicy | SpiralSearchPolicy:
    """Named reference policies: 'spiral', 'fixed-low', 'fixed-mid', 'fixed-high'."""
    table = {
        "spiral": lambda: SpiralSearchPolicy(),
        "fixed-low": lambda: FixedStiffnessPolicy((0.1, 0.1, 0.3, 0.0, 0.0, 0.0)),
        "fixed-mid": lambda: FixedStiffnessPolicy((0.5, 0.5, 0.5, 0.5, 0.5, 0.5)),
        "fixed-high": lambda: FixedStiffnessPolicy((1.0, 1.0, 1.0, 1.0, 1.0, 1.0)),
    }
    if name not in table:
        raise ValueError(f"unknown policy {name!r}; known: {sorted(table)}")
    return table[name]()
