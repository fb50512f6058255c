"""Generated triangle meshes (Wavefront OBJ) for the robot cell: exact cylinders and tool
flanges with real blind holes.

PyBullet's built-in cylinder visual renders slightly inflated in the tiny renderer (about
0.85 mm on a 25 mm flange), so every cylinder here is an explicit mesh; OBJ meshes render
exactly (depth residual about 1 um). Frames: the axis is z; a flange's frame is the centre of its
top face with z pointing *into* the flange (the insertion direction), spanning z in [0, thickness].

The top face of a flange with holes is triangulated exactly without a general-purpose
triangulator: the disk is cut into convex sectors, one per hole (bisectors between neighbouring
holes), each sector is star-shaped about its hole's centre, and rays from the hole centre to
fixed boundary samples give a quad strip between the hole circle and the sector boundary.
Neighbouring sectors share the samples on their common edge, so the surface is watertight.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pdlor.errors import ConfigError


@dataclass
class Mesh:
    """Triangles with one normal per vertex (flat faces get their own vertices)."""

    vertices: list[tuple[float, float, float]] = field(default_factory=list)
    normals: list[tuple[float, float, float]] = field(default_factory=list)
    faces: list[tuple[int, int, int]] = field(default_factory=list)

    def add_vertex(self, p: np.ndarray | tuple[float, ...], n: np.ndarray | tuple[float, ...]) -> int:
        self.vertices.append((float(p[0]), float(p[1]), float(p[2])))
        self.normals.append((float(n[0]), float(n[1]), float(n[2])))
        return len(self.vertices) - 1

    def add_triangle(self, a: int, b: int, c: int, outward: np.ndarray | None = None) -> None:
        """Add triangle a-b-c, wound counter-clockwise seen from ``outward`` (default: the
        vertices' own normals)."""
        pa, pb_, pc = (np.asarray(self.vertices[i]) for i in (a, b, c))
        nrm = np.cross(pb_ - pa, pc - pa)
        if float(np.dot(nrm, nrm)) < 1e-30:
            return  # degenerate
        want = np.asarray(outward) if outward is not None else np.asarray(self.normals[a])
        if float(np.dot(nrm, want)) < 0.0:
            b, c = c, b
        self.faces.append((a, b, c))

    def extend(self, other: Mesh) -> None:
        off = len(self.vertices)
        self.vertices += other.vertices
        self.normals += other.normals
        self.faces += [(a + off, b + off, c + off) for a, b, c in other.faces]

    def obj_text(self) -> str:
        out = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in self.vertices]
        out += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in self.normals]
        out += [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}" for a, b, c in self.faces]
        return "\n".join(out) + "\n"


def write_obj(mesh: Mesh, stem: str) -> Path:
    """Write ``mesh`` to a content-addressed OBJ in the temp folder (PyBullet caches by name)."""
    text = mesh.obj_text()
    digest = hashlib.sha1(text.encode()).hexdigest()[:16]
    path = Path(tempfile.gettempdir()) / f"pdlor_{stem}_{digest}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{digest}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def _ring(n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def cylinder(radius_m: float, z0_m: float, z1_m: float, segments: int = 48) -> Mesh:
    """Closed cylinder about z from ``z0_m`` to ``z1_m``."""
    m = Mesh()
    ring = _ring(segments)
    lo, hi = min(z0_m, z1_m), max(z0_m, z1_m)
    for z, nz in ((lo, -1.0), (hi, 1.0)):
        c = m.add_vertex((0.0, 0.0, z), (0.0, 0.0, nz))
        idx = [m.add_vertex((radius_m * x, radius_m * y, z), (0.0, 0.0, nz)) for x, y in ring]
        for k in range(segments):
            m.add_triangle(c, idx[k], idx[(k + 1) % segments])
    bot = [m.add_vertex((radius_m * x, radius_m * y, lo), (x, y, 0.0)) for x, y in ring]
    top = [m.add_vertex((radius_m * x, radius_m * y, hi), (x, y, 0.0)) for x, y in ring]
    for k in range(segments):
        k1 = (k + 1) % segments
        out = np.array([*ring[k], 0.0])
        m.add_triangle(bot[k], bot[k1], top[k1], out)
        m.add_triangle(bot[k], top[k1], top[k], out)
    return m


