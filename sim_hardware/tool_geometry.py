"""Peg, hole and flange geometry of the paper's tool assembly (Table 2), as collision primitives.

Pure numpy (no pybullet): :mod:`pdlor.sim_hardware.contact_cell` turns the box lists into
PyBullet compound shapes. Everything here is in metres; the contact cell scales to millimetres.

Frames
------
* **tool frame** (``T_cell_tool``): origin at the centre of the tool flange's top face, z up
  (out of the holes). Hole ``i`` is a blind hole whose axis is parallel to z through
  ``hole_xy_m[i]``, from z = 0 down to z = -hole_depth_m.
* **end-flange frame** (pdlor.kinematics ``flange``): origin at the centre of the peg-carrying face,
  z along the pegs (the insertion direction). Peg ``i`` runs from z = 0 to z = peg_length_m
  at ``ToolGeometry.peg_positions_m[i]``.
* **mated pose**: ``T_tool_flange_goal = Rx(pi)`` (flange face on the tool face, pegs fully in).
  Under Rx(pi) a peg at (x, y) in the flange frame sits over (x, -y) in the tool frame, so the holes
  are laid out at the mirror image of the pegs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pdlor.errors import ConfigError


@dataclass(frozen=True)
class PegHoleGeometry:
    """Dimensions of one peg and its hole (paper Table 2), metres."""

    peg_diameter_m: float = 0.01286
    """Peg diameter (Table 2: 12.86 mm)."""
    peg_length_m: float = 0.0144
    """Peg length from the flange face to its tip (Table 2: 14.40 mm)."""
    hole_diameter_m: float = 0.013
    """Hole diameter (Table 2: 13.00 mm); the box ring's inradius is half of it."""
    hole_depth_m: float = 0.0186
    """Blind-hole depth below the tool face (Table 2: 18.60 mm)."""
    chamfer_m: float = 0.0
    """45 degree entry chamfer width (radial = axial); 0 = sharp edge (the paper's case)."""
    polygon_sides: int = 16
    """Number of wall boxes: the hole is a regular polygon of inradius = hole radius. A round peg
    only ever touches the faces, so the lateral clearance is (R - r) / cos(alpha) for a
    direction alpha off the nearest face normal: 0.070-0.0714 mm with 16 sides (32: 0.070-0.0703).
    16 sides halve the cylinder-box pairs and the contact points of 32 (about 4x faster with
    three pegs in contact); bench/validate_contact.py checks the jam/block fidelity."""
    wall_outer_radius_m: float = 0.013
    """Outer radius of each hole's ring of wall boxes (the tool face around the hole)."""
    face_radius_m: float = 0.045
    """Radius of the tool flange's top face (the world's ``flange_radius_m``): outside the hole
    rings it is a floor of boxes (:func:`face_boxes`), so a peg that lands away from every hole
    meets the face; 0 models the rings alone."""
    end_flange_radius_m: float = 0.042
    """Radius of the end flange disc that carries the pegs."""
    end_flange_thickness_m: float = 0.008
    """Thickness of that disc (behind the peg face)."""

    def __post_init__(self) -> None:
        if not 0 < self.peg_diameter_m < self.hole_diameter_m:
            raise ConfigError("peg_diameter_m must be positive and smaller than hole_diameter_m")
        if not 0 < self.peg_length_m <= self.hole_depth_m:
            raise ConfigError("peg_length_m must be positive and not exceed hole_depth_m")
        if self.polygon_sides < 8:
            raise ConfigError("polygon_sides must be >= 8")
        if self.chamfer_m < 0 or self.chamfer_m >= self.hole_depth_m:
            raise ConfigError("chamfer_m must be in [0, hole_depth_m)")
        if self.wall_outer_radius_m <= self.hole_diameter_m / 2 + self.chamfer_m + 1e-4:
            raise ConfigError("wall_outer_radius_m must exceed the hole radius plus the chamfer")
        if not (self.face_radius_m == 0.0 or self.face_radius_m > self.wall_outer_radius_m):
            raise ConfigError("face_radius_m must be 0 (no face) or exceed wall_outer_radius_m")

    @property
    def radial_clearance_m(self) -> float:
        """(hole diameter - peg diameter) / 2: 0.07 mm for Table 2."""
        return (self.hole_diameter_m - self.peg_diameter_m) / 2.0

    def first_contact_depth_m(self, tilt_rad: float, offset_m: float = 0.0) -> float:
        """Rigid-geometry depth of the peg tip's lowest point at first wall contact for a peg tilted
        by ``tilt_rad`` whose tip centre is offset by ``offset_m`` towards the lower side:
        h1 = (R + off - r / cos th) / tan th (perf_probe.md section 4b). inf if it never touches."""
        R, r = self.hole_diameter_m / 2, self.peg_diameter_m / 2
        if tilt_rad <= 0:
            return math.inf
        return (R + offset_m - r / math.cos(tilt_rad)) / math.tan(tilt_rad)

    def wedge_depth_m(self, tilt_rad: float) -> float:
        """Rigid two-point wedge depth h2 = 2 (R - r cos th) / sin th (upper bound of the jam)."""
        R, r = self.hole_diameter_m / 2, self.peg_diameter_m / 2
        if tilt_rad <= 0:
            return math.inf
        return 2.0 * (R - r * math.cos(tilt_rad)) / math.sin(tilt_rad)


