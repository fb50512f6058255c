"""PD force baseline: regulates the insertion-axis force against a stiff wall, complies
laterally, holds on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from pdlor.control.pd_force import PdForceConfig, PdForceController
from pdlor.errors import ConfigError
from pdlor.geometry import rotvec_to_matrix

DT = 0.002


def _T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.array([np.pi, 0.0, 0.0]))  # tool z points down (-z base)
    T[:3, 3] = (0.6, -0.1, 0.3)
    return T


@pytest.mark.parametrize("k_env", [1e4, 1e5])
def test_pushes_to_set_point_against_stiff_wall(k_env: float) -> None:
    ctrl = PdForceController(PdForceConfig(force_setpoint_n=-20.0))
    T0 = _T()
    ctrl.reset(T0)
    wall_gap = 0.003  # wall 3 mm ahead along tool z
    forces = []
    for _ in range(3000):
        T = ctrl.command()
        depth = float((T[:3, 3] - T0[:3, 3]) @ T0[:3, 2])  # along tool z
        pen = depth - wall_gap
        f_along = -k_env * pen if pen > 0 else 0.0  # the wall pushes back along -tool z
        f_b = f_along * T0[:3, 2]
        forces.append(f_along)
        ctrl.update(np.concatenate([f_b, np.zeros(3)]), DT)
    forces = np.array(forces)
    assert forces[-1] == pytest.approx(-20.0, abs=0.05)
    assert np.min(forces) > -40.0  # no big overshoot on impact
    # approached at no more than max_speed
    assert ctrl.offset[2] == pytest.approx(wall_gap + 20.0 / k_env, abs=1e-4)


def test_lateral_axes_comply_like_admittance() -> None:
    ctrl = PdForceController(PdForceConfig(wrench_axes="ctrl"))
    ctrl.reset(_T())
    for _ in range(4000):
        ctrl.update(np.array([10.0, 0.0, -20.0, 0.0, 0.0, 0.0]), DT)  # at the set point on z
    assert ctrl.offset[0] == pytest.approx(10.0 / ctrl.stiffness[0], rel=1e-3)
    assert abs(ctrl.offset[2]) < 1e-9


def test_speed_limited_in_free_space_and_bad_input_holds() -> None:
    cfg = PdForceConfig()
    ctrl = PdForceController(cfg)
    ctrl.reset(_T())
    for _ in range(500):
        ctrl.update(np.zeros(6), DT)
    assert ctrl.offset[2] == pytest.approx(cfg.max_speed_m_s * 500 * DT, rel=1e-6)
    held = ctrl.command()
    assert np.array_equal(ctrl.update(np.full(6, np.nan), DT), held)
    with pytest.raises(ConfigError):
        PdForceConfig(kp_m_s_per_n=0.0)
