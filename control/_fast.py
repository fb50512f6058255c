"""Small-vector helpers for the 500 Hz path: numpy's generic wrappers (np.all, np.cross,
np.linalg.norm) cost microseconds each on 3- and 6-vectors, which adds up in one tick."""

from __future__ import annotations

import math

import numpy as np

from pdlor.geometry import rotation_to_quat_scalar

_F64 = np.dtype(np.float64)


def as_f64(a: object) -> np.ndarray:
    """``np.asarray(a, dtype=np.float64)``, returning ``a`` itself without the call when it
    already is a float64 ndarray (the call costs more than the check on the 500 Hz path)."""
    if type(a) is np.ndarray and a.dtype is _F64:  # type: ignore[union-attr]
        return a  # type: ignore[return-value]
    return np.asarray(a, dtype=np.float64)


def all_finite(a: np.ndarray) -> bool:
    """True when every element is finite (conservative: elements whose sum overflows, beyond
    about 1e308, also count as non-finite). A NaN or an inf makes the sum NaN or inf; summing
    the elements as Python floats costs a fraction of a numpy reduction or a BLAS dot on 3 to
    16 elements."""
    return math.isfinite(sum(a.tolist() if a.ndim == 1 else a.ravel().tolist()))


def finite_list6(a: np.ndarray) -> list[float] | None:
    """``a.tolist()`` when ``a`` is a (6,) array of finite values, else None: the check and the
    values for the arithmetic after it from one conversion (same test as :func:`all_finite`)."""
    if a.shape != (6,):
        return None
    values = a.tolist()
    return values if math.isfinite(sum(values)) else None


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (same result as pdlor.geometry.rotvec_to_matrix), scalar arithmetic."""
    x, y, z = float(rv[0]), float(rv[1]), float(rv[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-24:
        return np.eye(3)
    th = math.sqrt(th2)
    s = math.sin(th) / th
    c = (1.0 - math.cos(th)) / th2
    return np.array([
        [1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
        [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
        [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)],
    ])


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of a proper rotation matrix (3x3, or the
    rotation block of a 4x4); same result as pdlor.geometry.matrix_to_rotvec, scalar
    arithmetic, no validation (for matrices the control code produced itself)."""
    x, y, z, w = rotation_to_quat_scalar(R)
    sv = math.sqrt(x * x + y * y + z * z)
    if sv < 1e-12:
        return np.array((2.0 * x, 2.0 * y, 2.0 * z))
    k = 2.0 * math.atan2(sv, w) / sv
    return np.array((x * k, y * k, z * k))