@dataclass(frozen=True)
class Box:
    """A box primitive: half extents, centre and orientation (quat xyzw) in the tool frame, metres."""

    half_extents_m: tuple[float, float, float]
    center_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]


def _quat_z(angle_rad: float) -> np.ndarray:
    # scalar part kept >= 0: PyBullet's compound shapes mis-place children given w < 0
    a = math.atan2(math.sin(angle_rad), math.cos(angle_rad))
    return np.array([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def hole_boxes(geom: PegHoleGeometry, center_xy_m: tuple[float, float]) -> list[Box]:
    """Boxes of one blind hole in the tool frame: a ring of ``polygon_sides`` wall boxes whose
    inner faces form the inscribed polygon, optional 45 degree chamfer boxes at the entry, and a
    bottom plate at -hole_depth_m.

    Each wall box extends radially outward from its own face plane and is wide enough to close
    the ring at the outer radius; the hole is then exactly the intersection of the face planes
    (no box corner intrudes into it)."""
    n = geom.polygon_sides
    R = geom.hole_diameter_m / 2
    Ro = geom.wall_outer_radius_m
    c = geom.chamfer_m
    depth = geom.hole_depth_m
    cx, cy = center_xy_m
    half_w = Ro * math.tan(math.pi / n) * 1.02
    boxes: list[Box] = []
    # Wall: from z = -depth (bottom) up to z = -c at inradius R, and (if chamfered) a top ring
    # from z = -c to 0 at inradius R + c.
    segments = [(R, -depth, -c)]
    if c > 0:
        segments.append((R + c, -c, 0.0))
    for k in range(n):
        phi = 2 * math.pi * k / n
        ux, uy = math.cos(phi), math.sin(phi)
        q = _quat_z(phi)
        for r_in, z0, z1 in segments:
            hr = (Ro - r_in) / 2
            hz = (z1 - z0) / 2
            rc = r_in + hr
            boxes.append(Box((hr, half_w, hz), (cx + rc * ux, cy + rc * uy, (z0 + z1) / 2),
                             tuple(q)))
        if c > 0:
            # Chamfer plane through (R, -c) and (R + c, 0) in the (radial, z) half plane; the box
            # lies on its material side (outward-down), thickness t, so nothing rises above z = 0.
            t = c / math.sqrt(2) + 1e-4
            L = c * math.sqrt(2)
            mid_r, mid_z = R + c / 2, -c / 2
            nrm_r, nrm_z = 1 / math.sqrt(2), -1 / math.sqrt(2)
            bc_r, bc_z = mid_r + nrm_r * t / 2, mid_z + nrm_z * t / 2
            # Box local x along the chamfer's normal (in-plane), z along the slope: rotate by
            # +45 deg about the local y (tangential) axis, then by phi about z.
            qy = np.array([0.0, math.sin(math.pi / 8), 0.0, math.cos(math.pi / 8)])
            qb = _quat_mul(q, qy)
            half_wc = (R + c) * math.tan(math.pi / n) * 1.05
            boxes.append(Box((t / 2, half_wc, L / 2), (cx + bc_r * ux, cy + bc_r * uy, bc_z),
                             tuple(qb)))
    bottom_h = 0.002
    boxes.append(Box((Ro, Ro, bottom_h / 2), (cx, cy, -depth - bottom_h / 2), (0.0, 0.0, 0.0, 1.0)))
    return boxes


FACE_ROW_M = 0.003
"""Height of the strips (along the tool's y) that :func:`face_boxes` lays the face in."""
FACE_RECESS_M = 5e-5
"""The face boxes' top lies this far below the rings' tops (z = 0)."""


def face_boxes(geom: PegHoleGeometry, hole_centers_xy_m: list[tuple[float, float]]) -> list[Box]:
    """The tool face outside the holes' rings of wall boxes, as boxes from z = -hole_depth_m up
    to z = -``FACE_RECESS_M`` within the disc of ``face_radius_m``: strips ``FACE_ROW_M`` high
    along y, each cut where it crosses a ring (``wall_outer_radius_m``), so no box overlaps a
    ring (two coplanar boxes under a peg make Bullet's contacts catch on the inner edges). A
    strip's box ends at the ring's chord at the strip's nearer edge, leaving slivers about
    ``FACE_ROW_M`` wide radially outside the rings, far narrower than a peg.

    The recess keeps a flange that sits on the rings resting on them alone (as validated
    before the face existed: the many coplanar strips under the 84 mm end flange disc made its
    seated force jitter) while a peg that lands away from every ring still meets a floor."""
    Rf = geom.face_radius_m
    if Rf <= 0.0:
        return []
    rho = geom.wall_outer_radius_m
    depth = geom.hole_depth_m
    boxes: list[Box] = []
    n_rows = max(1, math.ceil(2 * Rf / FACE_ROW_M))
    h = 2 * Rf / n_rows
    for k in range(n_rows):
        y0, y1 = -Rf + k * h, -Rf + (k + 1) * h
        y_far = max(abs(y0), abs(y1))
        if y_far >= Rf:
            y_far = min(abs(y0), abs(y1))  # the outermost strips: keep the part inside the disc
        w = math.sqrt(max(0.0, Rf * Rf - y_far * y_far))
        blocked = []
        for cx, cy in hole_centers_xy_m:
            dy = 0.0 if y0 <= cy <= y1 else min(abs(cy - y0), abs(cy - y1))
            if dy < rho:
                half = math.sqrt(rho * rho - dy * dy)
                blocked.append((cx - half, cx + half))
        x = -w
        for b0, b1 in sorted(blocked) + [(w, w)]:
            if b0 > x + 1e-6:
                x1 = min(b0, w)
                if x1 > x + 1e-6:
                    hz = (depth - FACE_RECESS_M) / 2
                    boxes.append(Box(((x1 - x) / 2, h / 2, hz), ((x + x1) / 2, (y0 + y1) / 2, -FACE_RECESS_M - hz),
                                     (0.0, 0.0, 0.0, 1.0)))
            x = max(x, b1)
    return boxes


def tool_hole_positions_m(peg_positions_m: tuple[tuple[float, float], ...]) -> list[tuple[float, float]]:
    """Hole centres (x, y) in the tool frame that mate with pegs at ``peg_positions_m`` in the
    flange frame under ``T_tool_flange_goal = Rx(pi)``: (x, y) -> (x, -y)."""
    return [(float(x), float(-y)) for x, y in peg_positions_m]


T_TOOL_FLANGE_GOAL = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0],
                               [0.0, 0.0, 0.0, 1.0]])
"""Mated pose of the end flange in the tool frame: Rx(pi), flange face on the tool face."""
