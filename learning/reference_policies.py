"""Scripted reference policies for ``pdlor/ToolAssembly-v0`` (baselines, not learned).

* :class:`FixedStiffnessPolicy`: constant stiffness action (fixed-gain admittance insertion).
* :class:`ContactSpiralPolicy`: contact detection, force-regulated Archimedean spiral search of
  the admittance reference in the tool plane, drop detection, compliant insertion (classic
  hole search, Chhatpar & Branicky; Kang et al.). The spiral moves the reference through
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


class ContactSpiralPolicy:
    """Scripted insertion: contact detection, force-regulated Archimedean spiral search, drop
    detection, compliant insertion. A baseline that proves the task solvable; it moves the
    admittance reference through ``ToolAssemblyEnv.set_reference_offset``, which is OUTSIDE the
    RL action space (the learned policy only sets the stiffness). It reads only what the robot
    itself has: the F/T observation and ``env.robot_state()`` (its flange pose, admittance
    reference and peg tips by forward kinematics); never the hole's true pose.

    Phases:

    1. **approach**: the env's reference drive brings the pegs down; lateral stiffness high,
       tilt stiffness low (the first peg to touch levels the flange against the face).
    2. **search** (once the pushing force |Fz| exceeds ``contact_force_n``): the reference is
       offset along r = pitch * theta / (2 pi) in the plane normal to the insertion axis at
       tangential speed ``search_speed_m_s`` (out to ``max_radius_m``, then it holds). The
       pressing force is regulated to ``search_force_n`` through K_z = F / lead (lead = how far
       the reference lies beyond the flange along the insertion axis). With three pegs all must
       fall in at once: the hand-off error of the env has no yaw component (its orientation
       error is about a horizontal axis; the tilt is levelled by the face), so an x-y search
       covers the peg pattern; the yaw stiffness is kept high while searching so that friction
       cannot turn the pattern, and low once the pegs are in.
    3. **insert** (once the lowest peg tip is ``drop_m`` below the level where it was blocked
       and the pushing force fell below ``release_fraction`` of the search force):
       the reference offset freezes, lateral and rotational stiffness go to their minimum (the
       holes centre the pegs) and the insertion force is regulated to ``insert_force_n``. If
       after ``retry_after_steps`` the pegs are less than 1 mm in and pushed back, it was a
       false drop: the search resumes where it stopped. The last ``landing_m`` of the
       ``peg_length_m`` stroke run at ``landing_force_n`` (soft landing of the flange face).

    The capture region of a sharp-edged hole with 0.07 mm radial clearance is a disc of 0.07 mm
    radius around the true position, so the pitch must stay below 0.14 mm and the speed low
    enough that the pegs stay over the holes while they drop (about 5-10 ms).
    """

    def __init__(self, pitch_m: float = 0.12e-3, search_speed_m_s: float = 0.02,
                 max_radius_m: float = 2.6e-3, contact_force_n: float = 4.0,
                 search_force_n: float = 10.0, insert_force_n: float = 25.0,
                 drop_m: float = 0.3e-3, release_fraction: float = 0.5,
                 retry_after_steps: int = 3, landing_m: float = 3.0e-3,
                 landing_force_n: float = 6.0, peg_length_m: float = 0.0144) -> None:
        if not (0 < pitch_m and 0 < search_speed_m_s and 0 < max_radius_m):
            raise ValueError("pitch_m, search_speed_m_s and max_radius_m must be > 0")
        self.pitch_m = pitch_m
        self.speed = search_speed_m_s
        self.max_radius_m = max_radius_m
        self.contact_force_n = contact_force_n
        self.search_force_n = search_force_n
        self.insert_force_n = insert_force_n
        self.drop_m = drop_m
        self.release_fraction = release_fraction
        self.retry_after_steps = retry_after_steps
        self.landing_m = landing_m
        self.landing_force_n = landing_force_n
        self.peg_length_m = peg_length_m
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self.theta = 0.0
        self.level_m = 0.0
        self.axis = np.array([0.0, 0.0, -1.0])
        self.u = np.array([1.0, 0.0, 0.0])
        self.v = np.array([0.0, 1.0, 0.0])
        self.offset = np.zeros(3)
        self.insert_steps = 0
        self.retries = 0

    @staticmethod
    def _k_action(k: float, axis: int, env: object) -> float:
        adm = env.unwrapped.cfg.admittance  # type: ignore[union-attr]
        lo, hi = adm.k_min[axis], adm.k_max[axis]
        return float(np.clip((k - lo) / (hi - lo), 0.0, 1.0))

    def _kz_for_force(self, force_n: float, st: dict, env: object) -> float:
        lead = float(self.axis @ (st["T_reference"][:3, 3] - st["T_flange"][:3, 3]))
        return self._k_action(force_n / max(lead, 1e-4), 2, env)

    def __call__(self, obs: dict[str, np.ndarray], env: object = None) -> np.ndarray:
        e = env.unwrapped  # type: ignore[union-attr]
        cfg = e.cfg
        st = e.robot_state()
        push_n = -float(obs["observation"][8]) * cfg.force_limit_n  # > 0: the face pushes back
        # depth of the lowest peg tip centre below the start, along gravity (the rack's tool
        # faces are level; levelling a tilted flange on the face moves it by <= r sin(tilt))
        tip_depth = -float(np.min(st["peg_tips"][:, 2]))
        if self.phase == "approach":
            self.axis = st["T_reference"][:3, 2].copy()  # believed insertion direction
            u = np.cross(self.axis, [0.0, 1.0, 0.0])
            if np.linalg.norm(u) < 1e-6:
                u = np.cross(self.axis, [1.0, 0.0, 0.0])
            self.u = u / np.linalg.norm(u)
            self.v = np.cross(self.axis, self.u)
            if push_n <= self.contact_force_n:
                return np.array([1.0, 1.0, 0.5, 0.0, 0.0, 1.0], np.float32)
            self.phase = "search"
            self.level_m = tip_depth
        if self.phase == "insert":
            self.insert_steps += 1
            progress = tip_depth - self.level_m
            if (self.insert_steps >= self.retry_after_steps and progress < 1.0e-3
                    and push_n > 0.5 * self.insert_force_n):
                self.phase = "search"  # a false drop: blocked again, resume the spiral
                self.retries += 1
                self.level_m = tip_depth
        if self.phase == "search":
            # dropped: the lowest tip went below the blocked level and the face let go
            if (tip_depth > self.level_m + self.drop_m
                    and push_n < self.release_fraction * self.search_force_n):
                self.phase = "insert"
                self.insert_steps = 0
            else:
                # the level follows slow drifts (levelling, a slightly tilted face)
                self.level_m = max(self.level_m, min(tip_depth, self.level_m + 0.05e-3))
                r = max(self.pitch_m * self.theta / (2 * math.pi), 0.5 * self.pitch_m)
                if self.pitch_m * self.theta / (2 * math.pi) < self.max_radius_m:
                    self.theta += self.speed * cfg.policy_dt_s / r
                r = min(self.pitch_m * self.theta / (2 * math.pi), self.max_radius_m)
                self.offset = r * (math.cos(self.theta) * self.u + math.sin(self.theta) * self.v)
                e.set_reference_offset(self.offset)
                kz = self._kz_for_force(self.search_force_n, st, env)
                return np.array([1.0, 1.0, kz, 0.0, 0.0, 1.0], np.float32)
        # soft landing: the last ``landing_m`` of the stroke at a low force (the flange face then
        # meets the tool face slowly instead of at ~0.1 m/s, and its pressure levels the flange)
        near_end = tip_depth - self.level_m > self.peg_length_m - self.landing_m
        f = self.landing_force_n if near_end else self.insert_force_n
        kz = self._kz_for_force(f, st, env)
        return np.array([0.0, 0.0, kz, 0.0, 0.0, 0.0], np.float32)


def make_policy(name: str) -> FixedStiffnessPolicy | ContactSpiralPolicy:
    """Named reference policies: 'spiral', 'fixed-low', 'fixed-mid', 'fixed-high'."""
    table = {
        "spiral": lambda: ContactSpiralPolicy(),
        "fixed-low": lambda: FixedStiffnessPolicy((0.1, 0.1, 0.3, 0.0, 0.0, 0.0)),
        "fixed-mid": lambda: FixedStiffnessPolicy((0.5, 0.5, 0.5, 0.5, 0.5, 0.5)),
        "fixed-high": lambda: FixedStiffnessPolicy((1.0, 1.0, 1.0, 1.0, 1.0, 1.0)),
    }
    if name not in table:
        raise ValueError(f"unknown policy {name!r}; known: {sorted(table)}")
    return table[name]()
