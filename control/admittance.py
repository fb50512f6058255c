"""Variable Cartesian admittance control (paper Eq. 6-7): a pure controller, state in, pose out.

Per Cartesian axis ``i`` (3 translations, then 3 rotations) the offset ``x_i`` of the commanded
pose from the reference pose obeys::

    M_i x_i'' + B_i x_i' + K_i x_i = F_i

* ``M_i`` is fixed (kg for translation, kg*m^2 for rotation),
* ``K_i`` comes from a 6-D policy action ``a`` in [0, 1]: ``K = k_min + a * (k_max - k_min)``
  (N/m for translation, N*m/rad for rotation),
* ``B_i = max(2 * zeta * sqrt(K_i * M_i), b_floor_i)``: the paper's fixed damping ratio
  ``zeta``, plus a contact-stability floor (see below),
* ``F`` is the gravity-compensated external wrench ``[f; tau]`` (N, N*m) acting on the tool,
  expressed at the controlled point (the origin of the controlled frame) with axes given by
  :attr:`AdmittanceConfig.offset_axes`: ``"base"`` (base-aligned axes, the default) or
  ``"ctrl"`` (the axes of the reference pose, i.e. tool axes).

The offset ``x = [dp; dtheta]`` is a position offset (m) and a rotation-vector offset (rad).
With ``offset_axes="base"``: ``p_cmd = p_ref + dp``, ``R_cmd = Exp(dtheta) @ R_ref``; with
``"ctrl"``: ``T_cmd = T_ref @ [Exp(dtheta), dp]``.

Discretisation: every axis is integrated with the exact zero-order-hold discretisation of its
linear second-order system (the 2x2 matrix exponential in closed form, for under-, critically
and over-damped axes). The free system is therefore stable for every ``K > 0`` and every
``dt_s`` (no explicit-Euler limit ``dt < 2/omega``), and changing ``K`` online only changes the
dynamics: the state ``(x, x')`` is carried over, so the commanded pose never jumps.

Contact stability (why the damping floor exists): against an environment of stiffness
``k_env`` whose force is measured one control period after the pose was commanded, the sampled
loop is stable only if ``B > k_env * dt / 2``; a further lag ``tau`` of the arm behind its
command (the force then acts on where the arm was) costs about ``k_env * tau`` more, so
``B > k_env * (dt / 2 + tau)`` (both checked numerically in ``tests/unit/test_admittance.py``).
The paper's ``2*zeta*sqrt(K*M)`` alone is far below that for soft ``K`` (e.g. 28 N*s/m for
K=100 N/m, M=2 kg, against 200 N*s/m for k_env=2e5 N/m at 2 ms). The stiffest environment in
pdlor's own simulator is the contact cell's flange drive (2e5 N/m, 2e3 N*m/rad in series with
the contact), and the daemon's command path (IK, ruckig's stream follower, the simulated UR's
servo and joint motors) lags its command by 0.84-0.99 ms at the 50-60 Hz of that contact mode
(``bench/bench_servo_response.py --smoother 10``; the follower alone 0.41-0.63 ms). So
``damping_min`` defaults to 400 N*s/m and 4 N*m*s/rad: stable against 2e5 N/m and 2e3 N*m/rad
at 2 ms with up to ~1 ms of lag. (At 300 / 3, sized on the servo and motors' 0.4 ms alone, the
loop through the daemon was marginal and rippled laterally on the tool face; at 150 / 1.5 it
fell into a 60 Hz limit cycle there, and which perturbation started it, e.g. the cadence of the
target poses, decided whether an episode failed.) Set it to zeros to get the paper's damping
exactly; a real arm's path needs its own lag measured.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pdlor.config import check_finite_fields
from pdlor.control._fast import all_finite, rotvec_to_matrix
from pdlor.control._fast import matrix_to_rotvec as _rotvec_of
from pdlor.errors import ConfigError, LimitViolation

Vec6 = tuple[float, float, float, float, float, float]


def _vec6(name: str, v: object, *, positive: bool = False, nonneg: bool = False) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape == ():
        a = np.full(6, float(a))
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{name}: expected 6 finite numbers, got {v!r}")
    if positive and np.any(a <= 0.0):
        raise ConfigError(f"{name}: every value must be > 0, got {v!r}")
    if nonneg and np.any(a < 0.0):
        raise ConfigError(f"{name}: every value must be >= 0, got {v!r}")
    return a


def check_action6(a: object, name: str = "stiffness action") -> np.ndarray:
    """``a`` as a float64 (6,) array in [0, 1]; anything else raises :class:`LimitViolation`."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LimitViolation(f"{name}: not numeric: {a!r}") from e
    if arr.shape != (6,):
        raise LimitViolation(f"{name}: expected 6 values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise LimitViolation(f"{name}: contains NaN or inf: {arr}")
    if np.any(arr < 0.0) or np.any(arr > 1.0):
        raise LimitViolation(f"{name}: values must lie in [0, 1], got {arr}")
    return arr


def discretize_msd(
    mass: np.ndarray, stiffness: np.ndarray, damping: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of ``M x'' + B x' + K x = F`` per axis (vectorised, K > 0).

    Returns ``(a00, a01, a10, a11, b0, b1)`` such that
    ``x+ = a00 x + a01 v + b0 F`` and ``v+ = a10 x + a11 v + b1 F``.
    """
    a = stiffness / mass  # omega^2
    b = damping / mass
    sigma = -0.5 * b
    q = sigma * sigma - a  # > 0 over-damped, < 0 under-damped
    t = dt_s
    mu = np.sqrt(np.abs(q))
    mut = mu * t
    small = mut < 1e-6
    safe_mu = np.where(small, 1.0, mu)
    c_osc = np.where(q < 0.0, np.cos(mut), np.cosh(mut))
    s_osc = np.where(q < 0.0, np.sin(mut), np.sinh(mut)) / safe_mu
    # series for mu*t -> 0 (critically damped or nearly): cos/cosh ~ 1 +- (mu t)^2/2, s ~ t
    sgn = np.where(q < 0.0, -1.0, 1.0)
    c = np.where(small, 1.0 + sgn * 0.5 * mut * mut, c_osc)
    s = np.where(small, t * (1.0 + sgn * mut * mut / 6.0), s_osc)
    e = np.exp(sigma * t)
    # expm(A t) = e^{sigma t} (c I + s (A - sigma I)),  A = [[0, 1], [-a, -b]]
    a00 = e * (c - s * sigma)
    a01 = e * s
    a10 = -e * s * a
    a11 = e * (c + s * (-b - sigma))
    b0 = (1.0 - a11 - b * a01) / stiffness
    b1 = a01 / mass
    return a00, a01, a10, a11, b0, b1


@dataclass(frozen=True)
class AdmittanceConfig:
    """Variable admittance parameters, per axis ``(x, y, z, rx, ry, rz)``."""

    mass_kg_or_kgm2: Vec6 = (2.0, 2.0, 2.0, 0.05, 0.05, 0.05)
    """Virtual inertia M: kg for the 3 translations, kg*m^2 for the 3 rotations (fixed)."""
    damping_ratio: float = 1.0
    """Damping ratio zeta (paper's fixed ratio). 1.0 = critically damped: the fastest response
    without overshoot, which avoids bouncing off the hole's chamfer; < 1 is oscillatory."""
    k_min: Vec6 = (100.0, 100.0, 100.0, 5.0, 5.0, 5.0)
    """Stiffness at action 0: N/m (translation), N*m/rad (rotation). Must be > 0."""
    k_max: Vec6 = (5000.0, 5000.0, 5000.0, 100.0, 100.0, 100.0)
    """Stiffness at action 1: N/m (translation), N*m/rad (rotation). Must be >= k_min."""
    damping_min: Vec6 = (400.0, 400.0, 400.0, 4.0, 4.0, 4.0)
    """Damping floor b_floor: N*s/m (translation), N*m*s/rad (rotation); B = max(2 zeta
    sqrt(K M), b_floor). Keep above k_env * (dt / 2 + arm lag) for contact stability (module
    docstring); zeros = paper."""
    initial_action: Vec6 = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
    """Stiffness action in force until the first set_stiffness_action (values in [0, 1])."""
    max_offset_m: float = 0.05
    """Clamp of each translational offset component |dp_i| (m)."""
    max_offset_rad: float = 0.3
    """Clamp of each rotational offset component |dtheta_i| (rad)."""
    offset_axes: Literal["base", "ctrl"] = "base"
    """Axes of the offset and of the input wrench: 'base' (base-aligned at the controlled
    point) or 'ctrl' (the reference pose's own axes, i.e. tool axes)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        _vec6("mass_kg_or_kgm2", self.mass_kg_or_kgm2, positive=True)
        kmin = _vec6("k_min", self.k_min, positive=True)
        kmax = _vec6("k_max", self.k_max, positive=True)
        if np.any(kmax < kmin):
            raise ConfigError(f"k_max must be >= k_min per axis: {self.k_max} vs {self.k_min}")
        _vec6("damping_min", self.damping_min, nonneg=True)
        if not (np.isfinite(self.damping_ratio) and self.damping_ratio > 0.0):
            raise ConfigError(f"damping_ratio must be > 0, got {self.damping_ratio}")
        try:
            check_action6(self.initial_action, "initial_action")
        except LimitViolation as e:
            raise ConfigError(str(e)) from e
        for name in ("max_offset_m", "max_offset_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"{name} must be > 0, got {v}")
        if self.offset_axes not in ("base", "ctrl"):
            raise ConfigError(f"offset_axes must be 'base' or 'ctrl', got {self.offset_axes!r}")


def _check_pose(name: str, T: object) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LimitViolation(f"{name}: not numeric") from e
    if T.shape != (4, 4) or not all_finite(T):
        raise LimitViolation(f"{name}: expected a finite 4x4 matrix, got shape {T.shape}")
    # R^T R = I and det R > 0, in scalar arithmetic (runs every tick via set_reference).
    (a, b, c), (d, e, f), (g, h, i) = T[:3, :3].tolist()
    err = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0), abs(c * c + f * f + i * i - 1.0),
              abs(a * b + d * e + g * h), abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if not (err <= 1e-6) or det < 0.0:
        raise LimitViolation(f"{name}: rotation part is not a proper rotation matrix")
    return T.copy()


class AdmittanceController:
    """6-D variable admittance; see the module docstring for the model, frames and units.

    Not thread-safe; one instance per control loop. ``update`` allocates only its result.
    """

    def __init__(self, cfg: AdmittanceConfig | None = None) -> None:
        self.cfg = cfg or AdmittanceConfig()
        c = self.cfg
        self._m = _vec6("mass", c.mass_kg_or_kgm2)
        self._kmin = _vec6("k_min", c.k_min)
        self._kmax = _vec6("k_max", c.k_max)
        self._bmin = _vec6("damping_min", c.damping_min)
        self._lim = np.array([c.max_offset_m] * 3 + [c.max_offset_rad] * 3)
        self._x = np.zeros(6)
        self._v = np.zeros(6)
        self._k = np.empty(6)
        self._b = np.empty(6)
        self._action = np.empty(6)
        self._T_ref = np.eye(4)
        self._coef: tuple[np.ndarray, ...] | None = None
        self._coef_dt = -1.0
        self._apply_action(np.asarray(c.initial_action, dtype=np.float64))

    # ------------------------------------------------------------------ parameters
    def _apply_action(self, a: np.ndarray) -> None:
        self._action[:] = a
        self._k[:] = self._kmin + a * (self._kmax - self._kmin)
        self._b[:] = np.maximum(2.0 * self.cfg.damping_ratio * np.sqrt(self._k * self._m), self._bmin)
        self._coef = None

    def set_stiffness_action(self, a: np.ndarray) -> None:
        """Set K from a 6-D action in [0, 1] (linear map to [k_min, k_max] per axis).

        NaN/inf, a length other than 6 or a value outside [0, 1] raises
        :class:`~pdlor.errors.LimitViolation` and nothing is applied. The state is kept.
        """
        self._apply_action(check_action6(a))

    @property
    def stiffness(self) -> np.ndarray:
        """Current K (6,): N/m, N*m/rad."""
        return self._k.copy()

    @property
    def damping(self) -> np.ndarray:
        """Current B (6,): N*s/m, N*m*s/rad."""
        return self._b.copy()

    @property
    def action(self) -> np.ndarray:
        """The stiffness action in force (6,), in [0, 1]."""
        return self._action.copy()

    # ------------------------------------------------------------------ state
    @property
    def offset(self) -> np.ndarray:
        """Current offset x = [dp (m); dtheta (rad)] from the reference, in offset_axes."""
        return self._x.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Current offset rate x' (m/s, rad/s)."""
        return self._v.copy()

    @property
    def reference(self) -> np.ndarray:
        """Reference (equilibrium) pose T_base_ctrl (4x4)."""
        return self._T_ref.copy()

    def reset(self, T_base_ref: np.ndarray) -> None:
        """Set the reference pose (base frame) and zero the offset and its velocity."""
        self._T_ref = _check_pose("T_base_ref", T_base_ref)
        self._x[:] = 0.0
        self._v[:] = 0.0

    def set_reference(self, T_base_ref: np.ndarray) -> None:
        """Move the reference without a jump in the command: the offset is re-expressed so
        that the currently commanded pose stays the same (the velocity is kept, rotated into
        the new reference's axes with ``offset_axes='ctrl'``)."""
        T_new = _check_pose("T_base_ref", T_base_ref)
        T_cmd = self.command()
        if self.cfg.offset_axes == "base":
            self._x[:3] = T_cmd[:3, 3] - T_new[:3, 3]
            self._x[3:] = _rotvec_of(T_cmd[:3, :3] @ T_new[:3, :3].T)
        else:
            # T_new^-1 T_cmd of rigid transforms (both checked proper rotations)
            Rt = T_new[:3, :3].T
            R_turn = Rt @ self._T_ref[:3, :3]
            self._x[:3] = Rt @ (T_cmd[:3, 3] - T_new[:3, 3])
            self._x[3:] = _rotvec_of(Rt @ T_cmd[:3, :3])
            self._v[:3] = R_turn @ self._v[:3]
            self._v[3:] = R_turn @ self._v[3:]
        self._T_ref = T_new

    def set_axis_state(self, axis: int, offset: float, velocity: float = 0.0) -> None:
        """Overwrite one axis's offset (m or rad) and rate: for controllers that drive an axis
        by another law (the PD force baseline's insertion axis)."""
        lim = self._lim[axis]
        self._x[axis] = min(max(float(offset), -lim), lim)
        self._v[axis] = float(velocity)

    def command(self) -> np.ndarray:
        """The commanded pose T_base_ctrl = reference composed with the current offset."""
        T = np.eye(4)
        dR = rotvec_to_matrix(self._x[3:])
        if self.cfg.offset_axes == "base":
            T[:3, :3] = dR @ self._T_ref[:3, :3]
            T[:3, 3] = self._T_ref[:3, 3] + self._x[:3]
        else:
            T[:3, :3] = self._T_ref[:3, :3] @ dR
            T[:3, 3] = self._T_ref[:3, 3] + self._T_ref[:3, :3] @ self._x[:3]
        return T

    def update(self, wrench_ctrl: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance one period with the external wrench held constant over it (ZOH).

        ``wrench_ctrl``: [fx, fy, fz, tx, ty, tz] in N and N*m, external wrench on the tool at
        the controlled point, axes per ``offset_axes``. A non-finite or wrong-length wrench, or
        ``dt_s <= 0``, leaves the state untouched (the command holds). Returns the commanded
        pose T_base_ctrl (4x4).
        """
        w = np.asarray(wrench_ctrl, dtype=np.float64)
        if w.shape != (6,) or not (dt_s > 0.0) or not all_finite(w):
            return self.command()
        if self._coef is None or dt_s != self._coef_dt:
            self._coef = discretize_msd(self._m, self._k, self._b, dt_s)
            self._coef_dt = dt_s
        a00, a01, a10, a11, b0, b1 = self._coef
        x, v = self._x, self._v
        x_new = a00 * x + a01 * v + b0 * w
        v_new = a10 * x + a11 * v + b1 * w
        # clamp the offset; stop the outward motion of a clamped axis
        lim = self._lim
        over = np.abs(x_new) > lim
        if over.any():
            x_new = np.clip(x_new, -lim, lim)
            outward = over & (v_new * x_new > 0.0)
            v_new[outward] = 0.0
        x[:] = x_new
        v[:] = v_new
        return self.command()