def _sector_boundaries(holes: np.ndarray) -> list[tuple[float, float]] | None:
    """Angular sectors [start, end) (radians, end > start) around the disk centre, one per hole
    in the order given; None for a single hole (the whole disk)."""
    n = len(holes)
    if n == 1:
        return None
    ang = np.arctan2(holes[:, 1], holes[:, 0])
    order = np.argsort(ang)
    a = ang[order]
    bounds = [None] * n
    for i in range(n):
        prev_a = a[i - 1] - (2 * np.pi if i == 0 else 0.0)
        next_a = a[(i + 1) % n] + (2 * np.pi if i == n - 1 else 0.0)
        bounds[order[i]] = ((prev_a + a[i]) / 2.0, (a[i] + next_a) / 2.0)
    return bounds  # type: ignore[return-value]


def flange_with_holes(radius_m: float, thickness_m: float, holes_xy_m: list[tuple[float, float]] | tuple,
                      hole_radius_m: float, hole_depth_m: float, edge_samples: int = 28,
                      arc_samples: int = 64) -> tuple[Mesh, list[Mesh]]:
    """A flange (disk of ``radius_m`` x ``thickness_m``) with blind holes.

    Returns ``(body, holes)``: the body (top face with the hole openings, outer wall, bottom)
    and one mesh per hole (its wall and bottom), so holes can be coloured and segmented apart.
    Frame: top-face centre, z into the flange. Raises ConfigError if the hole layout cannot be
    cut into convex sectors (a gap of more than 180 degrees between holes, or a hole crossing
    its sector's edge)."""
    H = np.asarray(holes_xy_m, dtype=np.float64).reshape(-1, 2)
    R, rh = float(radius_m), float(hole_radius_m)
    if len(H) == 0:
        raise ConfigError("flange_with_holes: no holes")
    if hole_depth_m >= thickness_m:
        raise ConfigError("flange_with_holes: hole deeper than the flange")
    up = np.array([0.0, 0.0, -1.0])  # out of the top face
    sectors = _sector_boundaries(H)
    # Shared boundary samples: radial edges (without the centre) keyed by angle.
    edge_cache: dict[float, list[np.ndarray]] = {}

    def edge_points(theta: float) -> list[np.ndarray]:
        key = round(math.remainder(theta, 2 * math.pi), 12)
        if key not in edge_cache:
            d = np.array([math.cos(theta), math.sin(theta)])
            edge_cache[key] = [R * t * d for t in np.linspace(0.0, 1.0, edge_samples + 1)[1:]]
        return edge_cache[key]

    body = Mesh()
    hole_meshes: list[Mesh] = []
    arc_pts: list[tuple[float, np.ndarray]] = []
    for j, c in enumerate(H):
        if float(np.linalg.norm(c)) + rh >= R - 1e-4:
            raise ConfigError(f"flange_with_holes: hole {j} reaches the rim")
        if sectors is None:
            a0, a1 = 0.0, 2 * math.pi
            k_arc = arc_samples * 3
            boundary = [R * np.array([math.cos(t), math.sin(t)]) for t in np.linspace(a0, a1, k_arc + 1)[:-1]]
            closed = True
        else:
            a0, a1 = sectors[j]
            if a1 - a0 > math.pi - 1e-6:
                raise ConfigError("flange_with_holes: holes leave a gap over 180 degrees (non-convex sector)")
            for t in (a0, a1):
                d = np.array([math.cos(t), math.sin(t)])
                dist = abs(d[0] * c[1] - d[1] * c[0])
                if float(np.dot(d, c)) <= 0.0 or dist <= rh + 1e-4:
                    raise ConfigError(f"flange_with_holes: hole {j} crosses its sector edge")
            k_arc = max(8, int(round(arc_samples * (a1 - a0) / (2 * math.pi / 3))))
            arc = [R * np.array([math.cos(t), math.sin(t)]) for t in np.linspace(a0, a1, k_arc + 1)]
            # CCW: centre -> out along a0 -> arc -> back along a1 to the centre.
            boundary = [np.zeros(2)] + edge_points(a0)[:-1] + arc + edge_points(a1)[-2::-1]
            closed = True
        for k_, p in enumerate(boundary):
            if sectors is None or 0 < k_ < len(boundary):
                if abs(float(np.linalg.norm(p)) - R) < 1e-12:
                    arc_pts.append((math.atan2(p[1], p[0]), p))
        phis = [math.atan2(p[1] - c[1], p[0] - c[0]) for p in boundary]
        inner = [c + rh * np.array([math.cos(f), math.sin(f)]) for f in phis]
        nb = len(boundary)
        bi = [body.add_vertex((p[0], p[1], 0.0), up) for p in boundary]
        ii = [body.add_vertex((p[0], p[1], 0.0), up) for p in inner]
        last = nb if closed else nb - 1
        for k in range(last):
            k1 = (k + 1) % nb
            body.add_triangle(ii[k], bi[k], bi[k1], up)
            body.add_triangle(ii[k], bi[k1], ii[k1], up)
        # The hole: wall (normals towards the axis) and bottom, through the same ring points.
        hm = Mesh()
        wall_top, wall_bot = [], []
        for p, f in zip(inner, phis, strict=True):
            nrm = (-math.cos(f), -math.sin(f), 0.0)
            wall_top.append(hm.add_vertex((p[0], p[1], 0.0), nrm))
            wall_bot.append(hm.add_vertex((p[0], p[1], hole_depth_m), nrm))
        for k in range(nb):
            k1 = (k + 1) % nb
            inward = np.array([c[0] - (inner[k][0] + inner[k1][0]) / 2, c[1] - (inner[k][1] + inner[k1][1]) / 2, 0.0])
            hm.add_triangle(wall_top[k], wall_bot[k], wall_bot[k1], inward)
            hm.add_triangle(wall_top[k], wall_bot[k1], wall_top[k1], inward)
        cb = hm.add_vertex((c[0], c[1], hole_depth_m), up)
        bot = [hm.add_vertex((p[0], p[1], hole_depth_m), up) for p in inner]
        for k in range(nb):
            hm.add_triangle(cb, bot[k], bot[(k + 1) % nb], up)
        hole_meshes.append(hm)
    # Outer wall and bottom through the rim samples of the top face (shared positions).
    seen: dict[float, np.ndarray] = {}
    for a, p in arc_pts:
        seen.setdefault(round(a % (2 * math.pi), 10), p)
    rim = [seen[k] for k in sorted(seen)]
    nr = len(rim)
    down = np.array([0.0, 0.0, 1.0])
    top = [body.add_vertex((p[0], p[1], 0.0), (p[0] / R, p[1] / R, 0.0)) for p in rim]
    low = [body.add_vertex((p[0], p[1], thickness_m), (p[0] / R, p[1] / R, 0.0)) for p in rim]
    cb = body.add_vertex((0.0, 0.0, thickness_m), down)
    bot = [body.add_vertex((p[0], p[1], thickness_m), down) for p in rim]
    for k in range(nr):
        k1 = (k + 1) % nr
        out = np.array([(rim[k][0] + rim[k1][0]) / 2, (rim[k][1] + rim[k1][1]) / 2, 0.0])
        body.add_triangle(top[k], low[k], low[k1], out)
        body.add_triangle(top[k], low[k1], top[k1], out)
        body.add_triangle(cb, bot[k], bot[k1], down)
    return body, hole_meshes
