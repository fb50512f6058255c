"""One headless PyBullet world of the robot cell: UR10 + F/T sensor + peg flange, tool rack, camera.

Frames and scale
----------------
Metres, seconds, newtons. The PyBullet world frame *is* the URDF ``world`` frame, which equals
the URDF ``base_link``. The UR controller ``base`` frame (what :mod:`pdlor.kinematics` and the
robot report) is ``base_link`` rotated 180 degrees about z: ``T_world_base = Rz(pi)``. Every pose
this module returns is in ``base`` (``T_base_<child>``); arm poses go through
:meth:`pdlor.kinematics.UR10Kinematics.fk` so that the simulated and the real robot report
identical numbers for identical joint angles.

What is in the world
--------------------
* the UR10 (``example-robot-data`` URDF), joints driven in ``POSITION_CONTROL`` with UR-like
  force limits; behind ``tool0`` a generated chain: the F/T sensor joint (fixed, with
  ``enableJointForceTorqueSensor``) at ``ToolGeometry.ft_offset_m``, the end flange (its face at
  ``flange_offset_m``) and the pegs (12.86 mm x 14.40 mm, paper Table 2);
* a floor/platform at ``z = floor_height_m`` (base frame), a tool rack on it, and tool flanges
  with blind holes (13.00 mm x 18.60 mm) that match the peg pattern. Collision of the tool
  flanges is the rendered surface, holes included, as one concave triangle mesh; it is
  coarse all the same (at metre scale Bullet's collision margins act as a 0.3-0.9 mm chamfer,
  against a 0.07 mm clearance), so millimetre contact is the job of a separate contact model
  (:meth:`SimWorld.set_contact_model`), which then also disables the coarse collisions of the
  tool with the tool flanges so the two do not fight;
* a camera fixed to the base at ``UR10Kinematics.T_base_camera`` (``camera_color_optical``:
  x right, y down, z forward), rendered on request with ``ER_TINY_RENDERER``.

Colours are distinct per class (``CLASS_COLOURS_RGBA``) and every rendered pixel can be traced to
its class and instance through the segmentation mask (:meth:`SimWorld.boxes_from_segmentation`),
so the renders double as a labelled detector data set.

Time
----
``world.step(n)`` advances ``n`` physics steps of ``physics_dt_s`` (1 ms) and the world's
:class:`~pdlor.clock.SteppedClock`. Nothing else advances time. Hold ``world.lock`` when touching
the world from another thread (the devices do so themselves).
"""

from __future__ import annotations

import math
import tempfile
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pybullet as pb

from pdlor.clock import SteppedClock
from pdlor.config import check_finite_fields, check_ranges
from pdlor.errors import ConfigError, LimitViolation, NotConnectedError
from pdlor.geometry import matrix_to_quat, quat_to_matrix
from pdlor.kinematics import JOINT_NAMES, ToolGeometry, UR10Kinematics, resolved_urdf_path
from pdlor.sim_hardware.contact_cell import ContactCellConfig
from pdlor.sim_hardware.meshes import Mesh, cylinder, flange_with_holes, write_obj
from pdlor.sim_hardware.tool_geometry import PegHoleGeometry

if TYPE_CHECKING:
    from pdlor.drivers.base import DeviceSet
    from pdlor.sim_hardware.devices import SimArm, SimCamera, SimForceTorque

GRAVITY_M_S2 = 9.80665

#: Colour per semantic class (RGBA, 0..1). Kept far apart in hue so a detector (and a human) can
#: tell them apart in the renders.
CLASS_COLOURS_RGBA: dict[str, tuple[float, float, float, float]] = {
    "flange": (0.95, 0.55, 0.10, 1.0),  # orange: tool flanges and the arm's end flange
    "peg": (0.80, 0.82, 0.88, 1.0),  # bright steel
    "hole": (0.04, 0.04, 0.05, 1.0),  # near black
    "rack": (0.15, 0.35, 0.75, 1.0),  # blue
    "sensor": (0.25, 0.25, 0.28, 1.0),  # dark grey (not a detector class)
    "floor": (0.55, 0.52, 0.45, 1.0),  # grey-beige (not a detector class)
}
#: The classes :meth:`SimWorld.boxes_from_segmentation` reports.
DETECTOR_CLASSES = ("flange", "peg", "hole", "rack")


class ContactModel(Protocol):
    """A millimetre-accurate contact model driven by the arm (implemented elsewhere).

    ``step`` gets ``T_base_flange`` (4x4, metres) each physics step and returns the contact
    wrench ``[fx, fy, fz, tx, ty, tz]`` (N, N*m) that the tool exerts on the sensor, expressed in
    the ``ft_sensor`` frame; the world adds it to the payload wrench the F/T sensor reads. An
    optional ``reset()`` is called by :meth:`SimWorld.reset`. An optional ``advance(T_base_flange,
    dt_s)`` is ``step`` without the wrench: :meth:`SimWorld.step` calls it for all but the last
    physics step of one call, whose wrenches nobody can read (the world's lock is held
    throughout), and ``step`` for the last.
    """

    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray: ...


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ToolPlacement:
    """Where one tool flange sits on the rack, in the rack frame (top face centre of the rack)."""

    x_m: float
    """Along the rack's x axis, metres."""
    y_m: float = 0.0
    """Along the rack's y axis, metres."""
    yaw_rad: float = 0.0
    """Rotation of the hole pattern about the vertical, radians."""


