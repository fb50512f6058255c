"""Multi-peg-in-hole tool assembly as a Gymnasium goal environment (paper section 4-5).

One episode: the end flange (three pegs by default) starts at the hand-off pose of visual coarse
localisation, pegs ``handoff_height_m`` above the tool's holes, with that localisation's error
(uniform in a ball of ``handoff_position_error_m`` and a random axis rotation up to
``handoff_orientation_error_rad``). Each policy step (``policy_dt_s`` = 20 ms of simulated time)
the agent picks the 6-D admittance stiffness; the admittance controller runs at ``control_dt_s``
(2 ms) and the contact cell at its physics rate (1 ms, 200 solver iterations by default).

Insertion drive (part of the task definition): the admittance reference pose starts at the
hand-off pose and moves along the flange's z axis at ``insertion_speed_m_s`` until it lies
``insertion_overtravel_m`` beyond the *believed* mated pose (true mated pose composed with the
hand-off error), where it stays. With the pegs blocked, K_z times the reference's lead is the
insertion force (at most K_z * overtravel once the reference has arrived); the lateral and
rotational stiffness decide how far contact forces may correct the hand-off error.

Observation (``observation``, 12-D float32, clipped to [-10, 10]):

* [0:3] flange position minus true mated position, base axes, divided by ``obs_position_scale_m``
* [3:6] rotation vector of R_flange R_goal^T (base axes), divided by ``obs_rotation_scale_rad``
* [6:9] external force at the F/T sensor (gravity compensated), ft_sensor axes, / force limit
* [9:12] external torque at the sensor origin, ft_sensor axes, / torque limit

(The pose error uses the true hole pose, as the paper's state and goal do; a real robot only has
its estimate.) ``achieved_goal`` / ``desired_goal`` (6-D) are the flange pose and the true mated
pose relative to the tool's nominal mated pose, same units and scales as [0:6].

Action: Box(0, 1, (6,)): stiffness (x, y, z, rx, ry, rz) mapped linearly to [k_min, k_max] of
:class:`~pdlor.control.admittance.AdmittanceConfig`.

Scripted-baseline seams (NOT part of the RL interface; a learned policy only sets the
stiffness): ``env.set_reference_offset(offset_m, rotvec_rad=None)`` shifts/turns the admittance
reference path, ``env.robot_state()`` gives what the robot itself knows (flange pose, admittance
reference, peg tips by forward kinematics; never the hole pose). The scripted spiral search of
:mod:`pdlor.learning.reference_policies` uses them.

Each reset rebuilds the contact cell's PyBullet world (about 6 ms): episode ``seed`` plays out
the same whatever ran before it (Bullet's contact caches would otherwise carry over).

Backends: ``backend="inprocess"`` (:class:`InProcessBackend`: the cell and the admittance
controller here, an ideal arm) or ``backend="daemon"``
(:class:`~pdlor.learning.envs.daemon_backend.DaemonBackend`: a lockstep ``pdlor daemon`` whose
simulated UR10 world hosts the cell, over Zenoh; its module docstring lists how the two differ).
Both run the task through :class:`EpisodeTask` and :class:`StepAccumulator`: one code path for
sampling, the insertion drive, peg depths, failure checks and statistics.

Termination: success (every peg within ``success_depth_tolerance_m`` of full depth, 14.4 mm, its
tip inside its hole's bore, with |F| < force limit and |T| < torque limit) or failure (|F| or |T| of the compensated wrench over
its limit at any control step). Truncation: ``max_episode_steps`` (100) reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pdlor.config import check_finite_fields, check_ranges
from pdlor.control.admittance import AdmittanceConfig, AdmittanceController
from pdlor.control.wrench import WrenchProcessor, WrenchProcessorConfig
from pdlor.errors import ConfigError, LifecycleError, LimitViolation
from pdlor.geometry import matrix_to_rotvec, rotvec_to_matrix

Task = Literal["single-tool", "multi-tool"]


@dataclass(frozen=True)
class ToolAssemblyConfig:
    """Task definition of the tool assembly environment (SI units)."""

    task: Task = "single-tool"
    """'single-tool': one tool, hole pose fixed; 'multi-tool': one of ``n_tools`` per episode,
    its pose randomised within the bounds below."""
    n_tools: int = 3
    """Tools on the rack in 'multi-tool' (one is used per episode)."""
    rack_spacing_m: float = 0.15
    """Distance between tools on the rack (x of the cell), m."""
    tool_position_jitter_m: float = 0.005
    """'multi-tool': each episode the chosen tool moves uniformly within +- this in x and y, m."""
    tool_yaw_jitter_rad: float = 0.1
    """'multi-tool': and rotates uniformly within +- this about the vertical, rad."""
    handoff_position_error_m: float = 0.002
    """Coarse-localisation position error at hand-off: uniform in a disc of this radius
    (horizontal), m."""
    handoff_orientation_error_rad: float = math.radians(2.0)
    """Coarse-localisation orientation error: random horizontal axis, angle uniform up to this."""
    handoff_height_m: float = 0.001
    """Peg tips start this far above the tool face (before the error is applied), m."""
    insertion_overtravel_m: float = 0.004
    """The admittance reference lies this far beyond the believed mated pose, m."""
    insertion_speed_m_s: float = 0.015
    """Speed of the admittance reference along the insertion axis, m/s."""
    max_episode_steps: int = 100
    """Policy steps before truncation."""
    policy_dt_s: float = 0.02
    """Simulated time per policy step."""
    control_dt_s: float = 0.002
    """Admittance controller period."""
    force_limit_n: float = 100.0
    """|F| limit (external force at the sensor); exceeding it ends the episode as a failure."""
    torque_limit_nm: float = 1.0
    """|T| limit (external torque at the sensor origin), N*m (paper: 100 N*cm)."""
    success_depth_tolerance_m: float = 0.0005
    """A peg counts as fully inserted within this of the 14.4 mm full depth."""
    goal_position_tolerance_m: float = 0.0007
    """Goal reward region: |p - p_goal| below this (and the rotation tolerance)."""
    goal_rotation_tolerance_rad: float = 0.01
    """Goal reward region: rotation error below this."""
    obs_position_scale_m: float = 0.005
    """Position normalisation of observation and goals."""
    obs_rotation_scale_rad: float = 0.05
    """Rotation normalisation of observation and goals."""
    one_peg: bool = False
    """Use a single central peg (tests, fast path) instead of the three-peg flange."""
    time_step_s: float = 0.001
    """Contact-cell physics step (perf_probe 4b: <= 0.5 ms, or 1 ms with 200 iterations)."""
    solver_iterations: int = 400
    """Contact-cell solver iterations (upper bound with a residual threshold)."""
    solver_residual_threshold_m_s: float = 1.0e-5
    """Contact-cell solver early stop (velocity error), m/s; 0 = PyBullet default."""
    hole_polygon_sides: int = 16
    """Wall boxes per hole (inscribed regular polygon, inradius = hole radius)."""
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    """The variable admittance controller (K range, virtual mass, damping)."""

    def __post_init__(self) -> None:
        if self.task not in ("single-tool", "multi-tool"):
            raise ConfigError(f"task must be 'single-tool' or 'multi-tool', got {self.task!r}")
        check_finite_fields(self)
        check_ranges(self, {
            "n_tools": (1, 20), "rack_spacing_m": (0.05, 10.0), "tool_position_jitter_m": (0.0, 0.1),
            "tool_yaw_jitter_rad": (0.0, math.pi), "handoff_position_error_m": (0.0, 0.1),
            "handoff_orientation_error_rad": (0.0, 0.5), "handoff_height_m": (0.0, 0.1),
            "insertion_overtravel_m": (0.0, 0.1), "insertion_speed_m_s": (1e-5, 1.0), "max_episode_steps": (1, 10**7),
            "policy_dt_s": (1e-4, 10.0), "control_dt_s": (1e-4, 1.0), "force_limit_n": (1e-3, 1e4),
            "torque_limit_nm": (1e-4, 1e3), "success_depth_tolerance_m": (0.0, 0.0144),
            "goal_position_tolerance_m": (1e-6, 0.1), "goal_rotation_tolerance_rad": (1e-6, 1.0),
            "obs_position_scale_m": (1e-6, 1.0), "obs_rotation_scale_rad": (1e-6, 10.0), "time_step_s": (1e-5, 0.01),
            "solver_iterations": (1, 100_000), "solver_residual_threshold_m_s": (0.0, 1.0), "hole_polygon_sides": (3, 256),
        })
        n = self.policy_dt_s / self.control_dt_s
        if abs(n - round(n)) > 1e-9 or n < 1:
            raise ConfigError("policy_dt_s must be a whole multiple of control_dt_s")


class SparseGoalReward:
    """Main-line HER reward r_g (paper Eq. 10, shifted to SB3's convention): 0 inside the goal
    region, -1 elsewhere. Vectorised over leading batch dimensions. The fuzzy auxiliary reward
    (Eq. 9, r_f / r_p) is a later addition: pass another object with this call signature; each
    step's ``info`` carries the external wrench at the sensor (``wrench_ext_ft``, N and N*m in
    ``ft_sensor``, unclipped) for the force and torque deviations."""

    def __init__(self, cfg: ToolAssemblyConfig) -> None:
        self.pos_tol = cfg.goal_position_tolerance_m / cfg.obs_position_scale_m
        self.rot_tol = cfg.goal_rotation_tolerance_rad / cfg.obs_rotation_scale_rad

    def __call__(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                 info: Any = None) -> np.ndarray:
        d = np.asarray(achieved_goal, dtype=np.float64) - np.asarray(desired_goal, dtype=np.float64)
        dp = np.linalg.norm(d[..., :3], axis=-1)
        dr = np.linalg.norm(d[..., 3:6], axis=-1)
        return -((dp > self.pos_tol) | (dr > self.rot_tol)).astype(np.float32)


class Backend(Protocol):
    """What the env needs from the world (in-process simulation or the daemon)."""

    tool_index: int
    T_goal: np.ndarray
    T_nominal_goal: np.ndarray

    def reset_episode(self, rng: np.random.Generator) -> None: ...
    def run_policy_step(self, action: np.ndarray) -> dict[str, Any]: ...
    def observe(self) -> dict[str, Any]: ...
    def set_reference_offset(self, offset_b_m: np.ndarray, rotvec_b_rad: np.ndarray | None = None) -> None: ...
    def robot_state(self) -> dict[str, np.ndarray]: ...
    def close(self) -> None: ...


def _tool_matrix(position_m: tuple[float, float, float], yaw_rad: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = position_m
    return T


MAX_REFERENCE_OFFSET_M = 0.1
"""Largest reference shift :meth:`Backend.set_reference_offset` takes (m): a search pattern's
reach is millimetres to a few centimetres; 1e200 used to be stored and wedge the episode."""


class StepAccumulator:
    """Per-control-step bookkeeping of one policy step, shared by both backends: failure (|F| or
    |T| of the external wrench at the sensor over its limit, or a non-finite wrench), peaks and
    means of |Fz|, |Tz| and of the norms."""

    def __init__(self, cfg: ToolAssemblyConfig) -> None:
        self.cfg = cfg
        self.failed = False
        self.peak_f = self.peak_t = self.peak_fn = self.peak_tn = 0.0
        self.sum_fz = self.sum_tz = 0.0
        self.n_samples = 0  # what the means divide by: a step that fails early, or a backend that
        # samples every few control steps (the daemon's ticks_per_query), adds fewer than one a
        # control step
        self.ext = np.zeros(6)

    def add(self, ext: np.ndarray) -> bool:
        """One control-step sample of the external wrench (ft_sensor frame, N, N*m); True when
        the episode fails here (the caller stops the policy step)."""
        self.ext = ext
        if not np.all(np.isfinite(ext)):
            self.failed = True
            return True
        f = float(np.linalg.norm(ext[:3]))
        t = float(np.linalg.norm(ext[3:]))
        self.peak_f, self.peak_t = max(self.peak_f, abs(ext[2])), max(self.peak_t, abs(ext[5]))
        self.peak_fn, self.peak_tn = max(self.peak_fn, f), max(self.peak_tn, t)
        self.sum_fz += abs(ext[2])
        self.sum_tz += abs(ext[5])
        self.n_samples += 1
        if f > self.cfg.force_limit_n or t > self.cfg.torque_limit_nm:
            self.failed = True
        return self.failed

    def result(self, T_flange: np.ndarray, depths: np.ndarray, full_depth_m: float,
               offsets: np.ndarray, bore_radius_m: float) -> dict[str, Any]:
        """``depths``: each peg tip's depth below the tool face; ``offsets``: its radial
        distance from its hole's axis. Inserted means deep enough *and* inside the bore: a
        peg that missed the tool altogether also drops below the face plane, in free air."""
        cfg, ext = self.cfg, self.ext
        inserted = bool(np.all(depths > full_depth_m - cfg.success_depth_tolerance_m)
                        and np.all(offsets < bore_radius_m))
        f_now = float(np.linalg.norm(ext[:3]))
        t_now = float(np.linalg.norm(ext[3:]))
        success = (not self.failed and inserted and f_now < cfg.force_limit_n
                   and t_now < cfg.torque_limit_nm)
        return {
            "T_flange": T_flange, "wrench_ext_ft": ext, "failed": self.failed,
            "success": success, "peg_depths_m": depths, "peg_offsets_m": offsets, "peak_abs_fz_n": self.peak_f,
            "peak_abs_tz_nm": self.peak_t, "peak_f_n": self.peak_fn, "peak_t_nm": self.peak_tn,
            "mean_abs_fz_n": self.sum_fz / max(self.n_samples, 1),
            "mean_abs_tz_nm": self.sum_tz / max(self.n_samples, 1),
        }


class EpisodeTask:
    """The task side shared by every backend (one code path): the tools of the cell frame, the
    seeded sampling of the tool pose and of the hand-off error, the start pose, the insertion
    drive (reference path), the scripted reference offset and the peg depths. Poses are in the
    task's *cell* frame (z up, tool ``i`` nominally at ``(i * rack_spacing_m, 0, 0)``), metres."""

    def __init__(self, cfg: ToolAssemblyConfig) -> None:
        from pdlor.kinematics import ToolGeometry
        from pdlor.sim_hardware.tool_geometry import PegHoleGeometry

        self.cfg = cfg
        self.tool_geometry = ToolGeometry(peg_positions_m=((0.0, 0.0),)) if cfg.one_peg else ToolGeometry()
        self.geometry = PegHoleGeometry(polygon_sides=cfg.hole_polygon_sides)
        self.n_tools = cfg.n_tools if cfg.task == "multi-tool" else 1
        self.nominal_tool = [_tool_matrix((i * cfg.rack_spacing_m, 0.0, 0.0)) for i in range(self.n_tools)]
        self.peg_xy_m = np.asarray(self.tool_geometry.peg_positions_m, dtype=np.float64)
        self.n_ctrl = int(round(cfg.policy_dt_s / cfg.control_dt_s))
        self.tool_index = 0
        self.T_tool = self.nominal_tool[0].copy()
        self.T_goal = np.eye(4)
        self.T_nominal_goal = np.eye(4)
        self.T_believed = np.eye(4)
        self.reference_offset_b = np.zeros(3)
        self.reference_rot_b = np.eye(3)
        self.T_start = np.eye(4)
        self.ref_travel_m = 0.0
        self.ref_progress_m = 0.0

    def _place_tool(self, index: int, T_cell_tool: np.ndarray) -> None:
        """Hook: the backend moves tool ``index`` to ``T_cell_tool`` (multi-tool jitter)."""

    def sample_episode(self, rng: np.random.Generator) -> np.ndarray:
        """Draw the episode (tool, its pose, the hand-off error) from ``rng`` and set the goal,
        the believed goal, the reference path; returns the start flange pose T_cell_flange."""
        from pdlor.sim_hardware.tool_geometry import T_TOOL_FLANGE_GOAL

        cfg = self.cfg
        if cfg.task == "multi-tool":
            self.tool_index = int(rng.integers(len(self.nominal_tool)))
            T = self.nominal_tool[self.tool_index].copy()
            dxy = rng.uniform(-cfg.tool_position_jitter_m, cfg.tool_position_jitter_m, 2)
            yaw = rng.uniform(-cfg.tool_yaw_jitter_rad, cfg.tool_yaw_jitter_rad)
            Rz = rotvec_to_matrix(np.array([0.0, 0.0, yaw]))
            T[:3, :3] = Rz @ T[:3, :3]
            T[:2, 3] += dxy
            self._place_tool(self.tool_index, T)
        else:
            self.tool_index = 0
            T = self.nominal_tool[0].copy()
        self.T_tool = T
        self.T_nominal_goal = self.nominal_tool[self.tool_index] @ T_TOOL_FLANGE_GOAL
        self.T_goal = T @ T_TOOL_FLANGE_GOAL
        # hand-off error of coarse localisation
        r = cfg.handoff_position_error_m * math.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * math.pi)
        ang = cfg.handoff_orientation_error_rad * rng.uniform()
        psi = rng.uniform(0, 2 * math.pi)
        E = np.eye(4)
        E[:3, :3] = rotvec_to_matrix(ang * np.array([math.cos(psi), math.sin(psi), 0.0]))
        E[:3, 3] = [r * math.cos(phi), r * math.sin(phi), 0.0]
        # believed goal: error applied about the goal's flange origin, in cell axes
        Tb = self.T_goal.copy()
        Tb[:3, :3] = E[:3, :3] @ Tb[:3, :3]
        Tb[:3, 3] += E[:3, 3]
        self.T_believed = Tb
        z_tool = Tb[:3, 2]  # flange z: the insertion direction
        T_start = Tb.copy()
        T_start[:3, 3] -= z_tool * (self.geometry.peg_length_m + cfg.handoff_height_m)
        # pegs may not start inside material: lift until the lowest tip is above the face
        tips_depth = self._tip_depths_for(T_start)
        lift = max(0.0, float(np.max(tips_depth)) + 0.0002)
        T_start[2, 3] += lift
        self.reference_offset_b[:] = 0.0
        self.reference_rot_b = np.eye(3)
        # reference path: from the start pose along z_tool to the believed goal + overtravel
        self.T_start = T_start
        self.ref_travel_m = float(z_tool @ (Tb[:3, 3] - T_start[:3, 3])) + cfg.insertion_overtravel_m
        self.ref_progress_m = 0.0
        return T_start

    def _tip_depths_for(self, T_cell_flange: np.ndarray) -> np.ndarray:
        """Depth of each peg tip below the episode tool's face (m, positive = inside) for a
        flange pose T_cell_flange."""
        L = self.geometry.peg_length_m
        local = np.column_stack([self.peg_xy_m, np.full(len(self.peg_xy_m), L)])
        tips = (T_cell_flange[:3, :3] @ local.T).T + T_cell_flange[:3, 3]
        T = self.T_tool
        return -(T[:3, :3].T @ (tips - T[:3, 3]).T).T[:, 2]

    def _tip_offsets_for(self, T_cell_flange: np.ndarray) -> np.ndarray:
        """Radial distance of each peg tip from its hole's axis in the episode tool (m)."""
        from pdlor.sim_hardware.tool_geometry import tool_hole_positions_m

        T = self.T_tool
        tips_t = (T[:3, :3].T @ (self._peg_tips_for(T_cell_flange) - T[:3, 3]).T).T
        holes = np.asarray(tool_hole_positions_m(self.tool_geometry.peg_positions_m))
        return np.linalg.norm(tips_t[:, :2] - holes, axis=1)

    def _peg_tips_for(self, T_cell_flange: np.ndarray) -> np.ndarray:
        L = self.geometry.peg_length_m
        local = np.column_stack([self.peg_xy_m, np.full(len(self.peg_xy_m), L)])
        return (T_cell_flange[:3, :3] @ local.T).T + T_cell_flange[:3, 3]

    def _advance_reference(self) -> bool:
        """One control step of the insertion drive; True when the reference moved."""
        if self.ref_progress_m < self.ref_travel_m:
            v_dt = self.cfg.insertion_speed_m_s * self.cfg.control_dt_s
            self.ref_progress_m = min(self.ref_travel_m, self.ref_progress_m + v_dt)
            return True
        return False

    def _reference(self) -> np.ndarray:
        T = self.T_start.copy()
        T[:3, 3] += T[:3, 2] * self.ref_progress_m + self.reference_offset_b
        T[:3, :3] = self.reference_rot_b @ T[:3, :3]
        return T

    def _store_reference_offset(self, offset_b_m: np.ndarray, rotvec_b_rad: np.ndarray | None) -> None:
        try:
            off = np.asarray(offset_b_m, dtype=np.float64)
        except (TypeError, ValueError):
            off = np.full(1, np.nan)
        if off.shape != (3,) or not np.all(np.isfinite(off)) or not np.all(np.abs(off) <= MAX_REFERENCE_OFFSET_M) \
                or float(np.linalg.norm(off)) > MAX_REFERENCE_OFFSET_M:
            raise LimitViolation(f"reference offset must be 3 finite values within {MAX_REFERENCE_OFFSET_M:g} m "
                                 f"(a search pattern's shift), got {offset_b_m!r}")
        if rotvec_b_rad is not None:
            rv = np.asarray(rotvec_b_rad, dtype=np.float64)
            if rv.shape != (3,) or not np.all(np.isfinite(rv)) or np.linalg.norm(rv) > 0.2:
                raise LimitViolation(f"reference rotation must be 3 finite values within 0.2 rad, "
                                     f"got {rotvec_b_rad!r}")
            self.reference_rot_b = rotvec_to_matrix(rv)
        self.reference_offset_b[:] = off


