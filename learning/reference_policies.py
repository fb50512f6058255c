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

from pdlor.geometry import matrix_to_rotvec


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
    """Scripted insertion: contact detection, levelling on the face, force-regulated Archimedean
    spiral search, drop detection, compliant insertion. A baseline that shows the task can be
    solved; it moves the admittance reference through ``ToolAssemblyEnv.set_reference_offset``,
    which is OUTSIDE the RL action space (the learned policy only sets the stiffness). It reads
    only what the robot itself has: the F/T observation and ``env.robot_state()`` (its flange
    pose, admittance reference and peg tips by forward kinematics), never the hole's true pose.

    Phases:

    1. **approach**: the env's reference drive brings the pegs down (lateral stiffness high,
       tilt stiffness low) until the pushing force |Fz| exceeds ``contact_force_n``.
    2. **level**: pressed with ``level_force_n``, the tilted flange rotates onto the face (the
       hand-off error includes up to 2 degrees of tilt, and a tilted peg cannot enter a 0.07 mm
       clearance hole: it jams at about 4 mm). The reference orientation follows the flange
       each step, so only the contact torque acts; once the flange stops turning (less than
       ``level_rate_rad`` per step) its orientation is taken as the face's ("orientation from
       contact") and kept as the reference orientation with a stiffer tilt from then on.
    3. **search**: the reference is offset along r = pitch * theta / (2 pi) in the plane
       normal to the insertion axis, at tangential speed ``search_speed_m_s`` (angular rate at
       most ``max_rate_rad_s``, out to ``max_radius_m``), with a feed-forward of the lateral
       admittance and of friction so the flange itself follows the spiral. The pressing force
       is regulated to ``search_force_n`` through K_z = F / lead (lead = how far the reference
       lies beyond the flange along the insertion axis). All three pegs must fall in at once:
       the env's hand-off error has no yaw component (its orientation error is a tilt about a
       horizontal axis, levelled in phase 2), so an x-y search covers the peg pattern; the yaw
       stiffness is kept high so friction cannot turn the pattern.
    4. **insert** (once the lowest peg tip is ``drop_m`` below the level where it was
       blocked): the reference offset freezes, the lateral and yaw stiffness go to their
       minimum (the holes centre the pegs), the insertion force is regulated to
       ``insert_force_n``, the last ``landing_m`` of the ``peg_length_m`` stroke at
       ``landing_force_n`` (soft landing of the flange face). If after ``retry_after_steps`` the
       pegs are less than 1 mm in and pushed back, it was a false drop: the search resumes.

    The capture region of a sharp-edged hole with 0.07 mm radial clearance is a disc of 0.07 mm
    radius around the true position, so the pitch must stay below 0.14 mm; the speed is bounded
    by the drop (the pegs must stay over the holes for the 5-10 ms they take to fall in) and by
    the torque limit (a peg caught at a hole edge stops the 2 kg admittance mass: the lateral
    force grows with the search speed, about 25 N at 35 mm/s = 1 N*m at the sensor).
    """

    def __init__(self, pitch_m: float = 0.12e-3, search_speed_m_s: float = 0.02,
                 max_radius_m: float = 2.6e-3, contact_force_n: float = 4.0,
                 search_force_n: float = 10.0,
                 insert_force_n: float = 8.0, drop_m: float = 0.3e-3,
                 retry_after_steps: int = 3, landing_m: float = 4.0e-3,
                 landing_force_n: float = 6.0, peg_length_m: float = 0.0144,
                 max_rate_rad_s: float = 30.0, friction: float = 0.3,
                 settle_steps: int = 3, release_fraction: float = 0.5,
                 tilt_action: float = 0.5, search_tilt_action: float = 1.0) -> None:
        if not (0 < pitch_m and 0 < search_speed_m_s and 0 < max_radius_m):
            raise ValueError("pitch_m, search_speed_m_s and max_radius_m must be > 0")
        self.pitch_m = pitch_m
        self.speed = search_speed_m_s
        self.max_radius_m = max_radius_m
        self.contact_force_n = contact_force_n
        self.search_force_n = search_force_n
        self.insert_force_n = insert_force_n
        self.drop_m = drop_m
        self.retry_after_steps = retry_after_steps
        self.landing_m = landing_m
        self.landing_force_n = landing_force_n
        self.peg_length_m = peg_length_m
        self.max_rate_rad_s = max_rate_rad_s
        self.friction = friction
        self.settle_steps = settle_steps
        self.release_fraction = release_fraction
        self.tilt_action = tilt_action
        self.search_tilt_action = search_tilt_action
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self.theta = 0.0
        self.level_m = 0.0
        self.axis = np.array([0.0, 0.0, -1.0])
        self.u = np.array([1.0, 0.0, 0.0])
        self.v = np.array([0.0, 1.0, 0.0])
        self.offset = np.zeros(3)
        self.rotvec = np.zeros(3)
        self.phase_steps = 0
        self.retries = 0
        self.p_contact = np.zeros(3)
        self.R_start = np.eye(3)
        self.R_prev = np.eye(3)
        self.levelled = False
        self.searched_steps = 0

    @staticmethod
    def _k_action(k: float, axis: int, env: object) -> float:
        adm = env.unwrapped.cfg.admittance  # type: ignore[union-attr]
        lo, hi = adm.k_min[axis], adm.k_max[axis]
        return float(np.clip((k - lo) / (hi - lo), 0.0, 1.0))

    def _kz_for_force(self, force_n: float, st: dict, env: object) -> float:
        lead = float(self.axis @ (st["T_reference"][:3, 3] - st["T_flange"][:3, 3]))
        return self._k_action(force_n / max(lead, 1e-4), 2, env)

    def _spiral_offset(self, cfg: object) -> np.ndarray:
        a = self.pitch_m / (2 * math.pi)  # dr/dtheta
        r = max(a * self.theta, 0.5 * self.pitch_m)
        w = min(self.speed / r, self.max_rate_rad_s) if a * self.theta < self.max_radius_m else 0.0
        self.theta += w * cfg.policy_dt_s  # type: ignore[attr-defined]
        r = min(a * self.theta, self.max_radius_m)
        c, s_ = math.cos(self.theta), math.sin(self.theta)
        radial = c * self.u + s_ * self.v
        tangent = -s_ * self.u + c * self.v
        # feed-forward of the lateral admittance (M x'' + B x' + K x = F): the reference leads
        # the wanted path by (B/K) v + (M/K) a, and by mu F / K against friction (0.6 mm at 10 N
        # and 5000 N/m: more than the pitch, so without it the inner turns are never travelled)
        adm = cfg.admittance  # type: ignore[attr-defined]
        k_lat, m_lat = adm.k_max[0], adm.mass_kg_or_kgm2[0]
        b_lat = max(2 * adm.damping_ratio * math.sqrt(k_lat * m_lat), adm.damping_min[0])
        vel = w * (a * radial + r * tangent)
        acc = w * w * (-r * radial + 2 * a * tangent)
        n_v = float(np.linalg.norm(vel))
        fric = (self.friction * self.search_force_n / k_lat) * (vel / n_v if n_v > 0 else 0.0)
        return r * radial + (b_lat / k_lat) * vel + (m_lat / k_lat) * acc + fric

    def __call__(self, obs: dict[str, np.ndarray], env: object = None) -> np.ndarray:
        e = env.unwrapped  # type: ignore[union-attr]
        cfg = e.cfg
        st = e.robot_state()
        R = st["T_flange"][:3, :3]
        push_n = -float(obs["observation"][8]) * cfg.force_limit_n  # > 0: the face pushes back
        # depth of the lowest peg tip centre, along gravity (the rack's tool faces are level;
        # a tilted flange levelling on the face moves it by at most r sin(tilt) = 0.22 mm)
        tip_depth = -float(np.min(st["peg_tips"][:, 2]))
        self.phase_steps += 1
        if self.phase == "approach":
            self.axis = st["T_reference"][:3, 2].copy()  # believed insertion direction
            u = np.cross(self.axis, [0.0, 1.0, 0.0])
            if np.linalg.norm(u) < 1e-6:
                u = np.cross(self.axis, [1.0, 0.0, 0.0])
            self.u = u / np.linalg.norm(u)
            self.v = np.cross(self.axis, self.u)
            self.R_start = st["T_reference"][:3, :3].copy()
            if push_n <= self.contact_force_n:
                return np.array([1.0, 1.0, 0.5, 0.0, 0.0, 1.0], np.float32)
            self._enter("search")
            self.level_m = tip_depth
        if self.phase == "insert":
            progress = tip_depth - self.level_m
            if (self.phase_steps > self.retry_after_steps and progress < 1.0e-3
                    and push_n > 0.5 * self.insert_force_n):
                self._enter("search")  # a false drop: blocked again, resume the spiral
                self.retries += 1
                self.level_m = tip_depth
        if self.phase == "search":
            # dropped: the lowest tip went below the blocked level, after the flange levelled
            # (or with the face letting go)
            dropped = tip_depth > self.level_m + self.drop_m and (
                self.phase_steps > self.settle_steps
                or push_n < self.release_fraction * self.search_force_n)
            if dropped:
                self._enter("insert")
                # orientation from contact: pressed on the face, the flange lay level on it
                # in the step before; make that the reference orientation (with a stiffer
                # tilt) so that the flange does not turn back to the hand-off tilt on the way in
                self.levelled = self.searched_steps > self.settle_steps
                if not self.levelled:
                    rv = matrix_to_rotvec(self.R_prev @ self.R_start.T)
                    self.levelled = self.searched_steps > 0 and np.linalg.norm(rv) < 0.1
                    if self.levelled:
                        self.rotvec = rv
                        e.set_reference_offset(self.offset, self.rotvec)
            else:
                self.searched_steps += 1
                self.R_prev = R.copy()
                # the level follows slow drifts (levelling, a slightly tilted face)
                self.level_m = max(self.level_m, min(tip_depth, self.level_m + 0.05e-3))
                self.offset = self._spiral_offset(cfg)
                e.set_reference_offset(self.offset, self.rotvec)
                kz = self._kz_for_force(self.search_force_n, st, env)
                # tilt compliant at first (the pressing force levels the flange on the face),
                # then stiff about the level orientation found: friction at the tips must not
                # tilt it (0.5 degree at the softest tilt moves the tips 0.12 mm, beyond the
                # clearance)
                if self.searched_steps == self.settle_steps + 1:
                    self.rotvec = matrix_to_rotvec(R @ self.R_start.T)
                    if np.linalg.norm(self.rotvec) > 0.1:
                        self.rotvec *= 0.1 / np.linalg.norm(self.rotvec)
                tilt = self.search_tilt_action if self.searched_steps > self.settle_steps else 0.0
                return np.array([1.0, 1.0, kz, tilt, tilt, 1.0], np.float32)
        # insert: soft landing over the last ``landing_m`` (the flange face meets the tool face
        # slowly instead of at ~0.1 m/s)
        near_end = tip_depth - self.level_m > self.peg_length_m - self.landing_m
        kz = self._kz_for_force(self.landing_force_n if near_end else self.insert_force_n, st, env)
        # tilt held about the level found on the face on the way in; soft again for the landing,
        # where the flange face meeting the tool face levels it (all pegs to full depth)
        tilt = self.tilt_action if (self.levelled and not near_end) else 0.0
        return np.array([0.0, 0.0, kz, tilt, tilt, 0.0], np.float32)

    def _enter(self, phase: str) -> None:
        self.phase = phase
        self.phase_steps = 0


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