@dataclass(frozen=True)
class SimWorldConfig:
    """Everything that defines the simulated cell. Lengths in metres, angles in radians, base
    frame unless a name says otherwise."""

    physics_dt_s: float = 0.001
    """Physics step. 1 ms (1 kHz) is what the UR10 arm world was validated at."""
    solver_iterations: int = 50
    """Constraint solver iterations per step (PyBullet default 50)."""
    gravity_m_s2: float = GRAVITY_M_S2
    """Gravity magnitude, acting along -z of the base frame."""
    q_home_rad: tuple[float, float, float, float, float, float] = (
        -2.9586, -1.8456, 2.1917, -1.9169, -1.5708, -1.3878,
    )
    """Initial joint positions: tool0 about 0.25 m above the middle tool flange, pointing down."""
    joint_position_gain: float = 0.1
    """PyBullet POSITION_CONTROL position gain (fraction of the position error corrected per
    step, as a velocity target)."""
    joint_velocity_gain: float = 1.0
    """PyBullet POSITION_CONTROL velocity gain."""
    joint_force_limit_nm: tuple[float, float, float, float, float, float] = (
        330.0, 330.0, 150.0, 54.0, 54.0, 54.0,
    )
    """Joint torque limits (UR10 rated joint torques, as in the URDF)."""
    ft_body_mass_kg: float = 0.03
    """Mass of the sensor half beyond its measurement plane (counts as payload)."""
    flange_mass_kg: float = 0.35
    """Mass of the end flange that carries the pegs."""
    flange_radius_m: float = 0.045
    """Radius of the arm's end flange (and of each tool flange)."""
    peg_mass_kg: float = 0.015
    """Mass of one peg (steel, 12.86 x 14.4 mm is about 15 g)."""
    peg_diameter_m: float = 0.01286
    """Peg diameter, paper Table 2."""
    hole_diameter_m: float = 0.013
    """Hole diameter in the tool flanges, paper Table 2."""
    hole_depth_m: float = 0.0186
    """Hole depth in the tool flanges, paper Table 2."""
    tool_flange_thickness_m: float = 0.025
    """Thickness of a tool flange (must exceed the hole depth)."""
    floor_height_m: float = 0.0
    """Height of the floor/platform the rack stands on (base frame z)."""
    rack_pose_b: tuple[Vec3, Vec3] = ((0.45, 0.25, 0.10), (0.0, 0.0, 0.0))
    """Rack frame (centre of the rack's top face), (xyz m, roll-pitch-yaw rad) in base."""
    rack_size_m: Vec3 = (0.50, 0.16, 0.02)
    """Rack top plate size (x, y, thickness); legs reach down to the floor."""
    tools: tuple[ToolPlacement, ...] = (
        ToolPlacement(-0.15), ToolPlacement(0.0), ToolPlacement(0.15),
    )
    """Tool flanges standing on the rack (1 to 5)."""
    camera_width_px: int = 640
    """Rendered image width (D435i colour: 640 or 320 at 69 deg HFOV)."""
    camera_height_px: int = 480
    """Rendered image height."""
    camera_hfov_deg: float = 69.0
    """Horizontal field of view; fx = fy = (width/2) / tan(hfov/2), principal point centred."""
    camera_near_m: float = 0.05
    """Near clip plane of the renderer."""
    camera_far_m: float = 10.0
    """Far clip plane of the renderer (nothing beyond it is seen)."""
    depth_min_m: float = 0.2
    """Closer than this the depth sensor returns 0 (D435i min-Z is about 0.18-0.28 m)."""
    depth_max_m: float = 6.0
    """Farther than this depth returns 0."""
    depth_noise_z2_1_m: float = 0.0
    """Depth noise standard deviation per z^2: sigma_m = coeff * z_m**2 (D435i about 0.002-0.004)."""
    depth_hole_fraction: float = 0.0
    """Fraction of depth pixels randomly set to 0 (no return), 0 to 1."""
    depth_unit_m: float = 0.0
    """Depth quantisation step (D435i: 0.001); 0 keeps float depth."""
    camera_shadows: bool = False
    """Cast shadows in the renders (slower)."""
    light_direction: Vec3 = (0.4, -0.6, 1.0)
    """Light direction (towards the light) in the base frame."""
    ft_noise_force_std_n: float = 0.0
    """Gaussian noise added to each force reading (ATI Mini45 about 0.02-0.06 N)."""
    ft_noise_torque_std_nm: float = 0.0
    """Gaussian noise added to each torque reading."""
    servo_accel_limit_rad_s2: float = 15.0
    """Acceleration limit of the servo set-point filter (servo_joint), every joint."""
    servo_blend_s: float = 0.004
    """Time constant with which the servo set-point closes a small gap to the target."""
    protective_stop_decel_rad_s2: float = 10.0
    """Deceleration of a protective stop (leading joint)."""
    move_pose_rot_speed_rad_s: float = 1.0
    """Angular speed cap of a Cartesian move (move_pose) for the orientation change."""
    move_pose_rot_accel_rad_s2: float = 4.0
    """Angular acceleration cap of a Cartesian move."""
    move_pose_waypoint_dt_s: float = 0.004
    """Time between the IK waypoints of a Cartesian move (joint-linear in between)."""
    seed: int = 0
    """Seed of the sensor noise: the F/T sensor and the camera's depth each draw from their own
    stream spawned from it (rendering never shifts the F/T noise); the streams run on across
    world resets."""
    tool_geometry: ToolGeometry = field(default_factory=ToolGeometry)
    """Tool geometry shared with the kinematics (F/T offset, flange offset, pegs, camera pose)."""
    contact_cell: bool = False
    """Host the millimetre contact cell (:class:`~pdlor.sim_hardware.contact_cell.ContactCell`)
    as the world's contact model: one cell tool per entry of ``tools``, aligned with the tool
    flanges' holes; the F/T sensor then reads the cell's contact wrench (coarse tool contacts
    off). Each :meth:`SimWorld.reset` rebuilds the cell's world (episodes stay independent)."""
    contact_cell_config: ContactCellConfig = field(default_factory=ContactCellConfig)
    """Physics and drive of the hosted contact cell (``contact_cell = true`` only)."""
    contact_cell_geometry: PegHoleGeometry = field(default_factory=PegHoleGeometry)
    """Peg/hole geometry of the hosted contact cell (Table 2; ``polygon_sides``, ``chamfer_m``)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        inf = math.inf
        check_ranges(self, {
            "gravity_m_s2": (0.0, 100.0), "solver_iterations": (1, 10_000),
            "joint_position_gain": (1e-6, 10.0), "joint_velocity_gain": (1e-6, 10.0),
            "joint_force_limit_nm": (1e-3, 1e5), "ft_body_mass_kg": (1e-6, 100.0),
            "flange_mass_kg": (1e-6, 100.0), "peg_mass_kg": (1e-6, 100.0), "flange_radius_m": (1e-4, 1.0),
            "peg_diameter_m": (1e-4, 1.0), "hole_diameter_m": (1e-4, 1.0), "hole_depth_m": (1e-4, 1.0),
            "tool_flange_thickness_m": (1e-4, 1.0), "camera_width_px": (16, 4096), "camera_height_px": (16, 4096),
            "camera_hfov_deg": (1.0, 170.0), "camera_near_m": (1e-4, inf), "camera_far_m": (1e-3, inf),
            "depth_min_m": (0.0, inf), "depth_max_m": (1e-3, inf), "depth_noise_z2_1_m": (0.0, 1.0),
            "depth_unit_m": (0.0, 0.1), "ft_noise_force_std_n": (0.0, 1e3), "ft_noise_torque_std_nm": (0.0, 1e3),
            "servo_accel_limit_rad_s2": (1e-3, 1e4), "servo_blend_s": (1e-5, 1.0),
            "protective_stop_decel_rad_s2": (1e-3, 1e4), "move_pose_rot_speed_rad_s": (1e-4, 100.0),
            "move_pose_rot_accel_rad_s2": (1e-4, 1e4), "move_pose_waypoint_dt_s": (1e-4, 1.0),
            "seed": (0, 2**63 - 1),
        })
        if self.camera_near_m >= self.camera_far_m or self.depth_min_m >= self.depth_max_m:
            raise ConfigError("camera_near_m must be below camera_far_m, and depth_min_m below depth_max_m")
        if not (0.0 < self.physics_dt_s <= 0.01):
            raise ConfigError(f"physics_dt_s must be in (0, 0.01], got {self.physics_dt_s}")
        if len(self.q_home_rad) != 6 or len(self.joint_force_limit_nm) != 6:
            raise ConfigError("q_home_rad and joint_force_limit_nm need 6 values")
        if not 1 <= len(self.tools) <= 5:
            raise ConfigError(f"tools: 1 to 5 tool flanges, got {len(self.tools)}")
        if not 0.0 <= self.depth_hole_fraction <= 1.0:
            raise ConfigError("depth_hole_fraction must be in [0, 1]")
        if self.hole_depth_m >= self.tool_flange_thickness_m:
            raise ConfigError("tool_flange_thickness_m must exceed hole_depth_m")
        if self.hole_diameter_m <= self.peg_diameter_m:
            raise ConfigError("hole_diameter_m must exceed peg_diameter_m")
        if self.contact_cell and any(abs(a) > 1e-12 for a in self.rack_pose_b[1][:2]):
            raise ConfigError("contact_cell needs a level rack (rack_pose_b roll and pitch 0): the "
                              "cell's gravity acts along its own -z")


# ----------------------------------------------------------------------------- helpers

_RZ_PI = np.diag([-1.0, -1.0, 1.0, 1.0])
T_WORLD_BASE = _RZ_PI.copy()
"""Pose of the controller base in the PyBullet world (= URDF base_link): Rz(pi)."""
T_BASE_WORLD = _RZ_PI.copy()  # Rz(pi) is its own inverse
_TINY_RENDERER_PIXEL_OFFSET = (0.0, 1.0)
"""(x, y) pixel offset between pinhole coordinates and PyBullet's tiny renderer raster."""