class InProcessBackend(EpisodeTask):
    """Contact cell + admittance controller in this process (fast path, no UR10 arm: the
    admittance command is the flange pose). Built through :func:`make_backend`."""

    def __init__(self, cfg: ToolAssemblyConfig) -> None:
        super().__init__(cfg)
        from pdlor.sim_hardware.contact_cell import ContactCell, ContactCellConfig, ToolSpec

        tools = [ToolSpec((i * cfg.rack_spacing_m, 0.0, 0.0), geometry=self.geometry) for i in range(self.n_tools)]
        self.cell = ContactCell(tools=tools, tool_geometry=self.tool_geometry, config=ContactCellConfig(
            time_step_s=cfg.time_step_s, solver_iterations=cfg.solver_iterations,
            solver_residual_threshold_m_s=cfg.solver_residual_threshold_m_s))
        self.ctrl = AdmittanceController(cfg.admittance)
        c = self.cell
        self.wp = WrenchProcessor(WrenchProcessorConfig(
            payload_mass_kg=c.cfg.payload_mass_kg, payload_com_ft_m=tuple(c._com_link_m),
            ctrl_position_ft_m=(0.0, 0.0, -c.ft_in_flange_m)))
        self.n_sub = max(1, int(round(cfg.control_dt_s / c.cfg.time_step_s)))

    def _place_tool(self, index: int, T_cell_tool: np.ndarray) -> None:
        self.cell.set_tool_pose(index, T_cell_tool)

    def reset_episode(self, rng: np.random.Generator) -> None:
        self.cell.restore_initial_state()  # an episode must not depend on the ones before it
        T_start = self.sample_episode(rng)
        self.cell.reset_flange(T_start, "cell")
        self.ctrl.reset(T_start)
        self.wp.reset_filter()

    def set_reference_offset(self, offset_b_m: np.ndarray,
                             rotvec_b_rad: np.ndarray | None = None) -> None:
        """Shift the admittance reference (scripted search policies only): translation
        ``offset_b_m`` (3,) m and, if given, a rotation ``rotvec_b_rad`` (3,) rad applied on the
        left of the start orientation (base/cell axes)."""
        old_off, old_rot = self.reference_offset_b.copy(), self.reference_rot_b.copy()
        self._store_reference_offset(offset_b_m, rotvec_b_rad)
        try:
            self.ctrl.set_reference(self._reference())
        except Exception:
            self.reference_offset_b[:], self.reference_rot_b = old_off, old_rot  # changes nothing
            raise

    def robot_state(self) -> dict[str, np.ndarray]:
        """What the robot itself knows (forward kinematics and its own controller), for scripted
        policies: the actual flange pose ``T_flange`` and the admittance reference
        ``T_reference`` (4x4, base/cell frame, m) and the peg tip centres ``peg_tips`` (n, 3, m)
        from the flange pose and the known peg layout. Nothing about the hole's true pose."""
        c = self.cell
        return {"T_flange": c.flange_pose_cell(), "T_reference": self.ctrl.reference,
                "peg_tips": c.peg_tips_cell()}

    def run_policy_step(self, action: np.ndarray) -> dict[str, Any]:
        cfg, c, ctrl, wp = self.cfg, self.cell, self.ctrl, self.wp
        ctrl.set_stiffness_action(action)
        acc = StepAccumulator(cfg)
        dt = cfg.control_dt_s
        for _ in range(self.n_ctrl):
            if self._advance_reference():
                ctrl.set_reference(self._reference())
            R_ft = c.ft_pose_b()[:3, :3]
            w_ctrl = wp.process(c.wrench_ft, R_ft, dt)
            T_cmd = ctrl.update(w_ctrl, dt)
            c.set_flange_command(T_cmd, "cell")
            c.step_physics(self.n_sub)
            if acc.add(c.wrench_ft - c.payload_weight_ft()):
                break
        return acc.result(c.flange_pose_cell(), c.peg_depths_m(self.tool_index), c.geometry.peg_length_m,
                          c.peg_offsets_m(self.tool_index), 0.5 * c.geometry.hole_diameter_m)

    def observe(self) -> dict[str, Any]:
        c = self.cell
        return {"T_flange": c.flange_pose_cell(), "wrench_ext_ft": c.wrench_ft - c.payload_weight_ft()}

    def close(self) -> None:
        self.cell.close()


