"""F/T wrench processing: bias, payload gravity compensation, transport to the control frame,
optional low-pass filter. Pure numpy; one instance per control loop.

Sign convention (the one the rest of pdlor uses): a wrench is what the tool side (payload plus
environment) exerts on the sensor, in the sensor frame ``ft_sensor``. The raw reading is
modelled as::

    w_raw_ft = bias + w_gravity_ft(R_base_ft) + w_ext_ft

with ``w_gravity_ft = [m g_ft; c x m g_ft]``, ``g_ft = R_base_ft^T g_b``, payload mass ``m``
(kg) and centre of mass ``c`` (m, in the sensor frame). After compensation ``w_ext_ft`` is the
external (contact) wrench at the sensor origin. It is then transported to the control point
``r = p_ft_ctrl`` (the controlled frame's origin in the sensor frame)::

    f_ctrl = f,   tau_ctrl = tau - r x f

and expressed in ``output_axes``: ``"base"`` (base-aligned axes at the control point; the
default, matching :class:`~pdlor.control.admittance.AdmittanceConfig` ``offset_axes="base"``)
or ``"ctrl"`` (the controlled frame's own axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

try:
    import cython
except ImportError:  # only the wheel's build needs Cython (pdlor._native)
    from pdlor._native import cython_shim as cython

from pdlor.config import check_finite_fields
from pdlor.control._fast import as_f64, cross3
from pdlor.errors import ConfigError
from pdlor.geometry import rotvec_to_matrix

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class WrenchProcessorConfig:
    """Payload, bias, control point and filter of the wrench processing."""

    payload_mass_kg: float = 0.0
    """Mass hanging on the sensor (flange + pegs + gripper), kg."""
    payload_com_ft_m: Vec3 = (0.0, 0.0, 0.0)
    """Payload centre of mass in the sensor frame, m."""
    bias_ft: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    """Initial sensor bias [N, N, N, N*m, N*m, N*m]; replaced by zero()."""
    ctrl_position_ft_m: Vec3 = (0.0, 0.0, 0.0)
    """Control point (controlled frame origin) in the sensor frame, m. The ControlPipeline
    fills it from its kinematic model and controlled_frame."""
    ctrl_rotvec_ft_rad: Vec3 = (0.0, 0.0, 0.0)
    """Orientation of the controlled frame in the sensor frame (rotation vector, rad); used
    only with output_axes='ctrl'. Filled by the ControlPipeline."""
    output_axes: Literal["base", "ctrl"] = "base"
    """'base': base-aligned axes at the control point; 'ctrl': controlled-frame axes."""
    cutoff_hz: float | None = None
    """First-order low-pass cutoff (Hz) applied to the output; None = no filter."""
    gravity_b_m_s2: Vec3 = (0.0, 0.0, -9.80665)
    """Gravity in the base frame, m/s^2."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if not (np.isfinite(self.payload_mass_kg) and self.payload_mass_kg >= 0.0):
            raise ConfigError(f"payload_mass_kg must be >= 0, got {self.payload_mass_kg}")
        if self.cutoff_hz is not None and not (np.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise ConfigError(f"cutoff_hz must be > 0 or None, got {self.cutoff_hz}")
        if self.output_axes not in ("base", "ctrl"):
            raise ConfigError(f"output_axes must be 'base' or 'ctrl', got {self.output_axes!r}")
        for name, n in (("payload_com_ft_m", 3), ("bias_ft", 6), ("ctrl_position_ft_m", 3),
                        ("ctrl_rotvec_ft_rad", 3), ("gravity_b_m_s2", 3)):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ConfigError(f"{name}: expected {n} finite numbers")


class WrenchProcessor:
    """Bias + gravity compensation + transport + filter; see the module docstring."""

    def __init__(self, cfg: WrenchProcessorConfig | None = None) -> None:
        self.cfg = cfg or WrenchProcessorConfig()
        c = self.cfg
        self._m = float(c.payload_mass_kg)
        self._com = np.asarray(c.payload_com_ft_m, dtype=np.float64).copy()
        self._g_b = np.asarray(c.gravity_b_m_s2, dtype=np.float64).copy()
        self.bias_ft = np.asarray(c.bias_ft, dtype=np.float64).copy()
        self._r = np.asarray(c.ctrl_position_ft_m, dtype=np.float64).copy()
        self._R_ft_ctrl = rotvec_to_matrix(np.asarray(c.ctrl_rotvec_ft_rad, dtype=np.float64))
        self._base = c.output_axes == "base"
        self._g_b_l = tuple(float(v) for v in self._g_b)
        self._com_l = tuple(float(v) for v in self._com)
        self._r_l = tuple(float(v) for v in self._r)
        self._filt = np.zeros(6)
        self._have_filt = False
        self._ext_ft = np.zeros(6)
        self._out = np.zeros(6)

    def gravity_ft(self, R_base_ft: np.ndarray) -> np.ndarray:
        """The payload's gravity wrench in the sensor frame, [N; N*m]."""
        f = self._m * (np.asarray(R_base_ft).T @ self._g_b)
        return np.concatenate([f, cross3(self._com, f)])

    def zero(self, wrench_ft: np.ndarray, R_base_ft: np.ndarray) -> None:
        """Take the bias from a reading with no external contact: bias = raw - gravity."""
        w = np.asarray(wrench_ft, dtype=np.float64)
        self.bias_ft = w - self.gravity_ft(R_base_ft)
        self.reset_filter()

    def reset_filter(self) -> None:
        """Forget the filter state (the next sample passes through unfiltered)."""
        self._have_filt = False

    @property
    def external_ft(self) -> np.ndarray:
        """The last compensated wrench at the sensor origin, sensor axes (for limit checks)."""
        return self._ext_ft.copy()

    @cython.locals(r00=cython.double, r01=cython.double, r02=cython.double, r10=cython.double,
                   r11=cython.double, r12=cython.double, r20=cython.double, r21=cython.double,
                   r22=cython.double, gx=cython.double, gy=cython.double, gz=cython.double,
                   mass=cython.double, fgx=cython.double, fgy=cython.double, fgz=cython.double,
                   cx=cython.double, cy=cython.double, cz=cython.double, w0=cython.double,
                   w1=cython.double, w2=cython.double, w3=cython.double, w4=cython.double,
                   w5=cython.double, b0=cython.double, b1=cython.double, b2=cython.double,
                   b3=cython.double, b4=cython.double, b5=cython.double, fx=cython.double,
                   fy=cython.double, fz=cython.double, tx=cython.double, ty=cython.double,
                   tz=cython.double, rx=cython.double, ry=cython.double, rz=cython.double)
    def process(self, wrench_ft: np.ndarray, R_base_ft: np.ndarray, dt_s: float) -> np.ndarray:
        """Raw sensor wrench (6,) + sensor orientation R_base_ft -> external wrench (6,) at the
        control point in output_axes, filtered when cutoff_hz is set. A non-finite reading
        returns the last output unchanged (the caller's safety check sees the NaN)."""
        w = as_f64(wrench_ft)
        R = np.asarray(R_base_ft, dtype=np.float64)
        if w.shape != (6,) or R.shape != (3, 3):
            return self._out.copy()
        # Scalar arithmetic (numpy calls on 3-vectors cost ~1-5 us each; this runs at 500 Hz).
        # Same formulas as gravity_ft(): f_g = m R^T g_b, tau_g = c x f_g.
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        w0, w1, w2, w3, w4, w5 = w.tolist()
        # all_finite on the values already taken out (a NaN or an inf makes a sum non-finite)
        if not (math.isfinite(w0 + w1 + w2 + w3 + w4 + w5)
                and math.isfinite(r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21 + r22)):
            return self._out.copy()
        gx, gy, gz = self._g_b_l
        mass = self._m
        fgx = mass * (r00 * gx + r10 * gy + r20 * gz)
        fgy = mass * (r01 * gx + r11 * gy + r21 * gz)
        fgz = mass * (r02 * gx + r12 * gy + r22 * gz)
        cx, cy, cz = self._com_l
        b0, b1, b2, b3, b4, b5 = self.bias_ft.tolist()
        fx, fy, fz = w0 - b0 - fgx, w1 - b1 - fgy, w2 - b2 - fgz
        tx = w3 - b3 - (cy * fgz - cz * fgy)
        ty = w4 - b4 - (cz * fgx - cx * fgz)
        tz = w5 - b5 - (cx * fgy - cy * fgx)
        self._ext_ft[:] = (fx, fy, fz, tx, ty, tz)
        # transport to the control point: tau_ctrl = tau - r x f
        rx, ry, rz = self._r_l
        tx, ty, tz = tx - (ry * fz - rz * fy), ty - (rz * fx - rx * fz), tz - (rx * fy - ry * fx)
        if self._base:
            out = np.array((r00 * fx + r01 * fy + r02 * fz, r10 * fx + r11 * fy + r12 * fz,
                            r20 * fx + r21 * fy + r22 * fz, r00 * tx + r01 * ty + r02 * tz,
                            r10 * tx + r11 * ty + r12 * tz, r20 * tx + r21 * ty + r22 * tz))
        else:
            Rt = self._R_ft_ctrl.T
            out = np.concatenate([Rt @ np.array((fx, fy, fz)), Rt @ np.array((tx, ty, tz))])
        fc = self.cfg.cutoff_hz
        if fc is not None and dt_s > 0.0:
            if self._have_filt:
                alpha = 1.0 - np.exp(-2.0 * np.pi * fc * dt_s)
                self._filt += alpha * (out - self._filt)
            else:
                self._filt[:] = out
                self._have_filt = True
            out = self._filt.copy()
        self._out[:] = out
        return out
