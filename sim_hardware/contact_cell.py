"""Millimetre-scale PyBullet contact cell for multi-peg-in-hole (perf_probe.md section 4b).

Why a separate cell: at 0.07 mm radial clearance a metre-scale PyBullet world is not believable
(collision margins act as a 0.3-0.9 mm chamfer). This cell runs its own PyBullet client in
millimetres: lengths in mm, masses in kg, so forces are in kg*mm/s^2 (= 1e-3 N) and torques in
kg*mm^2/s^2 (= 1e-6 N*m). Every value crossing this module's API is SI (m, N, N*m, s); the scaling
happens here only.

Bodies
------
* **Tools** (static, one per :class:`ToolSpec`): a tool flange face with blind holes, each hole a
  compound of ``polygon_sides`` boxes (inscribed polygon) plus a bottom plate
  (:mod:`pdlor.sim_hardware.tool_geometry`).
* **Gantry** (fixed-base multibody): prismatic x, y, z and revolute x, y, z joints whose links all
  sit at the end-flange origin (the rotation pivot), then a FIXED joint at the F/T sensor's
  measurement frame carrying the payload (sensor tool plate + end flange disc + pegs). The joints
  are POSITION_CONTROL motors with finite gains and force/torque limits: a stiff, force-limited
  position-controlled robot ("gantry" drive of the probe; a user-constraint drive is not believable
  at this scale). Compliance comes from whatever computes the commanded pose (the admittance
  controller), so the stiffness it is given really sets the contact forces.

F/T reading
-----------
``enableJointForceTorqueSensor`` on the fixed sensor joint gives the joint reaction; it is
converted to pdlor's convention (:mod:`pdlor.control.wrench`): the wrench the tool side (payload
plus environment) exerts on the sensor, at the ``ft_sensor`` origin in ``ft_sensor`` axes, N and
N*m. At rest with no contact it is the payload's weight; it includes the payload's inertia, as a
real sensor does. :meth:`ContactCell.contact_wrench_ft` sums the contact forces independently;
the tests check that the two agree in static contact.

Drive interpolation: a new commanded pose is approached linearly over the physics steps of the
call (with a velocity feed-forward), as a real servo interpolates between control updates; a
stepped command makes the series-elastic drive jerk at every update, and the payload's inertia
then shows in the F/T reading as a force that feeds back into an admittance loop.

Frames: ``T_base_cell`` places the cell's world (z up) in the robot base frame; the end flange,
sensor and peg frames are those of :mod:`pdlor.kinematics` (``flange``, ``ft_sensor``, ``peg<i>``),
with the sensor ``ToolGeometry.flange_offset_m - ft_offset_m`` behind the flange face along z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pdlor.config import check_finite_fields
from pdlor.errors import ConfigError, LimitViolation
from pdlor.kinematics import ToolGeometry
from pdlor.sim_hardware.tool_geometry import (
    T_TOOL_FLANGE_GOAL,
    PegHoleGeometry,
    face_boxes,
    hole_boxes,
    tool_hole_positions_m,
)

S = 1000.0
"""Length scale: cell units per metre (millimetres)."""
_F = S  # N -> kg*mm/s^2
_T = S * S  # N*m -> kg*mm^2/s^2
_GRAVITY_M_S2 = 9.80665
_MAX_COMPOUND = 16  # PyBullet's limit on children of one compound collision shape
_MAX_JOINT_SPEED = 1.0e5
"""Gantry joint speed cap, cell units/s (100 m/s, 1e5 rad/s). Bullet clamps every multibody
joint speed to maxJointVelocity, default 100 units/s: 0.1 m/s in millimetres, below the
flange speeds the cell must follow (the drive then pushes against the clamp, and the sensor
reads the drive force in free space). This cap is far above any drive speed, a guard
against a numerical blow-up only."""

# Gantry frame G: the cell frame rotated by pi about x, so that G's z points down (the
# insertion direction of a flange whose pegs point down).
_R_CELL_G = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class ToolSpec:
    """One tool on the rack: its pose in the cell and its hole geometry."""

    position_cell_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre of the tool flange's top face in the cell frame, m."""
    yaw_rad: float = 0.0
    """Rotation of the tool about the cell's z axis, rad."""
    geometry: PegHoleGeometry = field(default_factory=PegHoleGeometry)
    """Peg/hole dimensions (Table 2 by default)."""