def make_backend(cfg: ToolAssemblyConfig, backend: str, **backend_options: Any) -> Backend:
    """The env's only way to the simulator (layer rule: learning reaches sim through a factory).
    ``backend_options`` go to :class:`~pdlor.learning.envs.daemon_backend.DaemonBackend`."""
    if backend == "inprocess":
        if backend_options:
            raise ConfigError(f"options {sorted(backend_options)} apply to backend='daemon' only")
        return InProcessBackend(cfg)
    if backend == "daemon":
        from pdlor.learning.envs.daemon_backend import DaemonBackend

        return DaemonBackend(cfg, **backend_options)
    raise ConfigError(f"backend must be 'inprocess' or 'daemon', got {backend!r}")


class ToolAssemblyEnv(gym.Env):
    """``pdlor/ToolAssembly-v0``; see the module docstring for spaces, units and frames."""

    metadata = {"render_modes": []}

    def __init__(self, task: Task = "single-tool", backend: str = "inprocess",
                 config: ToolAssemblyConfig | None = None, reward_fn: Any = None,
                 daemon_endpoint: str | None = None, robot_id: str = "ur10",
                 spawn_daemon: bool | None = None, daemon_ticks_per_query: int = 1,
                 daemon_sim_overrides: dict[str, Any] | None = None, daemon_arm_limits_scale: float = 10.0,
                 **overrides: Any) -> None:
        """``backend``: 'inprocess' (contact cell + admittance controller here) or 'daemon'
        (a lockstep ``pdlor daemon`` whose simulated world hosts the contact cell, over Zenoh;
        see :mod:`pdlor.learning.envs.daemon_backend`). Daemon options: ``daemon_endpoint``
        (Zenoh endpoint of a running lockstep daemon; None: start one, ``spawn_daemon``),
        ``robot_id``, ``daemon_ticks_per_query`` (1: a step query per 2 ms control tick, the
        in-process semantics; 10: one per policy step, faster), ``daemon_sim_overrides``
        (extra ``[sim]`` keys of a spawned daemon), ``daemon_arm_limits_scale`` (factor on the
        UR10's ruckig acceleration/jerk limits in a spawned daemon).
        ``overrides``: fields of
        :class:`ToolAssemblyConfig`."""
        base = config or ToolAssemblyConfig()
        import dataclasses

        try:
            self.cfg = dataclasses.replace(base, task=task, **overrides)
        except TypeError as e:  # an unknown override
            raise ConfigError(f"ToolAssemblyEnv: {e}; the overrides are fields of ToolAssemblyConfig") from None
        opts: dict[str, Any] = {}
        if backend == "daemon":
            opts = {"endpoint": daemon_endpoint, "robot_id": robot_id, "spawn": spawn_daemon,
                    "ticks_per_query": daemon_ticks_per_query, "sim_overrides": daemon_sim_overrides,
                    "arm_limits_scale": daemon_arm_limits_scale}
        elif daemon_endpoint is not None or spawn_daemon or daemon_sim_overrides:
            raise ConfigError("daemon_endpoint / spawn_daemon need backend='daemon'")
        self.backend = make_backend(self.cfg, backend, **opts)
        self.reward_fn = reward_fn or SparseGoalReward(self.cfg)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-10.0, 10.0, (12,), np.float32),
            "achieved_goal": spaces.Box(-10.0, 10.0, (6,), np.float32),
            "desired_goal": spaces.Box(-10.0, 10.0, (6,), np.float32),
        })
        self.action_space = spaces.Box(0.0, 1.0, (6,), np.float32)
        self._steps = 0
        self._stats = _EpisodeStats()
        self._episode_open = False
        self._closed = False

    # -------------------------------------------------------------- helpers
    def _pose6(self, T: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
        c = self.cfg
        dp = (T[:3, 3] - T_ref[:3, 3]) / c.obs_position_scale_m
        dr = matrix_to_rotvec(T[:3, :3] @ T_ref[:3, :3].T) / c.obs_rotation_scale_rad
        return np.concatenate([dp, dr])

    def _obs(self, T_flange: np.ndarray, ext: np.ndarray) -> dict[str, np.ndarray]:
        b, c = self.backend, self.cfg
        err = self._pose6(T_flange, b.T_goal)
        w = np.concatenate([ext[:3] / c.force_limit_n, ext[3:] / c.torque_limit_nm])
        obs = np.clip(np.concatenate([err, w]), -10, 10).astype(np.float32)
        ag = np.clip(self._pose6(T_flange, b.T_nominal_goal), -10, 10).astype(np.float32)
        dg = np.clip(self._pose6(b.T_goal, b.T_nominal_goal), -10, 10).astype(np.float32)
        return {"observation": obs, "achieved_goal": ag, "desired_goal": dg}

    # -------------------------------------------------------------- gym API
    def _require_open(self, op: str) -> None:
        if self._closed:
            raise LifecycleError(f"{op}: the environment is closed")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Gymnasium reset. The task takes no ``options``: a non-empty dict is refused (a key
        meant for another environment would otherwise be ignored in silence)."""
        self._require_open("reset")
        if options:
            raise ConfigError(f"reset: pdlor/ToolAssembly-v0 takes no options, got {options!r}")
        super().reset(seed=seed)
        self.backend.reset_episode(self.np_random)
        self._steps = 0
        self._stats = _EpisodeStats()
        self._episode_open = True
        o = self.backend.observe()
        obs = self._obs(o["T_flange"], o["wrench_ext_ft"])
        return obs, {"tool_index": self.backend.tool_index, "is_success": False}

    def step(self, action):
        self._require_open("step")
        if not self._episode_open:
            raise LifecycleError("step() needs reset() first" if self._steps == 0 else
                                 "the episode has ended (terminated or truncated): call reset()")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            a = np.full(1, np.nan)
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            raise LimitViolation(f"action must be 6 finite stiffness values in [0, 1], got {action!r}")
        a = np.clip(a, 0.0, 1.0)
        r = self.backend.run_policy_step(a)
        self._steps += 1
        obs = self._obs(r["T_flange"], r["wrench_ext_ft"])
        s = self._stats
        s.add(r)
        success, failed = bool(r["success"]), bool(r["failed"])
        info = {
            "is_success": success, "failure": failed, "tool_index": self.backend.tool_index,
            "peg_depths_m": r["peg_depths_m"], "peg_offsets_m": r["peg_offsets_m"],
            # SI, unclipped: what a reward on force and torque deviations (the paper's fuzzy
            # r_f) needs when HER recomputes rewards from (achieved, desired, info)
            "wrench_ext_ft": np.array(r["wrench_ext_ft"], dtype=np.float64),
        }
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        s.ret += reward
        terminated = success or failed
        truncated = (not terminated) and self._steps >= self.cfg.max_episode_steps
        if terminated or truncated:
            info["episode_stats"] = s.summary(success, failed, self._steps)
            self._episode_open = False
        return obs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        return self.reward_fn(achieved_goal, desired_goal, info)

    def set_reference_offset(self, offset_b_m: np.ndarray,
                             rotvec_b_rad: np.ndarray | None = None) -> None:
        """Scripted policies only (NOT part of the action space; a learned policy only sets the
        stiffness): shift of the admittance reference path in the cell/base axes, (3,) m, and
        optionally its orientation (rotation vector applied on the left of the start
        orientation, rad, at most 0.2). It stays in force until the next call or reset.
        Non-finite or out-of-range input raises LimitViolation and changes nothing."""
        self._require_open("set_reference_offset")
        self.backend.set_reference_offset(offset_b_m, rotvec_b_rad)

    def robot_state(self) -> dict[str, np.ndarray]:
        """Scripted policies only: the robot's own flange pose, admittance reference and peg tip
        positions (no hole pose); see :meth:`InProcessBackend.robot_state` (the daemon backend
        gives the same from the daemon's joint state and its own reference path)."""
        self._require_open("robot_state")
        return self.backend.robot_state()

    def close(self) -> None:
        """Release the simulator (and a spawned daemon). Idempotent; afterwards every call
        raises LifecycleError."""
        if not self._closed:
            self._closed = True
            self.backend.close()


class _EpisodeStats:
    def __init__(self) -> None:
        self.ret = 0.0
        self.sum_fz = 0.0
        self.sum_tz = 0.0
        self.peak_fz = 0.0
        self.peak_tz = 0.0
        self.peak_f = 0.0
        self.peak_t = 0.0
        self.n = 0

    def add(self, r: dict[str, Any]) -> None:
        self.sum_fz += r["mean_abs_fz_n"]
        self.sum_tz += r["mean_abs_tz_nm"]
        self.peak_fz = max(self.peak_fz, r["peak_abs_fz_n"])
        self.peak_tz = max(self.peak_tz, r["peak_abs_tz_nm"])
        self.peak_f = max(self.peak_f, r["peak_f_n"])
        self.peak_t = max(self.peak_t, r["peak_t_nm"])
        self.n += 1

    def summary(self, success: bool, failed: bool, steps: int) -> dict[str, float]:
        n = max(self.n, 1)
        return {"success": float(success), "failure": float(failed), "return": self.ret,
                "steps": float(steps), "mean_abs_fz_n": self.sum_fz / n,
                "peak_abs_fz_n": self.peak_fz, "mean_abs_tz_nm": self.sum_tz / n,
                "peak_abs_tz_nm": self.peak_tz, "peak_f_n": self.peak_f, "peak_t_nm": self.peak_t}