def world_payload_ft(cfg: SimWorldConfig) -> tuple[float, tuple[float, float, float]]:
    """Mass (kg) and centre of mass in the ``ft_sensor`` frame (m) of everything the simulated
    F/T sensor carries (the sensor's outer half, the end flange, the pegs), from the same
    numbers the tool's URDF is generated from: the payload a pipeline compensates on this
    world (``[pipeline.wrench]``; the daemon fills it in for ``--hardware sim``)."""
    parts = _tool_parts(cfg)
    m = sum(p[0] for p in parts)
    com = tuple(float(sum(p[0] * p[1][i] for p in parts) / m) for i in range(3))
    return float(m), com  # type: ignore[return-value]


_SENSOR_RADIUS_M = 0.0225


def _tool_parts(cfg: SimWorldConfig) -> list[tuple[float, tuple[float, float, float], float, float]]:
    """The rigid tool on the sensor joint, part by part: ``(mass kg, centre of mass in
    ft_sensor m, radius m, height m)`` of the sensor's outer half, the end flange and each peg,
    each a solid cylinder about z."""
    g = cfg.tool_geometry
    flange_h = g.flange_offset_m - 2.0 * g.ft_offset_m
    d = g.flange_offset_m - g.ft_offset_m  # sensor -> flange face
    L = g.peg_length_m
    parts = [(cfg.ft_body_mass_kg, (0.0, 0.0, g.ft_offset_m / 2.0), _SENSOR_RADIUS_M, g.ft_offset_m),
             (cfg.flange_mass_kg, (0.0, 0.0, d - flange_h / 2.0), cfg.flange_radius_m, flange_h)]
    parts += [(cfg.peg_mass_kg, (x, y, d + L / 2.0), cfg.peg_diameter_m / 2.0, L) for x, y in g.peg_positions_m]
    return parts


def rpy_matrix(xyz: Vec3, rpy: Vec3) -> np.ndarray:
    """4x4 from xyz and roll-pitch-yaw (URDF convention, R = Rz(y) Ry(p) Rx(r))."""
    T = np.eye(4)
    T[:3, :3] = np.array(pb.getMatrixFromQuaternion(pb.getQuaternionFromEuler(rpy))).reshape(3, 3)
    T[:3, 3] = xyz
    return T


def _pose_matrix(pos: tuple[float, ...], quat_xyzw: tuple[float, ...]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.asarray(quat_xyzw, dtype=np.float64))
    T[:3, 3] = pos
    return T


def _pq(T: np.ndarray) -> tuple[list[float], list[float]]:
    return T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()


def _tool_meshes(cfg: SimWorldConfig) -> tuple[Path, Path, Path]:
    """OBJ files of the sensor body, the end flange and one peg, each in its own frame."""
    g = cfg.tool_geometry
    flange_h = g.flange_offset_m - 2.0 * g.ft_offset_m
    return (write_obj(cylinder(_SENSOR_RADIUS_M, -g.ft_offset_m, g.ft_offset_m), "ft_sensor"),
            write_obj(cylinder(cfg.flange_radius_m, -flange_h, 0.0, 64), "end_flange"),
            write_obj(cylinder(cfg.peg_diameter_m / 2.0, -g.peg_length_m, 0.0, 32), "peg"))


def _tool_frames(cfg: SimWorldConfig) -> dict[str, np.ndarray]:
    """``T_ft_sensor_frame`` of the end flange (peg face) and of each peg (tip)."""
    g = cfg.tool_geometry
    d_f = g.flange_offset_m - g.ft_offset_m  # sensor frame to the peg face, along z
    out = {"end_flange": rpy_matrix((0.0, 0.0, d_f), (0.0, 0.0, 0.0))}
    for i, (x, y) in enumerate(g.peg_positions_m):
        out[f"peg{i}"] = rpy_matrix((x, y, d_f + g.peg_length_m), (0.0, 0.0, 0.0))
    return out


