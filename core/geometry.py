"""Rigid-body poses with named frames, numpy only.

A :class:`Pose` is the pose of frame ``child`` expressed in frame ``frame``: ``T_<frame>_<child>``.
Quaternions are ``quat_xyzw`` (scalar last) everywhere in pdlor and on the wire; UR's rotation
vectors are converted only in the UR driver (:func:`rotvec_to_quat`, :func:`quat_to_rotvec`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

try:
    import cython
except ImportError:  # only the wheel's build needs Cython (pdlor._native)
    from pdlor._native import cython_shim as cython

from pdlor.errors import LimitViolation


def _finite(name: str, a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise LimitViolation(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LimitViolation(f"{name} contains NaN or inf: {a}")
    return a


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise LimitViolation(f"quaternion has zero or non-finite norm: {q}")
    q = q / n
    return q if q[3] >= 0.0 else -q


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = quat_normalize(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0.0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    return quat_normalize(np.array(q))


@cython.locals(r00=cython.double, r01=cython.double, r02=cython.double, r10=cython.double,
               r11=cython.double, r12=cython.double, r20=cython.double, r21=cython.double,
               r22=cython.double, t=cython.double, s=cython.double, x=cython.double,
               y=cython.double, z=cython.double, w=cython.double, n=cython.double)
def rotation_to_quat_scalar(T: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of the rotation block of ``T`` (3x3 or
    4x4), in scalar arithmetic (same result as :func:`matrix_to_quat` for a proper rotation
    matrix). No validation: for matrices the code itself produced (forward kinematics, the
    controllers' own products), where numpy's per-call overhead on 3x3 arrays dominates."""
    r = T.tolist()
    r00, r01, r02 = r[0][0], r[0][1], r[0][2]
    r10, r11, r12 = r[1][0], r[1][1], r[1][2]
    r20, r21, r22 = r[2][0], r[2][1], r[2][2]
    t = r00 + r11 + r22
    if t > 0.0:
        s = 2.0 * math.sqrt(t + 1.0)
        x, y, z, w = (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        x, y, z, w = 0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        x, y, z, w = (r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        x, y, z, w = (r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        n = -n
    return x / n, y / n, z / n, w / n


def _rotation_to_quat_fast(T: np.ndarray) -> np.ndarray:
    return np.array(rotation_to_quat_scalar(T))


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quat(R)
    return quat_to_rotvec(q)


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.array([0.5 * rv[0], 0.5 * rv[1], 0.5 * rv[2], 1.0]) / np.sqrt(1 + 0.25 * th * th)
    k = rv / th
    return quat_normalize(np.concatenate([k * np.sin(th / 2), [np.cos(th / 2)]]))


def quat_to_rotvec(q_xyzw: np.ndarray) -> np.ndarray:
    q = quat_normalize(q_xyzw)
    v = q[:3]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v
    th = 2.0 * np.arctan2(s, q[3])
    return v / s * th


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the rotation that takes R_a to R_b."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def slerp_quat(q0_xyzw: np.ndarray, q1_xyzw: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions, ``s`` in [0, 1], along the shorter arc."""
    q0 = np.asarray(q0_xyzw, dtype=np.float64)
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)


def trapezoid_duration(distance: float, v_max: float, a_max: float) -> tuple[float, float, float]:
    """(total time, accel time, peak speed) of a rest-to-rest trapezoid over ``distance`` >= 0."""
    if distance <= 0.0:
        return 0.0, 0.0, 0.0
    if distance >= v_max * v_max / a_max:
        ta = v_max / a_max
        return distance / v_max + ta, ta, v_max
    ta = math.sqrt(distance / a_max)
    return 2.0 * ta, ta, a_max * ta


def trapezoid_sample(t: float, T: float, ta: float, vp: float, distance: float) -> tuple[float, float]:
    """(s, ds/dt) at time ``t`` of the trapezoid from :func:`trapezoid_duration`."""
    if T <= 0.0 or t >= T:
        return distance, 0.0
    if t <= 0.0:
        return 0.0, 0.0
    a = vp / ta
    if t < ta:
        return 0.5 * a * t * t, a * t
    if t <= T - ta:
        return 0.5 * a * ta * ta + vp * (t - ta), vp
    r = T - t
    return distance - 0.5 * a * r * r, a * r


@dataclass(frozen=True)
class Pose:
    """Pose of frame ``child`` in frame ``frame`` (``T_frame_child``); metres, unit quaternion."""

    position_m: np.ndarray
    quat_xyzw: np.ndarray
    frame: str = "base"
    child: str = "tool0"

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _finite("position_m", self.position_m, (3,)))
        q = _finite("quat_xyzw", self.quat_xyzw, (4,))
        object.__setattr__(self, "quat_xyzw", quat_normalize(q))

    @classmethod
    def trusted(cls, position_m: np.ndarray, quat_xyzw: np.ndarray, frame: str = "base",
                child: str = "tool0") -> Pose:
        """A Pose without re-validation, for values the code itself produced (e.g. forward
        kinematics in a 500 Hz loop): ``position_m`` must already be a finite float64 (3,)
        array and ``quat_xyzw`` a unit float64 (4,) array with w >= 0. The arrays are taken
        as they are (not copied). Anything from outside goes through the normal constructor."""
        p = object.__new__(cls)
        d = p.__dict__  # the frozen dataclass's fields, without its per-field object.__setattr__
        d["position_m"] = position_m
        d["quat_xyzw"] = quat_xyzw
        d["frame"] = frame
        d["child"] = child
        return p

    @classmethod
    def from_matrix_trusted(cls, T: np.ndarray, frame: str = "base", child: str = "tool0") -> Pose:
        """:meth:`from_matrix` without validation, for a finite rigid transform the code itself
        computed (forward kinematics): about 10x faster."""
        return cls.trusted(T[:3, 3].copy(), _rotation_to_quat_fast(T), frame, child)

    @classmethod
    def identity(cls, frame: str = "base", child: str = "tool0") -> Pose:
        return cls(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), frame, child)

    @classmethod
    def from_matrix(cls, T: np.ndarray, frame: str = "base", child: str = "tool0") -> Pose:
        T = _finite("T", T, (4, 4))
        return cls(T[:3, 3].copy(), matrix_to_quat(T[:3, :3]), frame, child)

    @classmethod
    def from_rotvec(
        cls, pos_m: np.ndarray, rotvec_rad: np.ndarray, frame: str = "base", child: str = "tool0"
    ) -> Pose:
        return cls(np.asarray(pos_m, float), rotvec_to_quat(_finite("rotvec", rotvec_rad, (3,))), frame, child)

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(self.quat_xyzw)
        T[:3, 3] = self.position_m
        return T

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quat_xyzw)

    def rotvec(self) -> np.ndarray:
        return quat_to_rotvec(self.quat_xyzw)

    def as_array(self) -> np.ndarray:
        """``[x, y, z, qx, qy, qz, qw]``: the wire layout."""
        out = np.empty(7)
        out[:3] = self.position_m
        out[3:] = self.quat_xyzw
        return out

    def inverse(self) -> Pose:
        return Pose.from_matrix(np.linalg.inv(self.matrix()), self.child, self.frame)

    def __matmul__(self, other: Pose) -> Pose:
        if self.child != other.frame:
            raise ValueError(f"cannot compose T_{self.frame}_{self.child} with T_{other.frame}_{other.child}")
        return Pose.from_matrix(self.matrix() @ other.matrix(), self.frame, other.child)
