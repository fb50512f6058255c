"""PD force control baseline: a force set point along the insertion axis, compliance elsewhere.

Along the insertion axis ``n`` (an axis of the controlled frame, tool z by default) the
commanded offset moves at::

    v_n = clip(kp * e + kd * de/dt, -max_speed, max_speed),    e = F_n - F_set

where ``F_n`` is the external force along ``n`` (N) and ``F_set`` the set point. With the sign
convention of :mod:`pdlor.control.wrench` (the force the environment exerts on the tool), a
peg pushed against a surface along +n feels ``F_n < 0``; ``F_set = -20 N`` therefore means
"push with 20 N": free space (``e = +20``) advances along +n, contact over 20 N backs off.
This is a velocity-level (integrating) force loop, the usual form for position-controlled
arms; it is stable against a contact stiffness ``k_env`` while ``kp * k_env * dt < 2``
(kp = 0.002 m/(s*N), k_env = 1e5 N/m, dt = 2 ms gives 0.4).

The other five axes (both lateral translations and the three rotations) use the variable
admittance of :class:`~pdlor.control.admittance.AdmittanceController` in the controlled
frame's axes, so the peg complies sideways. The interface is the admittance controller's
(``reset``, ``set_reference``, ``set_stiffness_action``, ``update``, ``offset``), so the pipeline
can swap them; the stiffness of the insertion axis is unused.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pdlor.config import check_finite_fields
from pdlor.control._fast import all_finite
from pdlor.control.admittance import AdmittanceConfig, AdmittanceController
from pdlor.errors import ConfigError

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class PdForceConfig:
    """PD force baseline parameters."""

    lateral: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    """Admittance of the five compliant axes (offset_axes is forced to 'ctrl')."""
    insertion_axis: Literal["x", "y", "z"] = "z"
    """Axis of the controlled frame along which the force is regulated."""
    force_setpoint_n: float = -20.0
    """Desired external force along the insertion axis (N); negative = pushing (see module)."""
    kp_m_s_per_n: float = 0.002
    """Proportional gain: commanded speed per newton of force error, m/(s*N)."""
    kd_m_per_n: float = 0.0
    """Derivative gain on the force error rate, m/N (the F/T signal is noisy; 0 by default)."""
    max_speed_m_s: float = 0.02
    """Limit of the insertion-axis speed (m/s)."""
    wrench_axes: Literal["base", "ctrl"] = "base"
    """Axes of the wrench passed to update(): 'base' (rotated into the controlled frame with
    the commanded orientation) or 'ctrl'."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if self.insertion_axis not in _AXES:
            raise ConfigError(f"insertion_axis must be x, y or z, got {self.insertion_axis!r}")
        for name in ("kp_m_s_per_n", "max_speed_m_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"{name} must be > 0, got {v}")
        if not (np.isfinite(self.kd_m_per_n) and self.kd_m_per_n >= 0.0):
            raise ConfigError(f"kd_m_per_n must be >= 0, got {self.kd_m_per_n}")
        if not np.isfinite(self.force_setpoint_n):
            raise ConfigError("force_setpoint_n must be finite")
        if self.wrench_axes not in ("base", "ctrl"):
            raise ConfigError(f"wrench_axes must be 'base' or 'ctrl', got {self.wrench_axes!r}")


class PdForceController:
    """PD force along the insertion axis + admittance on the other axes (module docstring)."""

    def __init__(self, cfg: PdForceConfig | None = None) -> None:
        self.cfg = cfg or PdForceConfig()
        self._adm = AdmittanceController(dataclasses.replace(self.cfg.lateral, offset_axes="ctrl"))
        self._ax = _AXES[self.cfg.insertion_axis]
        self._e_prev: float | None = None
        self._w = np.zeros(6)
        self.force_setpoint_n = float(self.cfg.force_setpoint_n)

    # same surface as AdmittanceController
    def reset(self, T_base_ref: np.ndarray) -> None:
        self._adm.reset(T_base_ref)
        self._e_prev = None

    def set_reference(self, T_base_ref: np.ndarray) -> None:
        self._adm.set_reference(T_base_ref)

    def set_stiffness_action(self, a: np.ndarray) -> None:
        """Lateral stiffness from a 6-D action in [0, 1]; the insertion axis entry is unused."""
        self._adm.set_stiffness_action(a)

    def set_force_setpoint(self, force_n: float) -> None:
        f = float(force_n)
        if not np.isfinite(f):
            raise ConfigError("force set point must be finite")
        self.force_setpoint_n = f

    @property
    def stiffness(self) -> np.ndarray:
        return self._adm.stiffness

    @property
    def damping(self) -> np.ndarray:
        return self._adm.damping

    @property
    def offset(self) -> np.ndarray:
        """Offset from the reference in the controlled frame's axes (m, rad)."""
        return self._adm.offset

    @property
    def reference(self) -> np.ndarray:
        return self._adm.reference

    def command(self) -> np.ndarray:
        return self._adm.command()

    def update(self, wrench_ctrl: np.ndarray, dt_s: float) -> np.ndarray:
        """One period; returns the commanded pose T_base_ctrl (4x4). Bad input holds."""
        w = np.asarray(wrench_ctrl, dtype=np.float64)
        if w.shape != (6,) or not (dt_s > 0.0) or not all_finite(w):
            return self._adm.command()
        if self.cfg.wrench_axes == "base":
            Rt = self._adm.command()[:3, :3].T
            self._w[:3] = Rt @ w[:3]
            self._w[3:] = Rt @ w[3:]
        else:
            self._w[:] = w
        ax = self._ax
        e = float(self._w[ax]) - self.force_setpoint_n
        de = 0.0 if self._e_prev is None else (e - self._e_prev) / dt_s
        self._e_prev = e
        c = self.cfg
        v = min(max(c.kp_m_s_per_n * e + c.kd_m_per_n * de, -c.max_speed_m_s), c.max_speed_m_s)
        z = float(self._adm.offset[ax]) + v * dt_s
        self._w[ax] = 0.0
        self._adm.update(self._w, dt_s)
        self._adm.set_axis_state(ax, z, v)
        return self._adm.command()