@dataclass(frozen=True)
class ContactCellConfig:
    """Physics and drive parameters of the contact cell (SI; scaled to mm internally)."""

    time_step_s: float = 0.001
    """Physics time step. perf_probe 4b: <= 0.5 ms with 50 iterations, or 1 ms with >= 200 solver
    iterations (the default, with 400; re-validated by ``bench/validate_contact.py``)."""
    solver_iterations: int = 400
    """PyBullet numSolverIterations, an upper bound with ``solver_residual_threshold_m_s`` > 0
    (converged steps stop early). At 1 ms, 200 let a 1 degree wedge creep 0.2-0.3 mm in 2 of 50
    jams; 400 hold all 50 and cost about 30 % more in sustained contact."""
    solver_residual_threshold_m_s: float = 1.0e-5
    """PyBullet solverResidualThreshold as a velocity, m/s: the solver stops iterating once
    every constraint's velocity error is below it (0.01 mm/s; 3-4x faster in sustained contact
    than running every iteration, jam/block fidelity unchanged; 1e-4 lets a 1 degree wedge
    creep). 0 = PyBullet's default (1e-7 cell units = 1e-10 m/s: every iteration runs)."""
    contact_processing_threshold_m: float = 0.0
    """Contact points farther apart than this are not given to the solver (PyBullet
    contactProcessingThreshold). The 0.07 mm clearance is inside Bullet's contact-breaking
    distance, so without it every wall box of an occupied hole loads the solver: 0 doubles speed."""
    friction: float = 0.3
    """Coulomb friction coefficient peg/hole (steel on steel, dry-ish)."""
    payload_mass_kg: float = 0.30
    """Mass below the sensor's measurement plane: sensor tool plate, end flange, pegs."""
    payload_com_flange_m: tuple[float, float, float] = (0.0, 0.0, -0.004)
    """Payload centre of mass in the flange frame, m (inside the flange disc)."""
    payload_inertia_kgm2: tuple[float, float, float] = (1.5e-4, 1.5e-4, 2.7e-4)
    """Payload principal inertia about its centre of mass, kg*m^2."""
    carriage_mass_kg: float = 0.1
    """Mass of each intermediate gantry link (it does not load the sensor)."""
    drive_force_limit_n: tuple[float, float, float] = (200.0, 200.0, 200.0)
    """Force limits of the prismatic drive joints along the flange-down gantry axes x, y, z
    (z = insertion), N: what the position-controlled 'robot' can push before it gives way."""
    drive_torque_limit_nm: float = 40.0
    """Torque limit of each revolute drive joint, N*m."""
    drive_mode: Literal["spring", "position"] = "spring"
    """'spring': series-elastic drive, a Python spring-damper law per physics step in torque
    mode (the arm + sensor compliance; what an admittance controller can push against stably).
    'position': PyBullet POSITION_CONTROL motors (the probe's stiff gantry; with a rigid
    contact it is an infinitely stiff environment, so an admittance loop limit-cycles)."""
    drive_stiffness_n_m: tuple[float, float, float] = (2.0e5, 2.0e5, 2.0e5)
    """'spring' mode: translational stiffness of the drive (x, y, z of the flange-down gantry), N/m."""
    drive_damping_n_s_m: tuple[float, float, float] = (500.0, 500.0, 500.0)
    """'spring' mode: translational damping, N*s/m."""
    drive_rot_stiffness_nm_rad: float = 2000.0
    """'spring' mode: rotational stiffness about each revolute axis, N*m/rad."""
    drive_rot_damping_nms_rad: float = 4.0
    """'spring' mode: rotational damping, N*m*s/rad."""
    carriage_inertia_kgm2: float = 4.0e-3
    """Inertia (each principal axis) of each intermediate gantry link, kg*m^2 (the arm's
    reflected wrist inertia; it does not load the sensor)."""
    drive_position_gain: float = 0.4
    """POSITION_CONTROL positionGain (fraction of the error closed per physics step, so the
    drive bandwidth is gain / time_step_s: 0.4 at 1 ms = the probe's 0.2 at 0.5 ms)."""
    drive_velocity_gain: float = 1.0
    """POSITION_CONTROL velocityGain."""
    position_drive_speed_m_s: float = 0.1
    """'position' mode: top speed of the prismatic motors, m/s (the motors drive no faster; no
    force pushes against the limit, unlike Bullet's joint speed clamp). The probe's gantry: its
    jam depths were validated at this speed (until the clamp was lifted, it was Bullet's
    default in millimetres); a faster lunge when a wedge slips drives a tilted peg deeper.
    Below the arm's speeds: a hosted cell wants the 'spring' drive (the default)."""
    max_flange_speed_m_s: float = 0.2
    """Commanded-pose rate limit applied per physics step (keeps a bad command from tunnelling).
    Standalone commands only (:meth:`ContactCell.set_flange_command`): a host's pose
    (:meth:`ContactCell.step`) is the arm's actual flange, followed as it is."""
    max_flange_rate_rad_s: float = 2.0
    """Commanded-orientation rate limit per physics step, rad/s (standalone commands only)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if not (0 < self.time_step_s <= 0.002):
            raise ConfigError(f"time_step_s must be in (0, 2 ms], got {self.time_step_s}")
        if self.solver_iterations < 1:
            raise ConfigError("solver_iterations must be >= 1")
        if not (math.isfinite(self.solver_residual_threshold_m_s)
                and self.solver_residual_threshold_m_s >= 0):
            raise ConfigError("solver_residual_threshold_m_s must be >= 0")
        if self.drive_mode not in ("spring", "position"):
            raise ConfigError(f"drive_mode must be 'spring' or 'position', got {self.drive_mode!r}")
        if len(self.drive_force_limit_n) != 3 or min(self.drive_force_limit_n) <= 0:
            raise ConfigError("drive_force_limit_n must be 3 values > 0")
        for name in ("payload_mass_kg", "carriage_mass_kg",
                     "drive_torque_limit_nm", "drive_position_gain", "max_flange_speed_m_s",
                     "max_flange_rate_rad_s", "position_drive_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be > 0, got {v}")


def _quat_from_matrix(R: np.ndarray) -> list[float]:
    from pdlor.geometry import matrix_to_quat

    return [float(v) for v in matrix_to_quat(R)]


def _euler_xyz(R: np.ndarray) -> tuple[float, float, float]:
    """Angles (a, b, c) with R = Rx(a) Ry(b) Rz(c) (the gantry's revolute chain)."""
    b = math.asin(max(-1.0, min(1.0, R[0, 2])))
    a = math.atan2(-R[1, 2], R[2, 2])
    c = math.atan2(-R[0, 1], R[0, 0])
    return a, b, c


def _rot_xyz(a: float, b: float, c: float) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


class ContactCell:
    """The millimetre-scale contact world. Not thread-safe; one PyBullet client per instance.

    Use standalone (``set_flange_command`` + ``step_physics``, or :meth:`step`) or hosted by the
    metre-scale arm world, which calls :meth:`step` once per arm-physics step.
    """

    def __init__(
        self,
        tools: list[ToolSpec] | tuple[ToolSpec, ...] = (ToolSpec(),),
        config: ContactCellConfig | None = None,
        tool_geometry: ToolGeometry | None = None,
        T_base_cell: np.ndarray | None = None,
    ) -> None:
        import pybullet as pb

        self._pb = pb
        self.cfg = config or ContactCellConfig()
        self.tool_geometry = tool_geometry or ToolGeometry()
        if not tools:
            raise ConfigError("at least one ToolSpec is required")
        self.tools = list(tools)
        self.T_base_cell = np.eye(4) if T_base_cell is None else np.asarray(T_base_cell, float).copy()
        self._T_cell_base = np.linalg.inv(self.T_base_cell)
        self.peg_xy_m = np.asarray(self.tool_geometry.peg_positions_m, dtype=np.float64)
        self.n_pegs = len(self.peg_xy_m)
        g0 = self.tools[0].geometry
        self.geometry = g0
        # sensor frame relative to the flange frame (same axes, -z offset)
        self.ft_in_flange_m = -(self.tool_geometry.flange_offset_m - self.tool_geometry.ft_offset_m)
        self._cid = pb.connect(pb.DIRECT)
        self._build_world(None)

    def _build_world(self, tool_poses: list[np.ndarray] | None) -> None:
        """Create every body of the cell in an empty PyBullet world (tools at ``tool_poses``, or
        at their specs' poses), the flange 20 mm over tool 0."""
        pb, c = self._pb, self._cid
        pb.setGravity(0, 0, -_GRAVITY_M_S2 * S, physicsClientId=c)
        extra = {}
        if self.cfg.solver_residual_threshold_m_s > 0:
            extra["solverResidualThreshold"] = self.cfg.solver_residual_threshold_m_s * S
        pb.setPhysicsEngineParameter(fixedTimeStep=self.cfg.time_step_s,
                                     numSolverIterations=self.cfg.solver_iterations,
                                     numSubSteps=0, physicsClientId=c, **extra)
        self.sim_time_s = 0.0
        self._tool_ids: list[list[int]] = []
        self.T_cell_tool: list[np.ndarray] = []
        for spec in self.tools:
            self._tool_ids.append(self._make_tool(spec))
            self.T_cell_tool.append(self._tool_matrix(spec.position_cell_m, spec.yaw_rad))
        if tool_poses is not None:
            for i, T in enumerate(tool_poses):
                self.set_tool_pose(i, T)
        self._make_gantry()
        self._cmd_q = np.zeros(6)
        self._cmd_target = np.zeros(6)
        self._have_cmd = False
        self._last_wrench_ft = np.zeros(6)
        # flange over the first tool, 20 mm up
        T = self.goal_flange_pose_cell(0)
        T[2, 3] += 0.02
        self.reset_flange(T, frame="cell")
        self._pending_teleport = True

    def restore_initial_state(self) -> None:
        """Rebuild the world as constructed (``resetSimulation`` + the same bodies, about 10 ms),
        keeping the current tool poses. Call it before seating the flange for a new episode so
        that an episode does not depend on the ones before it: Bullet's persistent contact
        manifolds and warm-starting impulses survive a teleport and ``restoreState``."""
        poses = [T.copy() for T in self.T_cell_tool]
        self._pb.resetSimulation(physicsClientId=self._cid)
        self._pose_cache = None
        self._build_world(poses)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _tool_matrix(pos: tuple[float, float, float], yaw: float) -> np.ndarray:
        T = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        T[:3, 3] = pos
        return T

    def _make_tool(self, spec: ToolSpec) -> list[int]:
        """Static bodies of one tool. PyBullet caps a compound shape at 16 children, so the boxes
        go into several static bodies that share the tool pose."""
        pb, c = self._pb, self._cid
        holes = tool_hole_positions_m(self.tool_geometry.peg_positions_m)
        hole = [b for xy in holes for b in hole_boxes(spec.geometry, xy)]
        face = face_boxes(spec.geometry, holes)  # bodies of their own, after the holes'
        chunks = [hole[i:i + _MAX_COMPOUND] for i in range(0, len(hole), _MAX_COMPOUND)]
        chunks += [face[i:i + _MAX_COMPOUND] for i in range(0, len(face), _MAX_COMPOUND)]
        T = self._tool_matrix(spec.position_cell_m, spec.yaw_rad)
        bodies = []
        for chunk in chunks:
            col = pb.createCollisionShapeArray(
                shapeTypes=[pb.GEOM_BOX] * len(chunk),
                halfExtents=[[h * S for h in b.half_extents_m] for b in chunk],
                collisionFramePositions=[[p * S for p in b.center_m] for b in chunk],
                collisionFrameOrientations=[list(b.quat_xyzw) for b in chunk],
                physicsClientId=c,
            )
            body = pb.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col,
                                      basePosition=(T[:3, 3] * S).tolist(),
                                      baseOrientation=_quat_from_matrix(T[:3, :3]),
                                      physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=self.cfg.friction,
                              contactProcessingThreshold=self.cfg.contact_processing_threshold_m * S,
                              physicsClientId=c)
            bodies.append(body)
        return bodies

    def _make_gantry(self) -> None:
        pb, c, cfg = self._pb, self._cid, self.cfg
        g = self.geometry
        tg = self.tool_geometry
        r_peg = g.peg_diameter_m / 2 * S
        L = g.peg_length_m * S
        d = -self.ft_in_flange_m * S  # sensor -> flange face distance (mm), along +z
        fr, ft = g.end_flange_radius_m * S, g.end_flange_thickness_m * S
        # payload link frame = sensor frame; flange face at z = +d; pegs from d to d + L.
        shapes = [pb.GEOM_CYLINDER] + [pb.GEOM_CYLINDER] * self.n_pegs
        radii = [fr] + [r_peg] * self.n_pegs
        lengths = [ft] + [L] * self.n_pegs
        pos = [[0.0, 0.0, d - ft / 2]] + [[x * S, y * S, d + L / 2] for x, y in tg.peg_positions_m]
        payload_col = pb.createCollisionShapeArray(
            shapeTypes=shapes, radii=radii, lengths=lengths, collisionFramePositions=pos,
            physicsClientId=c)
        com = np.asarray(cfg.payload_com_flange_m) * S + np.array([0.0, 0.0, d])
        self._com_link_m = com / S
        m_c = cfg.carriage_mass_kg
        n = 7
        P, R = pb.JOINT_PRISMATIC, pb.JOINT_REVOLUTE
        self._gantry = pb.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, basePosition=[0, 0, 0],
            baseOrientation=_quat_from_matrix(_R_CELL_G),
            linkMasses=[m_c] * 6 + [cfg.payload_mass_kg],
            linkCollisionShapeIndices=[-1] * 6 + [payload_col],
            linkVisualShapeIndices=[-1] * n,
            linkPositions=[[0, 0, 0]] * 6 + [[0.0, 0.0, -d]],
            linkOrientations=[[0, 0, 0, 1]] * n,
            linkInertialFramePositions=[[0, 0, 0]] * 6 + [com.tolist()],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0, 1, 2, 3, 4, 5, 6],
            linkJointTypes=[P, P, P, R, R, R, pb.JOINT_FIXED],
            linkJointAxis=[[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]],
            physicsClientId=c,
        )
        gid = self._gantry
        self._payload_link = 6
        inertia_mm = [v * S * S for v in cfg.payload_inertia_kgm2]
        inertia_c = [cfg.carriage_inertia_kgm2 * S * S] * 3
        for j in range(6):
            pb.changeDynamics(gid, j, localInertiaDiagonal=inertia_c, linearDamping=0.0,
                              angularDamping=0.0, jointDamping=0.0, physicsClientId=c)
            # a call of its own: given with localInertiaDiagonal, PyBullet drops the inertia
            pb.changeDynamics(gid, j, maxJointVelocity=_MAX_JOINT_SPEED, physicsClientId=c)
        pb.changeDynamics(gid, self._payload_link, localInertiaDiagonal=inertia_mm,
                          lateralFriction=cfg.friction, linearDamping=0.0, angularDamping=0.0,
                          contactProcessingThreshold=cfg.contact_processing_threshold_m * S,
                          physicsClientId=c)
        for j in range(n):
            pb.setJointMotorControl2(gid, j, pb.VELOCITY_CONTROL, force=0, physicsClientId=c)
        pb.enableJointForceTorqueSensor(gid, self._payload_link, True, physicsClientId=c)
        self._forces = [f * _F for f in cfg.drive_force_limit_n] + [cfg.drive_torque_limit_nm * _T] * 3
        self._fmax = np.array(self._forces)
        self._spring = cfg.drive_mode == "spring"
        # spring law in cell units: N/m == kg/s^2 at any length scale; N*m/rad scales by S^2
        self._k = np.array(list(cfg.drive_stiffness_n_m) + [cfg.drive_rot_stiffness_nm_rad * _T] * 3)
        self._d = np.array(list(cfg.drive_damping_n_s_m) + [cfg.drive_rot_damping_nms_rad * _T] * 3)
        # gravity feed-forward: the z joint (gantry z = cell -z) carries links 2..6
        m_z = 4 * cfg.carriage_mass_kg + cfg.payload_mass_kg
        self._ff = np.array([0.0, 0.0, -m_z * _GRAVITY_M_S2 * S, 0.0, 0.0, 0.0])
        self._prev_cmd_q = np.zeros(6)
        dt = cfg.time_step_s
        self._dmax = np.array([cfg.max_flange_speed_m_s * S * dt] * 3 + [cfg.max_flange_rate_rad_s * dt] * 3)
        self._pose_cache: tuple[list[float], np.ndarray, np.ndarray] | None = None
        self._weight_n = -cfg.payload_mass_kg * _GRAVITY_M_S2
        self._weight_com_ft_m = tuple(float(v) for v in np.asarray(cfg.payload_com_flange_m)
                                      - np.array([0.0, 0.0, self.ft_in_flange_m]))
        self._kp = [cfg.drive_position_gain] * 6
        self._kd = [cfg.drive_velocity_gain] * 6
        self._motor_vmax = [cfg.position_drive_speed_m_s * S] * 3 + [_MAX_JOINT_SPEED] * 3
        self._joints = list(range(6))

    # ------------------------------------------------------------------ poses
    def goal_flange_pose_cell(self, tool_index: int) -> np.ndarray:
        """Mated end-flange pose (pegs fully in, flange face on the tool face) in the cell, m."""
        return self.T_cell_tool[tool_index] @ T_TOOL_FLANGE_GOAL

    def goal_flange_pose_b(self, tool_index: int) -> np.ndarray:
        """Mated end-flange pose ``T_base_flange`` of tool ``tool_index`` (m)."""
        return self.T_base_cell @ self.goal_flange_pose_cell(tool_index)

    def set_tool_pose(self, tool_index: int, T_cell_tool: np.ndarray) -> None:
        """Move a tool (e.g. randomised rack pose per episode); T in the cell frame, metres."""
        T = np.asarray(T_cell_tool, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise LimitViolation("T_cell_tool must be a finite 4x4 matrix")
        for body in self._tool_ids[tool_index]:
            self._pb.resetBasePositionAndOrientation(
                body, (T[:3, 3] * S).tolist(), _quat_from_matrix(T[:3, :3]),
                physicsClientId=self._cid)
        self.T_cell_tool[tool_index] = T.copy()

    def _q_from_pose_cell(self, T_cell_flange: np.ndarray) -> np.ndarray:
        p_g = _R_CELL_G.T @ (T_cell_flange[:3, 3] * S)
        a, b, cc = _euler_xyz(_R_CELL_G.T @ T_cell_flange[:3, :3])
        return np.array([p_g[0], p_g[1], p_g[2], a, b, cc])

    def _to_cell(self, T: np.ndarray, frame: str) -> np.ndarray:
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise LimitViolation("flange pose must be a finite 4x4 matrix")
        if frame == "base":
            return self._T_cell_base @ T
        if frame == "cell":
            return T
        raise ConfigError(f"frame must be 'base' or 'cell', got {frame!r}")

    def reset_flange(self, T_flange: np.ndarray, frame: str = "base") -> None:
        """Teleport the end flange to a pose (zero velocity) and command it to stay there."""
        q = self._q_from_pose_cell(self._to_cell(T_flange, frame))
        pb, c = self._pb, self._cid
        for j in range(6):
            pb.resetJointState(self._gantry, j, float(q[j]), 0.0, physicsClientId=c)
        self._pose_cache = None
        self._cmd_q[:] = q
        self._cmd_target[:] = q
        self._prev_cmd_q[:] = q
        self._have_cmd = True
        self._apply_motor(q)
        self._last_wrench_ft = self.payload_weight_ft()

    def set_flange_command(self, T_flange: np.ndarray, frame: str = "base") -> None:
        """Commanded end-flange pose (T_base_flange or T_cell_flange, metres) the drive follows."""
        q = self._q_from_pose_cell(self._to_cell(T_flange, frame))
        # unwrap the revolute targets next to the current command
        q[3:] = self._cmd_q[3:] + (q[3:] - self._cmd_q[3:] + np.pi) % (2 * np.pi) - np.pi
        self._cmd_target[:] = q

    def _apply_motor(self, q: np.ndarray) -> None:
        if self._spring:
            return
        pb, gid, c = self._pb, self._gantry, self._cid
        for j in self._joints:  # one call per joint: only setJointMotorControl2 takes maxVelocity
            pb.setJointMotorControl2(gid, j, pb.POSITION_CONTROL, targetPosition=float(q[j]),
                                     targetVelocity=0.0, force=self._forces[j],
                                     positionGain=self._kp[j], velocityGain=self._kd[j],
                                     maxVelocity=self._motor_vmax[j], physicsClientId=c)

    # ------------------------------------------------------------------ stepping
    def step_physics(self, n_steps: int = 1) -> np.ndarray:
        """Advance ``n_steps`` physics steps towards the commanded pose (rate limited).
        Returns the F/T wrench (6,) after the last step: ft_sensor frame, N and N*m."""
        return self._advance(n_steps, self._dmax)

    def _advance(self, n_steps: int, dmax: np.ndarray | float) -> np.ndarray:
        """:meth:`step_physics` with the command's per-step increment limited to ``dmax``
        (cell units and rad per physics step; inf: not limited)."""
        pb, c, gid = self._pb, self._cid, self._gantry
        dt = self.cfg.time_step_s
        joints = self._joints
        # the new target is approached linearly over the n steps (the commanded pose of a
        # real servo is interpolated between control updates, not stepped), rate limited
        inc = np.clip((self._cmd_target - self._cmd_q) / n_steps, -dmax, dmax)
        qd_ff = inc / dt
        spring = self._spring
        k, d, ff, fmax = self._k, self._d, self._ff, self._fmax
        cmd = self._cmd_q
        abs_inc = np.abs(inc)
        self._pose_cache = None
        for _ in range(n_steps):
            remaining = self._cmd_target - cmd
            abs_rem = np.abs(remaining)
            moving = bool(abs_rem.max() > 1e-12)
            if moving:
                self._prev_cmd_q[:] = cmd
                cmd += np.where(abs_rem < abs_inc, remaining, inc)
            if spring:
                sts = pb.getJointStates(gid, joints, physicsClientId=c)
                q = np.array([s_[0] for s_ in sts])
                qd = np.array([s_[1] for s_ in sts])
                tau = k * (cmd - q) + d * ((qd_ff if moving else 0.0) - qd) + ff
                np.clip(tau, -fmax, fmax, out=tau)
                pb.setJointMotorControlArray(gid, joints, pb.TORQUE_CONTROL, forces=tau.tolist(),
                                             physicsClientId=c)
            elif moving:
                self._apply_motor(cmd)
            pb.stepSimulation(physicsClientId=c)
        self.sim_time_s += n_steps * dt
        self._last_wrench_ft = self._read_wrench()
        return self._last_wrench_ft.copy()

    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray:
        """Host interface (``pdlor.sim_hardware.world.ContactModel``) for the metre-scale arm
        world: command ``T_base_flange`` (4x4, m) and advance ``dt_s`` (rounded to whole physics
        steps, at least one). Returns the CONTACT wrench the tool exerts on the sensor, ft_sensor
        frame [N, N, N, N*m, N*m, N*m]: :meth:`contact_wrench_ft`, the contact forces alone. The
        host's sensor already reads its own payload's weight and inertia; the cell's reading
        minus its payload's weight would add the cell payload's inertia a second time.

        The pose is the arm's actual flange, which the arm's own drives keep continuous at
        whatever speed the arm moves, so it is followed without the standalone command rate
        limits (``max_flange_speed_m_s`` is below the arm's speeds: the cell's flange lagged
        the arm's, then jerked to a stop). The first call after construction or :meth:`reset`
        teleports the cell's flange to the commanded pose instead of dragging it there."""
        self.advance(T_base_flange, dt_s)
        return self.contact_wrench_ft()

    def advance(self, T_base_flange: np.ndarray, dt_s: float) -> None:
        """:meth:`step` without the contact wrench (optional host interface): the host calls it
        for the physics steps whose wrench nobody can read, all but the last of one
        ``SimWorld.step(n)``: the sum costs a median 87 us with three pegs on the face
        (``bench/bench_contact_sum.py``), and a daemon tick is two physics steps."""
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise LimitViolation(f"dt_s must be > 0, got {dt_s}")
        if self._pending_teleport:
            self.reset_flange(T_base_flange, "base")
            self._pending_teleport = False
        else:
            self.set_flange_command(T_base_flange, "base")
        self._advance(max(1, int(round(dt_s / self.cfg.time_step_s))), math.inf)

    def reset(self) -> None:
        """Host reset hook: the next :meth:`step` re-seats the flange at its commanded pose."""
        self._pending_teleport = True

    # ------------------------------------------------------------------ readings
    def _read_wrench(self) -> np.ndarray:
        """The F/T reading: PyBullet's joint force/torque sensor on the fixed sensor joint,
        converted to pdlor's convention (tool side on sensor, sensor origin and axes, N, N*m)."""
        pb = self._pb
        r = pb.getJointState(self._gantry, self._payload_link, physicsClientId=self._cid)[2]
        # reaction on the child (payload) link, sensor-joint axes, torque about the payload's
        # centre of mass; the tool side exerts the opposite on the sensor; tau_o = tau_c + c x f
        fx, fy, fz = -r[0] / _F, -r[1] / _F, -r[2] / _F
        cx, cy, cz = self._com_link_m
        return np.array([fx, fy, fz,
                         -r[3] / _T + cy * fz - cz * fy,
                         -r[4] / _T + cz * fx - cx * fz,
                         -r[5] / _T + cx * fy - cy * fx])

    @property
    def wrench_ft(self) -> np.ndarray:
        """Last F/T reading (6,): ft_sensor frame, N and N*m, tool side on sensor."""
        return self._last_wrench_ft.copy()

    def payload_weight_ft(self) -> np.ndarray:
        """Expected reading with no contact at rest: the payload's weight in the sensor frame."""
        return self._pose()[1].copy()

    def joint_positions(self) -> np.ndarray:
        """Gantry joint positions: x, y, z (m, in the gantry frame) and the xyz angles (rad)."""
        q = np.array(self._pose()[0])
        q[:3] /= S
        return q

    def _pose(self) -> tuple[list[float], np.ndarray, np.ndarray]:
        """(joint positions in cell units, payload weight in the sensor frame (6,), T_cell_flange),
        computed once per physics advance (cached until the next step or teleport)."""
        if self._pose_cache is None:
            sts = self._pb.getJointStates(self._gantry, self._joints, physicsClientId=self._cid)
            q = [s[0] for s in sts]
            T = np.eye(4)
            R = _R_CELL_G @ _rot_xyz(q[3], q[4], q[5])
            T[:3, :3] = R
            T[:3, 3] = _R_CELL_G @ np.array(q[:3]) / S
            f = self._weight_n * R[2]  # R^T @ (0, 0, -m g) = -m g * (third row of R)
            cx, cy, cz = self._weight_com_ft_m
            w = np.array([f[0], f[1], f[2], cy * f[2] - cz * f[1], cz * f[0] - cx * f[2],
                          cx * f[1] - cy * f[0]])
            self._pose_cache = (q, w, T)
        return self._pose_cache

    def flange_pose_cell(self) -> np.ndarray:
        """Actual end-flange pose in the cell frame (4x4, m)."""
        return self._pose()[2].copy()

    def flange_pose_b(self) -> np.ndarray:
        """Actual end-flange pose ``T_base_flange`` (4x4, m)."""
        return self.T_base_cell @ self.flange_pose_cell()

    def ft_pose_b(self) -> np.ndarray:
        """Actual sensor pose ``T_base_ft_sensor`` (4x4, m)."""
        T = self.flange_pose_b()
        T[:3, 3] += T[:3, :3] @ np.array([0.0, 0.0, self.ft_in_flange_m])
        return T

    def peg_tips_cell(self) -> np.ndarray:
        """Peg tip centres in the cell frame, (n_pegs, 3), m."""
        T = self.flange_pose_cell()
        L = self.geometry.peg_length_m
        local = np.column_stack([self.peg_xy_m, np.full(self.n_pegs, L)])
        return (T[:3, :3] @ local.T).T + T[:3, 3]

    def peg_depths_m(self, tool_index: int) -> np.ndarray:
        """Depth of each peg's tip centre below the tool face (m, positive = inside), measured
        along the tool's z axis; and the radial offset from its hole axis is in :meth:`peg_offsets_m`."""
        T = self.T_cell_tool[tool_index]
        tips_t = (T[:3, :3].T @ (self.peg_tips_cell() - T[:3, 3]).T).T
        return -tips_t[:, 2]

    def peg_offsets_m(self, tool_index: int) -> np.ndarray:
        """Radial distance of each peg tip centre from its hole's axis (m)."""
        T = self.T_cell_tool[tool_index]
        tips_t = (T[:3, :3].T @ (self.peg_tips_cell() - T[:3, 3]).T).T
        holes = np.asarray(tool_hole_positions_m(self.tool_geometry.peg_positions_m))
        return np.linalg.norm(tips_t[:, :2] - holes, axis=1)

    def contact_summary(self) -> tuple[float, float, int]:
        """(sum of contact normal forces on the payload in N, deepest penetration in m (>= 0),
        number of contact points)."""
        pts = self._pb.getContactPoints(bodyA=self._gantry, linkIndexA=self._payload_link,
                                        physicsClientId=self._cid)
        if not pts:
            return 0.0, 0.0, 0
        fn = sum(p[9] for p in pts) / _F
        pen = max(0.0, -min(p[8] for p in pts)) / S
        return float(fn), float(pen), len(pts)

    def contact_wrench_ft(self) -> np.ndarray:
        """Independent check of the sensor: the contact forces on the payload (normal + both
        friction directions) summed into a wrench at the sensor origin in ft_sensor axes,
        N and N*m, as the force the environment exerts on the tool (so, at rest,
        ``wrench_ft ~= payload_weight_ft() + contact_wrench_ft()``)."""
        pb = self._pb
        pts = pb.getContactPoints(bodyA=self._gantry, linkIndexA=self._payload_link,
                                  physicsClientId=self._cid)
        T = self.flange_pose_cell()
        R = T[:3, :3]
        p_ft = T[:3, 3] * S + R @ np.array([0.0, 0.0, self.ft_in_flange_m * S])
        f = np.zeros(3)
        tau = np.zeros(3)
        if pts:
            # All points at once (a loop with np.cross per point took a median 0.6 ms, up to
            # 1.8 ms for 80 points, then twice per daemon tick: bench/bench_contact_sum.py); the
            # same operations in the same order, summed one point after the other (cumsum), so
            # the result is bit for bit the loop's.
            a = np.array([(p[9], *p[7], p[10], *p[11], p[12], *p[13], *p[5]) for p in pts])
            # normal on B points from B to A: force on A (payload) is +fn * n; PyBullet reports
            # the friction impulses along its lateral directions as acting on B
            fv = a[:, 0:1] * a[:, 1:4] - a[:, 4:5] * a[:, 5:8] - a[:, 8:9] * a[:, 9:12]
            r = a[:, 12:15] - p_ft
            tv = np.empty_like(fv)  # r x fv, as np.cross computes it, without its axis juggling
            tv[:, 0] = r[:, 1] * fv[:, 2] - r[:, 2] * fv[:, 1]
            tv[:, 1] = r[:, 2] * fv[:, 0] - r[:, 0] * fv[:, 2]
            tv[:, 2] = r[:, 0] * fv[:, 1] - r[:, 1] * fv[:, 0]
            zero = np.zeros((1, 3))
            f = np.cumsum(np.vstack([zero, fv]), axis=0)[-1]
            tau = np.cumsum(np.vstack([zero, tv]), axis=0)[-1]
        return np.concatenate([R.T @ f / _F, R.T @ tau / _T])

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self._cid is not None and self._cid >= 0:
            try:
                self._pb.disconnect(physicsClientId=self._cid)
            except Exception:  # noqa: BLE001 - already gone
                pass
            self._cid = -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


def contact_wrench_ft_per_point(cell: ContactCell) -> np.ndarray:
    """:meth:`ContactCell.contact_wrench_ft` as first written, one contact point at a time with
    ``np.cross``: the definition the fast sum must equal bit for bit (slow: a median 0.6 ms for
    three pegs on the face; for checks and ``bench/bench_contact_sum.py``)."""
    pts = cell._pb.getContactPoints(bodyA=cell._gantry, linkIndexA=cell._payload_link,
                                    physicsClientId=cell._cid)
    T = cell.flange_pose_cell()
    R = T[:3, :3]
    p_ft = T[:3, 3] * S + R @ np.array([0.0, 0.0, cell.ft_in_flange_m * S])
    f, tau = np.zeros(3), np.zeros(3)
    for p in pts:
        fv = p[9] * np.asarray(p[7]) - p[10] * np.asarray(p[11]) - p[12] * np.asarray(p[13])
        f += fv
        tau += np.cross(np.asarray(p[5]) - p_ft, fv)
    return np.concatenate([R.T @ f / _F, R.T @ tau / _T])


class StepOnlyModel:
    """A hosted cell behind the bare ``ContactModel`` interface (``step`` and ``reset``, no
    ``advance``): its host sums the contact points after every physics step, as before
    :meth:`ContactCell.advance`. The reference for checks and ``bench/bench_hosted_cell.py``;
    ``steps`` counts the calls."""

    def __init__(self, cell: ContactCell) -> None:
        self.cell = cell
        self.steps = 0

    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray:
        self.steps += 1
        return self.cell.step(T_base_flange, dt_s)

    def reset(self) -> None:
        self.cell.restore_initial_state()  # what SimWorld.reset does for its own hosted cell
        self.cell.reset()


@dataclass
class ProbeResult:
    """Outcome of one :func:`insertion_probe` run (SI)."""

    first_contact_depth_m: float
    """Tip-centre depth below the tool face when the contact normal force first exceeded
    ``contact_threshold_n`` (inf if never)."""
    final_depth_m: float
    """Tip-centre depth at the end of the hold."""
    depth_before_hold_m: float
    """Tip-centre depth when the commanded descent ended (progress during the hold = final - this)."""
    max_penetration_m: float
    """Deepest interpenetration seen (tunnelling check)."""
    peak_normal_force_n: float
    """Largest summed contact normal force."""
    final_wrench_ft: np.ndarray
    """F/T reading at the end (ft_sensor frame, N, N*m)."""
    final_force_rise_n: float
    """|F| at the end minus |F| of the payload weight: > 0 when pressing/jammed."""
    max_speed_m_s: float
    """Largest peg-tip speed seen (explosion check)."""
    finite: bool
    """No NaN/inf anywhere in poses and wrenches."""


def insertion_probe(
    cell: ContactCell,
    *,
    tilt_rad: float,
    offset_m: float,
    direction_rad: float,
    start_height_m: float = 0.0005,
    target_depth_m: float = 0.012,
    fast_until_depth_m: float = -0.0005,
    fast_speed_m_s: float = 0.04,
    slow_speed_m_s: float = 0.01,
    hold_s: float = 0.05,
    control_dt_s: float = 0.002,
    contact_threshold_n: float = 1.0,
    tool_index: int = 0,
) -> ProbeResult:
    """Drive a peg (one-peg cell: peg 0) straight down into hole 0 of ``tool_index``.

    The peg axis is tilted by ``tilt_rad`` so that its tip is displaced towards
    ``direction_rad`` (angle in the tool's xy plane) and the tip centre starts ``offset_m``
    from the hole axis in that same direction, ``start_height_m`` above the face (the geometry of
    perf_probe.md 4b, where h1 = (R + off - r/cos th)/tan th). The commanded tip descends at
    ``fast_speed_m_s`` until the tip is ``fast_until_depth_m`` deep, then at ``slow_speed_m_s``
    to ``target_depth_m``, and is held for ``hold_s``. Monitoring every ``control_dt_s``.
    """
    T_tool = cell.T_cell_tool[tool_index]
    hole = np.asarray(tool_hole_positions_m(cell.tool_geometry.peg_positions_m)[0])
    u_t = np.array([math.cos(direction_rad), math.sin(direction_rad), 0.0])
    axis_t = np.array([-u_t[1], u_t[0], 0.0])  # z x u
    G = T_tool @ T_TOOL_FLANGE_GOAL
    from pdlor.geometry import rotvec_to_matrix

    R_tilt = rotvec_to_matrix(-(T_tool[:3, :3] @ axis_t) * tilt_rad)
    R = R_tilt @ G[:3, :3]
    L = cell.geometry.peg_length_m
    peg0 = np.array([cell.peg_xy_m[0][0], cell.peg_xy_m[0][1], L])

    def pose_for_tip_depth(depth: float) -> np.ndarray:
        tip_t = np.array([hole[0], hole[1], -depth]) + u_t * offset_m
        tip_c = T_tool[:3, :3] @ tip_t + T_tool[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tip_c - R @ peg0
        return T

    depth_cmd = -start_height_m
    cell.reset_flange(pose_for_tip_depth(depth_cmd), frame="cell")
    n_sub = max(1, int(round(control_dt_s / cell.cfg.time_step_s)))
    first = math.inf
    max_pen = 0.0
    peak_fn = 0.0
    max_v = 0.0
    finite = True
    prev_tip = cell.peg_tips_cell()[0]

    def monitor() -> None:
        nonlocal first, max_pen, peak_fn, max_v, finite, prev_tip
        fn, pen, _ = cell.contact_summary()
        tip = cell.peg_tips_cell()[0]
        d = float(cell.peg_depths_m(tool_index)[0])
        if fn > contact_threshold_n and first == math.inf:
            first = d
        max_pen = max(max_pen, pen)
        peak_fn = max(peak_fn, fn)
        max_v = max(max_v, float(np.linalg.norm(tip - prev_tip)) / control_dt_s)
        prev_tip = tip
        if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(cell.wrench_ft))):
            finite = False

    while depth_cmd < target_depth_m and finite:
        v = fast_speed_m_s if depth_cmd < fast_until_depth_m else slow_speed_m_s
        depth_cmd = min(target_depth_m, depth_cmd + v * control_dt_s)
        cell.set_flange_command(pose_for_tip_depth(depth_cmd), frame="cell")
        cell.step_physics(n_sub)
        monitor()
    before_hold = float(cell.peg_depths_m(tool_index)[0])
    for _ in range(int(round(hold_s / control_dt_s))):
        cell.step_physics(n_sub)
        monitor()
    w = cell.wrench_ft
    rise = float(np.linalg.norm(w[:3]) - np.linalg.norm(cell.payload_weight_ft()[:3]))
    return ProbeResult(first, float(cell.peg_depths_m(tool_index)[0]), before_hold, max_pen, peak_fn,
                       w, rise, max_v, finite and bool(np.all(np.isfinite(w))))