def _tool_inertia(cfg: SimWorldConfig) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass (kg), centre of mass (m) and inertia tensor about it (kg*m^2) of the rigid tool that
    hangs on the sensor joint: the sensor's outer half, the end flange and the pegs, axes and
    origin of the ``ft_sensor`` frame (:func:`_tool_parts`)."""
    parts = _tool_parts(cfg)
    mass = sum(p[0] for p in parts)
    com = sum(m * np.asarray(c) for m, c, _, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, r, h in parts:
        d = np.asarray(c) - com
        ixx = m * (3.0 * r * r + h * h) / 12.0
        inertia += np.diag((ixx, ixx, m * r * r / 2.0)) + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def tool_frame_links(cfg: SimWorldConfig) -> tuple[str, ...]:
    """The tool's links that the physics model folds into the sensor's outer link,
    ``end_flange`` and ``peg<i>``: the tool beyond the sensing element is one rigid body, and
    every fixed link of a PyBullet multibody costs time in each step (the end flange and three
    pegs were about a quarter of the arm's step). :meth:`SimWorld.link_pose_b` answers for
    their frames, and the camera draws them as visual bodies that follow the sensor link, so
    that segmentation still tells each peg."""
    return ("end_flange", *(f"peg{i}" for i in range(len(cfg.tool_geometry.peg_positions_m))))


def _tool_urdf(cfg: SimWorldConfig) -> str:
    """URDF snippet appended to the UR10: tool0 -> ft_sensor (the sensor's outer half, the end
    flange and the pegs: one rigid body, collision shapes of the flange and the pegs) and the
    frame-only links end_flange and peg<i>, which the physics model leaves out."""
    g = cfg.tool_geometry
    c = CLASS_COLOURS_RGBA

    def rgba(name: str) -> str:
        return " ".join(f"{v:.3f}" for v in c[name])

    def xyz(T: np.ndarray) -> str:
        return " ".join(f"{v:.17g}" for v in T[:3, 3])

    flange_h = g.flange_offset_m - 2.0 * g.ft_offset_m
    if flange_h <= 0.002:
        raise ConfigError("ToolGeometry: flange_offset_m must exceed 2*ft_offset_m + 2 mm")
    rf = cfg.flange_radius_m
    rp = cfg.peg_diameter_m / 2.0
    L = g.peg_length_m
    sensor_mesh, _, _ = _tool_meshes(cfg)
    frames = _tool_frames(cfg)
    mass, com, inertia = _tool_inertia(cfg)
    (ixx, ixy, ixz), (_, iyy, iyz), (_, _, izz) = inertia.tolist()
    collisions = f"""
    <collision><origin xyz="{xyz(frames['end_flange'] @ rpy_matrix((0, 0, -flange_h / 2), (0, 0, 0)))}"/>
      <geometry><cylinder radius="{rf}" length="{flange_h:.17g}"/></geometry></collision>"""
    for i in range(len(g.peg_positions_m)):
        collisions += f"""
    <collision><origin xyz="{xyz(frames[f'peg{i}'] @ rpy_matrix((0, 0, -L / 2), (0, 0, 0)))}"/>
      <geometry><cylinder radius="{rp:.17g}" length="{L:.17g}"/></geometry></collision>"""
    # Link frames: ft_sensor at the measurement plane; end_flange at the peg face; pegs at tips.
    s = f"""
  <link name="ft_sensor">
    <inertial><origin xyz="{' '.join(f'{v:.17g}' for v in com)}"/><mass value="{mass:.17g}"/>
      <inertia ixx="{ixx:.17g}" iyy="{iyy:.17g}" izz="{izz:.17g}" ixy="{ixy:.17g}" ixz="{ixz:.17g}" iyz="{iyz:.17g}"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><mesh filename="{sensor_mesh}"/></geometry>
      <material name="pdlor_sensor"><color rgba="{rgba('sensor')}"/></material></visual>{collisions}
  </link>
  <joint name="ft_sensor_joint" type="fixed">
    <parent link="tool0"/><child link="ft_sensor"/><origin xyz="0 0 {g.ft_offset_m:.9g}" rpy="0 0 0"/>
  </joint>
  <link name="end_flange"/>
  <joint name="end_flange_joint" type="fixed">
    <parent link="ft_sensor"/><child link="end_flange"/><origin xyz="{xyz(frames['end_flange'])}" rpy="0 0 0"/>
  </joint>
"""
    for i, (x, y) in enumerate(g.peg_positions_m):
        s += f"""
  <link name="peg{i}"/>
  <joint name="peg{i}_joint" type="fixed">
    <parent link="end_flange"/><child link="peg{i}"/><origin xyz="{x:.17g} {y:.17g} {L:.17g}" rpy="0 0 0"/>
  </joint>
"""
    return s


FRAME_ONLY_LINKS = ("world", "base", "ee_link", "tool0")
"""Links of the UR10 URDF that are only frames (no mass; ``ee_link``'s 1 cm collision cube lies
inside the F/T sensor). The physics model leaves them out: every link of a PyBullet multibody,
fixed or not, costs time in each step (these four were about a fifth of the arm's step). Their
children hang on their parents with the composed origin, and :meth:`SimWorld.link_pose_b`
still answers for them. Pinocchio keeps them all."""


def _origin(el: ET.Element | None) -> np.ndarray:
    if el is None:
        return np.eye(4)
    xyz = tuple(float(v) for v in el.get("xyz", "0 0 0").split())
    rpy = tuple(float(v) for v in el.get("rpy", "0 0 0").split())
    return rpy_matrix(xyz, rpy)


def _lean_urdf(text: str, drop: tuple[str, ...] = FRAME_ONLY_LINKS) -> tuple[str, dict[str, tuple[str, np.ndarray]]]:
    """``text`` without the links ``drop`` (and their joints); returns the URDF and, per dropped
    link, ``(parent link, T_parent_link)``. A dropped link must be massless and hang on a fixed
    joint; a dropped root must have one fixed child joint with an identity origin (the URDF's
    ``world``): its child becomes the root."""
    root = ET.fromstring(text)
    joints = root.findall("joint")
    links = {el.get("name"): el for el in root.findall("link")}
    frames: dict[str, tuple[str, np.ndarray]] = {}
    for name in drop:
        if name not in links:
            continue
        mass = links[name].find("inertial/mass")
        if mass is not None and float(mass.get("value", "0")) > 0.0:
            raise ConfigError(f"URDF link {name!r} carries mass; it cannot be left out")
        j_in = next((j for j in joints if j.find("child").get("link") == name), None)  # type: ignore[union-attr]
        j_out = [j for j in joints if j.find("parent").get("link") == name]  # type: ignore[union-attr]
        if j_in is None:  # the root
            if len(j_out) != 1 or j_out[0].get("type") != "fixed" or \
                    not np.allclose(_origin(j_out[0].find("origin")), np.eye(4), atol=1e-12):
                raise ConfigError(f"URDF root {name!r} is not a bare frame with one fixed child")
            root.remove(j_out[0])
            joints.remove(j_out[0])
        else:
            if j_in.get("type") != "fixed":
                raise ConfigError(f"URDF link {name!r}: its joint is not fixed; it cannot be left out")
            parent = j_in.find("parent").get("link")  # type: ignore[union-attr]
            T_pl = _origin(j_in.find("origin"))
            frames[name] = (parent, T_pl)
            for j in j_out:
                T = T_pl @ _origin(j.find("origin"))
                o = j.find("origin")
                if o is None:
                    o = ET.SubElement(j, "origin")
                r, pch, y = pb.getEulerFromQuaternion(matrix_to_quat(T[:3, :3]).tolist())
                o.set("xyz", " ".join(f"{v:.17g}" for v in T[:3, 3]))
                o.set("rpy", f"{r:.17g} {pch:.17g} {y:.17g}")
                j.find("parent").set("link", parent)  # type: ignore[union-attr]
            root.remove(j_in)
            joints.remove(j_in)
        root.remove(links.pop(name))
    # a frame dropped below another dropped frame hangs on the kept ancestor
    for name, (parent, T) in list(frames.items()):
        while parent in frames:
            parent, T = frames[parent][0], frames[parent][1] @ T
        frames[name] = (parent, T)
    return ET.tostring(root, encoding="unicode"), frames


def _arm_urdf(cfg: SimWorldConfig) -> tuple[Path, dict[str, tuple[str, np.ndarray]]]:
    """The physics model's URDF (UR10 + tool, frame-only links left out) and the left-out
    frames (see :data:`FRAME_ONLY_LINKS` and :func:`tool_frame_links`)."""
    text = resolved_urdf_path().read_text()
    end = text.rfind("</robot>")
    if end < 0:
        raise ConfigError("UR10 URDF has no </robot> tag")
    text, frames = _lean_urdf(text[:end] + _tool_urdf(cfg) + text[end:], FRAME_ONLY_LINKS + tool_frame_links(cfg))
    out = Path(tempfile.gettempdir()) / f"pdlor_ur10_tool_{abs(hash(text))}.urdf"
    if not out.exists() or out.read_text() != text:
        tmp = out.with_suffix(f".{threading.get_ident()}.tmp")
        tmp.write_text(text)
        tmp.replace(out)
    return out, frames


@dataclass(frozen=True)
class LabelledBox:
    """A 2-D bounding box of one visible object instance, pixels, inclusive-exclusive."""

    label: str
    """Class: one of ``DETECTOR_CLASSES``."""
    name: str
    """Instance name, as in :meth:`SimWorld.object_poses_b` (e.g. ``tool_flange1``, ``hole1_2``)."""
    x0: int
    y0: int
    x1: int
    y1: int
    pixels: int
    """Number of visible pixels of the instance."""


# ----------------------------------------------------------------------------- the world


class SimWorld:
    """The simulated robot cell. Owns one PyBullet DIRECT client (see module docstring)."""

    def __init__(self, config: SimWorldConfig | None = None) -> None:
        self.config = cfg = config or SimWorldConfig()
        self.lock = threading.RLock()
        self.clock = SteppedClock()
        self.physics_dt_s = float(cfg.physics_dt_s)
        self.kinematics = UR10Kinematics(tool=cfg.tool_geometry)
        self.camera_pose_b = self.kinematics.T_base_camera.copy()
        # one noise stream per sensor, so that rendering (depth noise) never shifts the F/T noise
        ft_seed, camera_seed = np.random.SeedSequence(cfg.seed).spawn(2)
        self.ft_rng = np.random.default_rng(ft_seed)
        self.camera_rng = np.random.default_rng(camera_seed)
        self._contact_model: ContactModel | None = None
        self._contact_wrench_ft = np.zeros(6)
        self._steps = 0
        self._closed = False
        self._arm: SimArm | None = None
        self._ft: SimForceTorque | None = None
        self._camera: SimCamera | None = None
        self._q_cache: tuple[int, np.ndarray, np.ndarray, tuple] | None = None
        """(step count, q, dq, the sensor joint's reaction) from one getJointStates per step."""
        self._ft_at_rest: tuple[int, np.ndarray] | None = None  # (step count, reading): see reset()
        self.hosted_contact_cell = None
        """The contact cell this world built (``config.contact_cell``), else None."""

        self.cid = pb.connect(pb.DIRECT)
        if self.cid < 0:
            raise NotConnectedError("pybullet: cannot open a DIRECT physics client")
        try:
            self._build()
            if cfg.contact_cell:
                self.hosted_contact_cell = self._make_contact_cell()
                self.set_contact_model(self.hosted_contact_cell)
        except Exception:
            pb.disconnect(self.cid)
            self._closed = True
            raise

    def _make_contact_cell(self):  # noqa: ANN202 - ContactCell (lazy import)
        """The hosted contact cell: its frame is the rack frame raised to the tool faces (z up),
        so cell tool i (z up, holes at the mirror of the pegs) is the world's tool flange i
        (z down) composed with Rx(pi), the holes coincide."""
        from pdlor.sim_hardware.contact_cell import ContactCell, ToolSpec

        cfg = self.config
        T_base_cell = self.T_base_rack.copy()
        T_base_cell[:3, 3] += T_base_cell[:3, 2] * cfg.tool_flange_thickness_m
        tools = [ToolSpec((tp.x_m, tp.y_m, 0.0), tp.yaw_rad, cfg.contact_cell_geometry) for tp in cfg.tools]
        return ContactCell(tools=tools, config=cfg.contact_cell_config, tool_geometry=cfg.tool_geometry,
                           T_base_cell=T_base_cell)

    # ------------------------------------------------------------------ construction

    def _build(self) -> None:
        cfg, cid = self.config, self.cid
        pb.resetSimulation(physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt_s, numSolverIterations=cfg.solver_iterations,
                                     numSubSteps=0, physicsClientId=cid)
        pb.setGravity(0.0, 0.0, -cfg.gravity_m_s2, physicsClientId=cid)
        # Semantic map for segmentation: (body, link) -> (class, instance).
        self._labels: dict[tuple[int, int], tuple[str, str]] = {}

        # Floor: a 6 m x 6 m slab, 0.1 m thick, top face at z = floor_height_m (collision), a
        # thin box as its visual (the tiny renderer draws boxes reliably). Not an infinite plane:
        # a plane's bounding box overlaps every link, so every physics step tested each arm link
        # against it (about 3 us per step); the slab is only tested by links that reach down to it.
        fz = cfg.floor_height_m
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[3.0, 3.0, 0.05], collisionFramePosition=[0, 0, -0.05],
                                      physicsClientId=cid)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[3.0, 3.0, 0.005], visualFramePosition=[0, 0, -0.005],
                                   rgbaColor=CLASS_COLOURS_RGBA["floor"], physicsClientId=cid)
        self.floor_id = pb.createMultiBody(0.0, col, vis, basePosition=[0, 0, fz], useMaximalCoordinates=True,
                                           physicsClientId=cid)

        # Arm with the tool chain.
        urdf, self._frame_links = _arm_urdf(cfg)
        self.arm_id = pb.loadURDF(str(urdf), basePosition=[0, 0, 0], useFixedBase=True,
                                  flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        link_index: dict[str, int] = {}
        joint_index: dict[str, int] = {}
        for j in range(pb.getNumJoints(self.arm_id, physicsClientId=cid)):
            info = pb.getJointInfo(self.arm_id, j, physicsClientId=cid)
            joint_index[info[1].decode()] = j
            link_index[info[12].decode()] = j
        self.link_index = link_index
        self._root_link = pb.getBodyInfo(self.arm_id, physicsClientId=cid)[0].decode()
        di = pb.getDynamicsInfo(self.arm_id, -1, physicsClientId=cid)
        self._T_root_inertial_inv = np.linalg.inv(_pose_matrix(di[3], di[4]))
        self.joint_ids = [joint_index[n] for n in JOINT_NAMES]
        self.ft_joint = joint_index["ft_sensor_joint"]
        self._read_ids = [*self.joint_ids, self.ft_joint]  # one state request a step: joints and sensor
        self.tool_link = link_index["ft_sensor"]
        """The rigid tool beyond the sensing element: sensor half, end flange and pegs."""
        for j in range(pb.getNumJoints(self.arm_id, physicsClientId=cid)):
            pb.changeDynamics(self.arm_id, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              physicsClientId=cid)
            pb.setJointMotorControl2(self.arm_id, j, pb.VELOCITY_CONTROL, force=0.0, physicsClientId=cid)
        pb.enableJointForceTorqueSensor(self.arm_id, self.ft_joint, True, physicsClientId=cid)
        # Centre of mass of the sensor link in its frame (ft_sensor): PyBullet's reaction moment
        # is taken about it, axes of the link's inertial frame, which PyBullet turns onto the
        # principal axes of inertia (the identity here unless the pegs make the tool lopsided).
        di = pb.getDynamicsInfo(self.arm_id, self.ft_joint, physicsClientId=cid)
        self._ft_com_offset = np.asarray(di[3], dtype=np.float64)
        self._ft_com_xyz = tuple(float(v) for v in self._ft_com_offset)
        R_inertial = quat_to_matrix(np.asarray(di[4], dtype=np.float64))
        self._ft_R_link_inertial = None if np.allclose(R_inertial, np.eye(3), rtol=0.0, atol=1e-15) else R_inertial
        # What the camera sees of the tool beyond the sensor: visual bodies (no collision, no
        # mass) that follow the sensor link, posed before each render (_pose_tool_visuals).
        _, flange_mesh, peg_mesh = _tool_meshes(cfg)
        self._tool_visuals: list[tuple[int, np.ndarray]] = []
        for name, T_ft_frame in _tool_frames(cfg).items():
            label, mesh = ("flange", flange_mesh) if name == "end_flange" else ("peg", peg_mesh)
            vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(mesh), rgbaColor=CLASS_COLOURS_RGBA[label],
                                       physicsClientId=cid)
            bid = pb.createMultiBody(0.0, -1, vis, useMaximalCoordinates=True, physicsClientId=cid)
            self._tool_visuals.append((bid, T_ft_frame))
            self._labels[(bid, -1)] = (label, name)
        self._forces = list(cfg.joint_force_limit_nm)
        self._kp = [cfg.joint_position_gain] * 6
        self._kd = [cfg.joint_velocity_gain] * 6

        self._build_rack()
        self._filter_static_contacts()
        self.reset()

    def _filter_static_contacts(self) -> None:
        """Skip contact pairs that cannot change the motion: the floor, the rack and the tool
        flanges are static (mass 0) and the arm's ``base_link`` is welded to the fixed base, so
        their mutual contacts only cost solver time (they were 5 of the 5 contact points of the
        idle cell and ~25 % of a physics step). Contacts between the moving arm links (and the
        tool) and the static bodies are unchanged."""
        cid = self.cid
        static = [self.floor_id, self.rack_id, *self.tool_ids]
        for i, a in enumerate(static):
            na = pb.getNumJoints(a, physicsClientId=cid)
            for b in static[i + 1:]:
                nb = pb.getNumJoints(b, physicsClientId=cid)
                for la in range(-1, na):
                    for lb in range(-1, nb):
                        pb.setCollisionFilterPair(a, b, la, lb, 0, physicsClientId=cid)
        fixed_links = [-1, self.link_index["base_link"]] if "base_link" in self.link_index else [-1]
        for li in fixed_links:
            for b in static:
                for lb in range(-1, pb.getNumJoints(b, physicsClientId=cid)):
                    pb.setCollisionFilterPair(self.arm_id, b, li, lb, 0, physicsClientId=cid)

    def _build_rack(self) -> None:
        cfg, cid = self.config, self.cid
        c = CLASS_COLOURS_RGBA
        xyz, rpy = cfg.rack_pose_b
        self.T_base_rack = rpy_matrix(xyz, rpy)
        sx, sy, sz = cfg.rack_size_m
        top_z = float(xyz[2])
        leg_h = top_z - sz - cfg.floor_height_m
        if leg_h < 0.0:
            raise ConfigError("rack_pose_b: rack top must be at least its thickness above the floor")
        # Rack: top plate and four legs, one static body with a compound shape (boxes).
        ext = [[sx / 2, sy / 2, sz / 2]]
        pos = [[0.0, 0.0, -sz / 2]]
        if leg_h > 1e-4:
            lw = 0.03
            for lx in (-sx / 2 + lw / 2, sx / 2 - lw / 2):
                for ly in (-sy / 2 + lw / 2, sy / 2 - lw / 2):
                    ext.append([lw / 2, lw / 2, leg_h / 2])
                    pos.append([lx, ly, -sz - leg_h / 2])
        n = len(ext)
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * n, halfExtents=ext, collisionFramePositions=pos,
                                           physicsClientId=cid)
        vis = pb.createVisualShapeArray([pb.GEOM_BOX] * n, halfExtents=ext, visualFramePositions=pos,
                                        rgbaColors=[c["rack"]] * n, physicsClientId=cid)
        pos_w, quat_w = _pq(T_WORLD_BASE @ self.T_base_rack)
        self.rack_id = pb.createMultiBody(0.0, col, vis, basePosition=pos_w, baseOrientation=quat_w,
                                          useMaximalCoordinates=True, physicsClientId=cid)
        self._labels[(self.rack_id, -1)] = ("rack", "rack")

        # Tool flanges: generated meshes with real blind holes. The flange body and each hole's
        # wall+bottom (a body of its own, visual only) are separate visuals so that every hole
        # is its own segmentation instance. Collision: the same surfaces as one concave triangle
        # mesh on the flange body, so pegs can enter the holes. Every static body is a
        # maximal-coordinate rigid body (a fixed-base multibody costs a forward-dynamics pass per
        # physics step even when nothing in it can move). Tool frame: centre of the top face, z
        # pointing down into the flange (the insertion direction, like tool0 z when inserting).
        self.tool_ids: list[int] = []
        self._hole_ids: list[list[int]] = []
        self._T_rack_tool0: list[np.ndarray] = []
        th = cfg.tool_flange_thickness_m
        g = cfg.tool_geometry
        body_mesh, hole_meshes = flange_with_holes(cfg.flange_radius_m, th, list(g.peg_positions_m),
                                                   cfg.hole_diameter_m / 2.0, cfg.hole_depth_m)
        solid = Mesh()
        solid.extend(body_mesh)
        for hm in hole_meshes:
            solid.extend(hm)
        body_obj = str(write_obj(body_mesh, "tool_flange"))
        hole_objs = [str(write_obj(hm, f"tool_hole{j}")) for j, hm in enumerate(hole_meshes)]
        solid_obj = str(write_obj(solid, "tool_flange_collision"))
        flip = rpy_matrix((0, 0, 0), (math.pi, 0.0, 0.0))  # z down
        for i, tp in enumerate(cfg.tools):
            T_rack_tool = rpy_matrix((tp.x_m, tp.y_m, th), (0, 0, tp.yaw_rad)) @ flip
            self._T_rack_tool0.append(T_rack_tool)
            col = pb.createCollisionShape(pb.GEOM_MESH, fileName=solid_obj, flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
                                          physicsClientId=cid)
            vis = pb.createVisualShape(pb.GEOM_MESH, fileName=body_obj, rgbaColor=c["flange"], physicsClientId=cid)
            pos_w, quat_w = _pq(T_WORLD_BASE @ self.T_base_rack @ T_rack_tool)
            bid = pb.createMultiBody(0.0, col, vis, basePosition=pos_w, baseOrientation=quat_w,
                                     useMaximalCoordinates=True, physicsClientId=cid)
            self.tool_ids.append(bid)
            self._labels[(bid, -1)] = ("flange", f"tool_flange{i}")
            holes = []
            for j, f in enumerate(hole_objs):
                hv = pb.createVisualShape(pb.GEOM_MESH, fileName=f, rgbaColor=c["hole"], physicsClientId=cid)
                hid = pb.createMultiBody(0.0, -1, hv, basePosition=pos_w, baseOrientation=quat_w,
                                         useMaximalCoordinates=True, physicsClientId=cid)
                holes.append(hid)
                self._labels[(hid, -1)] = ("hole", f"hole{i}_{j}")
            self._hole_ids.append(holes)

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Shut the devices down and disconnect PyBullet. Idempotent."""
        with self.lock:
            if self._closed:
                return
            for d in (self._arm, self._ft, self._camera):
                if d is not None:
                    d.shutdown()
            self._closed = True
            if self.hosted_contact_cell is not None:
                self.hosted_contact_cell.close()
            try:
                pb.disconnect(self.cid)
            except pb.error:
                pass

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _check_open(self) -> None:
        if self._closed:
            raise NotConnectedError("SimWorld is closed")

    def devices(self) -> DeviceSet:
        """The simulated arm, F/T sensor and camera (created once, UNCONFIGURED at first)."""
        from pdlor.drivers.base import DeviceSet
        from pdlor.sim_hardware.devices import SimArm, SimCamera, SimForceTorque

        with self.lock:
            self._check_open()
            if self._arm is None:
                self._arm = SimArm(self)
                self._ft = SimForceTorque(self)
                self._camera = SimCamera(self)
            assert self._ft is not None
            return DeviceSet(arm=self._arm, ft=self._ft, camera=self._camera)

    def reset(self, q_rad: np.ndarray | None = None) -> None:
        """Back to the initial state: arm at ``q_rad`` (default ``q_home_rad``) at rest and holding,
        tool flanges at their configured places, safety state normal, contact model reset; until
        the next step the F/T sensor reads the payload's weight at the new pose. The clock keeps
        running (timestamps stay monotonic); the arm's motions count whole steps, so the same
        commands after a reset replay exactly."""
        with self.lock:
            self._check_open()
            q = np.asarray(self.config.q_home_rad if q_rad is None else q_rad, dtype=np.float64)
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise LimitViolation(f"reset: q_rad must be 6 finite values, got {q}")
            if np.any(q < self.kinematics.q_min_rad) or np.any(q > self.kinematics.q_max_rad):
                raise LimitViolation(f"reset: q_rad outside the joint limits: {q}")
            for j, qj in zip(self.joint_ids, q, strict=True):
                pb.resetJointState(self.arm_id, j, float(qj), 0.0, physicsClientId=self.cid)
            self._apply_drive(q, np.zeros(6))
            for i in range(len(self.tool_ids)):
                self.set_tool_pose(i, self.T_base_rack @ self._T_rack_tool0[i])
            self._q_cache = None
            self._contact_wrench_ft = np.zeros(6)
            # PyBullet computes joint reactions only in a step: until the next one the sensor
            # would report the last episode's. It reads the payload's weight instead, as at rest.
            self._ft_at_rest = (self._steps, self._payload_weight_ft())
            cell = self.hosted_contact_cell
            if cell is not None and self._contact_model is cell:
                cell.restore_initial_state()  # fresh Bullet caches: an episode must not depend on the last
            if self._contact_model is not None and hasattr(self._contact_model, "reset"):
                self._contact_model.reset()
            if self._arm is not None:
                self._arm._on_world_reset(q)

    # ------------------------------------------------------------------ stepping

    def step(self, n: int = 1) -> float:
        """Advance ``n`` physics steps (applying the arm's commands each step); returns sim time."""
        if n < 0:
            raise LimitViolation(f"step: n must be >= 0, got {n}")
        dt = self.physics_dt_s
        with self.lock:
            self._check_open()
            arm = self._arm
            cm = self._contact_model
            cm_advance = getattr(cm, "advance", None)
            for i in range(n):
                if arm is not None:
                    # Set-points are for the start of the step: PyBullet's position motor ends
                    # the step at set-point + target velocity * dt.
                    arm._pre_step(self._steps, dt)
                pb.stepSimulation(physicsClientId=self.cid)
                self._steps += 1
                self._q_cache = None
                self.clock.advance(dt)
                if cm is not None:
                    q, _ = self.joint_state()
                    T_flange = self.kinematics.fk(q, "flange")
                    if cm_advance is not None and i < n - 1:
                        cm_advance(T_flange, dt)  # this step's wrench is never read
                        continue
                    w = np.asarray(cm.step(T_flange, dt), dtype=np.float64)
                    if w.shape == (6,) and np.all(np.isfinite(w)):
                        self._contact_wrench_ft = w
                    else:
                        self._contact_wrench_ft = np.zeros(6)
                        raise LimitViolation(f"contact model returned a bad wrench: {w!r}")
            return self.clock.now_s()

    @property
    def steps(self) -> int:
        """Physics steps taken since construction."""
        return self._steps

    def set_contact_model(self, model: ContactModel | None) -> None:
        """Use ``model`` for the contact wrench (None: PyBullet's own coarse contacts only).

        While a model is set, the coarse collisions between the arm's tool (sensor, flange, pegs)
        and the tool flanges are disabled, so the contact model alone decides there; the rack
        (under and beside the tool flanges, below the reach of pegs in their holes) still
        collides with the tool."""
        with self.lock:
            self._check_open()
            self._contact_model = model
            self._contact_wrench_ft = np.zeros(6)
            enable = 0 if model is not None else 1
            for bid in self.tool_ids:
                for lj in range(-1, pb.getNumJoints(bid, physicsClientId=self.cid)):
                    pb.setCollisionFilterPair(self.arm_id, bid, self.tool_link, lj, enable, physicsClientId=self.cid)

    @property
    def contact_model(self) -> ContactModel | None:
        return self._contact_model

    # ------------------------------------------------------------------ arm internals

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_rad, dq_rad_s) of the six arm joints now (cached per physics step; copies)."""
        with self.lock:
            self._check_open()
            c = self._joint_readings()
            return c[1].copy(), c[2].copy()

    def _joint_readings(self) -> tuple[int, np.ndarray, np.ndarray, tuple]:
        """(step count, q, dq, the F/T sensor joint's reaction) now, cached per physics step:
        one PyBullet state request serves the joint state and the sensor (each request
        computes the whole multibody's state)."""
        c = self._q_cache
        if c is None or c[0] != self._steps:
            st = pb.getJointStates(self.arm_id, self._read_ids, physicsClientId=self.cid)
            q = np.array([st[0][0], st[1][0], st[2][0], st[3][0], st[4][0], st[5][0]])
            dq = np.array([st[0][1], st[1][1], st[2][1], st[3][1], st[4][1], st[5][1]])
            c = self._q_cache = (self._steps, q, dq, st[6][2])
        return c

    def _apply_drive(self, q_target: np.ndarray | list[float], dq_target: np.ndarray | list[float]) -> None:
        if isinstance(q_target, np.ndarray):
            q_target = q_target.tolist()
        if isinstance(dq_target, np.ndarray):
            dq_target = dq_target.tolist()
        pb.setJointMotorControlArray(self.arm_id, self.joint_ids, pb.POSITION_CONTROL,
                                     targetPositions=q_target, targetVelocities=dq_target,
                                     forces=self._forces, positionGains=self._kp, velocityGains=self._kd,
                                     physicsClientId=self.cid)

    def link_pose_b(self, link: int | str) -> np.ndarray:
        """PyBullet's pose of an arm link frame (URDF link frame), in base: ``T_base_link``."""
        with self.lock:
            self._check_open()
            if isinstance(link, str) and link in self._frame_links:
                parent, T_parent_link = self._frame_links[link]
                return self.link_pose_b(parent) @ T_parent_link
            if link == self._root_link or link == -1:
                # PyBullet places a multibody's base at its inertial frame
                pos, orn = pb.getBasePositionAndOrientation(self.arm_id, physicsClientId=self.cid)
                return T_BASE_WORLD @ _pose_matrix(pos, orn) @ self._T_root_inertial_inv
            li = self.link_index[link] if isinstance(link, str) else link
            st = pb.getLinkState(self.arm_id, li, computeForwardKinematics=True, physicsClientId=self.cid)
            return T_BASE_WORLD @ _pose_matrix(st[4], st[5])

    # ------------------------------------------------------------------ F/T internals

    def ft_raw_ft(self) -> np.ndarray:
        """Wrench the tool exerts on the sensor in the ``ft_sensor`` frame, before bias and noise:
        PyBullet's reaction at the sensor joint plus the contact model's wrench (N, N*m)."""
        with self.lock:
            self._check_open()
            rest = self._ft_at_rest
            if rest is not None and rest[0] == self._steps:
                w = rest[1].copy()  # no physics step since a reset
                if self._contact_model is not None:
                    w += self._contact_wrench_ft
                return w
            fx, fy, fz, tx, ty, tz = self._joint_readings()[3]
            # PyBullet reports the reaction that the parent exerts on the child (the tool), axes
            # of the child's inertial frame, moment about the child's centre of mass; the tool
            # exerts the opposite on the sensor. Move the moment to the measurement point (link
            # origin): tau += c x f with f = -reaction (scalar arithmetic: np.cross on 3-vectors
            # costs tens of microseconds).
            R = self._ft_R_link_inertial
            if R is not None:  # a lopsided tool: inertial axes to the link's
                fx, fy, fz = (R @ np.array((fx, fy, fz))).tolist()
                tx, ty, tz = (R @ np.array((tx, ty, tz))).tolist()
            cx, cy, cz = self._ft_com_xyz
            fx, fy, fz = -fx, -fy, -fz
            w = np.array((fx, fy, fz, cy * fz - cz * fy - tx, cz * fx - cx * fz - ty, cx * fy - cy * fx - tz))
            if self._contact_model is not None:
                w += self._contact_wrench_ft
            return w

    def _payload_weight_ft(self) -> np.ndarray:
        """The static reading now: the weight of the sensor's outer link, which carries the end
        flange and the pegs, ``ft_sensor`` frame, moment about its origin (N, N*m)."""
        st = pb.getLinkState(self.arm_id, self.tool_link, computeForwardKinematics=True, physicsClientId=self.cid)
        R_t = _pose_matrix(st[4], st[5])[:3, :3].T
        mass = pb.getDynamicsInfo(self.arm_id, self.tool_link, physicsClientId=self.cid)[0]
        f = mass * (R_t @ np.array((0.0, 0.0, -self.config.gravity_m_s2)))
        return np.concatenate([f, np.cross(self._ft_com_offset, f)])

    # ------------------------------------------------------------------ objects

    def set_tool_pose(self, index: int, T_base_tool: np.ndarray) -> None:
        """Move tool flange ``index`` so its frame (top-face centre, z into the flange) is at
        ``T_base_tool`` (e.g. to randomise tool placement per episode)."""
        with self.lock:
            self._check_open()
            T = np.asarray(T_base_tool, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise LimitViolation("set_tool_pose: need a finite 4x4 matrix")
            pos, quat = _pq(T_WORLD_BASE @ T)
            for bid in (self.tool_ids[index], *self._hole_ids[index]):
                pb.resetBasePositionAndOrientation(bid, pos, quat, physicsClientId=self.cid)

    def object_poses_b(self) -> dict[str, np.ndarray]:
        """Ground-truth poses in base (4x4): ``rack`` (top-face centre), ``tool_flange<i>`` (tool flange
        top-face centre, z down into the flange), ``hole<i>_<j>`` (hole mouth centre, z along the
        hole axis into the flange), ``end_flange`` and ``peg<j>`` (tips) of the arm."""
        with self.lock:
            self._check_open()
            out: dict[str, np.ndarray] = {"rack": self.T_base_rack.copy()}
            g = self.config.tool_geometry
            for i, bid in enumerate(self.tool_ids):
                pos, quat = pb.getBasePositionAndOrientation(bid, physicsClientId=self.cid)
                T = T_BASE_WORLD @ _pose_matrix(pos, quat)
                out[f"tool_flange{i}"] = T
                for j, (x, y) in enumerate(g.peg_positions_m):
                    H = np.eye(4)
                    H[:2, 3] = (x, y)
                    out[f"hole{i}_{j}"] = T @ H
            q, _ = self.joint_state()
            out["end_flange"] = self.kinematics.fk(q, "flange")
            for j in range(self.kinematics.n_pegs):
                out[f"peg{j}"] = self.kinematics.fk(q, f"peg{j}")
            return out

    # ------------------------------------------------------------------ camera

    def camera_intrinsics(self, width: int | None = None, height: int | None = None):  # noqa: ANN201
        """:class:`~pdlor.drivers.base.CameraIntrinsics` for a render of ``width`` x ``height``."""
        from pdlor.drivers.base import CameraIntrinsics

        w = int(width or self.config.camera_width_px)
        h = int(height or self.config.camera_height_px)
        f = (w / 2.0) / math.tan(math.radians(self.config.camera_hfov_deg) / 2.0)
        return CameraIntrinsics(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)

    def _gl_matrices(self, K) -> tuple[list[float], list[float]]:  # noqa: ANN001
        n, f = self.config.camera_near_m, self.config.camera_far_m
        # View: inverse of the OpenGL camera pose (x right, y up, z backwards) in the world.
        T_w_gl = T_WORLD_BASE @ self.camera_pose_b @ np.diag([1.0, -1.0, -1.0, 1.0])
        view = np.linalg.inv(T_w_gl)
        # Projection from pinhole intrinsics (pixel centres at integer coordinates). The tiny
        # renderer samples pixel centres at integer screen x and writes rows one lower than the
        # OpenGL convention (its y flip is H - y, not H - 1 - y); the +1 compensates. Calibrated
        # against the exact ray-plane depth of the floor (median residual < 1 um, see tests).
        W, H = K.width, K.height
        cx, cy = K.cx + _TINY_RENDERER_PIXEL_OFFSET[0], K.cy + _TINY_RENDERER_PIXEL_OFFSET[1]
        P = np.array([
            [2 * K.fx / W, 0.0, 1.0 - 2 * cx / W, 0.0],
            [0.0, 2 * K.fy / H, 2 * cy / H - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ])
        return view.T.reshape(-1).tolist(), P.T.reshape(-1).tolist()

    def render(self, width: int | None = None, height: int | None = None, *,
               segmentation: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render the camera: ``(rgb uint8 HxWx3, depth_m float32 HxW, seg int32 HxW | None)``.

        Depth is the exact z distance along the optical axis (metres) from the depth buffer,
        ``far*near / (far - (far - near) * d)``, with nothing applied yet: 0 only where no
        surface was hit. ``seg`` holds PyBullet's ``body + ((link + 1) << 24)`` per pixel
        (-1 for none) when asked for."""
        K = self.camera_intrinsics(width, height)
        with self.lock:
            self._check_open()
            self._pose_tool_visuals()
            view, proj = self._gl_matrices(K)
            ld = (T_WORLD_BASE[:3, :3] @ np.asarray(self.config.light_direction)).tolist()
            flags = pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation else pb.ER_NO_SEGMENTATION_MASK
            _, _, rgba, dbuf, seg = pb.getCameraImage(
                K.width, K.height, viewMatrix=view, projectionMatrix=proj, renderer=pb.ER_TINY_RENDERER,
                shadow=1 if self.config.camera_shadows else 0, lightDirection=ld, flags=flags,
                physicsClientId=self.cid)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)[:, :, :3].copy()
        d = np.asarray(dbuf, dtype=np.float64).reshape(K.height, K.width)
        n, f = self.config.camera_near_m, self.config.camera_far_m
        z = f * n / (f - (f - n) * d)
        z[d >= 1.0] = 0.0
        segm = np.asarray(seg, dtype=np.int32).reshape(K.height, K.width) if segmentation else None
        return rgb, z.astype(np.float32), segm

    def _pose_tool_visuals(self) -> None:
        """Put the end flange's and the pegs' visual bodies where the sensor link is now."""
        st = pb.getLinkState(self.arm_id, self.tool_link, computeForwardKinematics=True, physicsClientId=self.cid)
        T_w_ft = _pose_matrix(st[4], st[5])
        for bid, T_ft_frame in self._tool_visuals:
            pos, quat = _pq(T_w_ft @ T_ft_frame)
            pb.resetBasePositionAndOrientation(bid, pos, quat, physicsClientId=self.cid)

    def boxes_from_segmentation(self, seg: np.ndarray) -> list[LabelledBox]:
        """2-D boxes (pixels) of every visible flange, peg, hole and rack instance in ``seg`` (as
        returned by :meth:`render` with ``segmentation=True``); occlusion is accounted for."""
        seg = np.asarray(seg)
        valid = seg >= 0
        body = np.where(valid, seg & ((1 << 24) - 1), -1)
        link = np.where(valid, (seg >> 24) - 1, -2)
        groups: dict[str, tuple[str, np.ndarray]] = {}
        for (b, li), (label, name) in self._labels.items():
            m = (body == b) & (link == li)
            if not m.any():
                continue
            if name in groups:
                groups[name] = (label, groups[name][1] | m)
            else:
                groups[name] = (label, m)
        out = []
        for name, (label, m) in groups.items():
            ys, xs = np.nonzero(m)
            out.append(LabelledBox(label, name, int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1,
                                   int(m.sum())))
        out.sort(key=lambda b: (DETECTOR_CLASSES.index(b.label), b.name))
        return out

    def project_points(self, p_b: np.ndarray, width: int | None = None, height: int | None = None) -> np.ndarray:
        """Pixel coordinates ``(u, v, z_m)`` (N x 3) of base-frame points ``p_b`` (N x 3)."""
        K = self.camera_intrinsics(width, height)
        p = np.atleast_2d(np.asarray(p_b, dtype=np.float64))
        T_cb = np.linalg.inv(self.camera_pose_b)
        pc = p @ T_cb[:3, :3].T + T_cb[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * pc[:, 0] / z + K.cx
            v = K.fy * pc[:, 1] / z + K.cy
        return np.stack([u, v, z], axis=1)
