"""Variable admittance: analytic step response, discrete stability, stiff-wall contact, online
stiffness changes, reference moves, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdlor.control.admittance import AdmittanceConfig, AdmittanceController, discretize_msd
from pdlor.errors import ConfigError, LimitViolation
from pdlor.geometry import matrix_to_rotvec, rotvec_to_matrix
from pdlor.sim_hardware.contact_cell import ContactCellConfig

DT = 0.002
PAPER = AdmittanceConfig(damping_min=(0.0,) * 6)  # B = 2 zeta sqrt(K M) exactly


def _T(p=(0.5, -0.2, 0.4), rv=(np.pi, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(np.asarray(rv, float))
    T[:3, 3] = p
    return T


def _analytic_step(t: np.ndarray, F: float, M: float, K: float, zeta: float) -> np.ndarray:
    w = np.sqrt(K / M)
    xs = F / K
    if zeta < 1.0:
        wd = w * np.sqrt(1 - zeta**2)
        return xs * (1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t)))
    if zeta == 1.0:
        return xs * (1 - np.exp(-w * t) * (1 + w * t))
    r1 = -w * (zeta - np.sqrt(zeta**2 - 1))
    r2 = -w * (zeta + np.sqrt(zeta**2 - 1))
    return xs * (1 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2))


def _settling_time(t: np.ndarray, x: np.ndarray, xs: float, band: float = 0.02) -> float:
    out = np.nonzero(np.abs(x - xs) > band * abs(xs))[0]
    return float(t[out[-1] + 1]) if len(out) else 0.0


@pytest.mark.parametrize("axis", range(6))
@pytest.mark.parametrize("zeta", [0.3, 0.7, 1.0, 1.5])
@pytest.mark.parametrize("action", [0.0, 0.4, 1.0])
def test_step_response_matches_analytic_second_order(axis: int, zeta: float, action: float) -> None:
    cfg = dataclasses.replace(PAPER, damping_ratio=zeta, max_offset_m=10.0, max_offset_rad=10.0)
    ctrl = AdmittanceController(cfg)
    ctrl.set_stiffness_action(np.full(6, action))
    T0 = _T()
    ctrl.reset(T0)
    M = cfg.mass_kg_or_kgm2[axis]
    K = float(ctrl.stiffness[axis])
    assert ctrl.damping[axis] == pytest.approx(2 * zeta * np.sqrt(K * M))
    F = 10.0 if axis < 3 else 0.3  # N or N*m
    w = np.zeros(6)
    w[axis] = F
    slow = np.sqrt(K / M) * (zeta - np.sqrt(max(zeta**2 - 1.0, 0.0)))  # slowest decay rate
    n = int(np.ceil(14.0 / slow / DT)) + 10  # long enough to settle
    xs = np.empty(n + 1)
    xs[0] = 0.0
    for k in range(n):
        T = ctrl.update(w, DT)
        xs[k + 1] = ctrl.offset[axis]
        assert np.allclose(np.delete(ctrl.offset, axis), 0.0, atol=1e-15)
    # the commanded pose carries the offset (translation in base axes, rotation left-multiplied)
    if axis < 3:
        assert T[axis, 3] - T0[axis, 3] == pytest.approx(xs[-1], abs=1e-12)
    else:
        assert matrix_to_rotvec(T[:3, :3] @ T0[:3, :3].T)[axis - 3] == pytest.approx(xs[-1], abs=1e-9)
    t = np.arange(n + 1) * DT
    ref = _analytic_step(t, F, M, K, zeta)
    x_ss = F / K
    # ZOH discretisation is exact for a constant force
    assert np.max(np.abs(xs - ref)) < 1e-9 * abs(x_ss) + 1e-15
    assert xs[-1] == pytest.approx(x_ss, rel=1e-3)
    overshoot = max(0.0, np.max(xs) / x_ss - 1.0)
    if zeta < 1.0:
        expected = np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))
        wd = np.sqrt(K / M) * np.sqrt(1 - zeta**2)
        # peak sampled at most dt/2 away from pi/wd
        tol = 0.5 * (wd * DT) ** 2 * (1 + expected) + 1e-9
        assert overshoot == pytest.approx(expected, abs=tol)
    else:
        assert overshoot < 1e-9
    tf = np.linspace(0, t[-1], 20 * n + 1)
    assert _settling_time(t, xs, x_ss) == pytest.approx(_settling_time(tf, _analytic_step(tf, F, M, K, zeta), x_ss),
                                                        abs=DT + 1e-12)


@pytest.mark.parametrize("dt", [0.002, 0.02])
@pytest.mark.parametrize("floor", [True, False])
def test_free_dynamics_stable_over_whole_stiffness_range(dt: float, floor: bool) -> None:
    cfg = AdmittanceConfig() if floor else PAPER
    m = np.asarray(cfg.mass_kg_or_kgm2)
    for a in np.linspace(0.0, 1.0, 21):
        ctrl = AdmittanceController(cfg)
        ctrl.set_stiffness_action(np.full(6, a))
        a00, a01, a10, a11, _, _ = discretize_msd(m, ctrl.stiffness, ctrl.damping, dt)
        for i in range(6):
            rho = max(abs(np.linalg.eigvals(np.array([[a00[i], a01[i]], [a10[i], a11[i]]]))))
            assert rho < 1.0
        # released from an offset, it returns to the reference without growing
        ctrl.reset(_T())
        w = np.array([20.0, -20.0, 20.0, 0.5, -0.5, 0.5])
        for _ in range(50):
            ctrl.update(w, dt)
        x0 = np.abs(ctrl.offset).max()
        for _ in range(int(5.0 / dt)):
            ctrl.update(np.zeros(6), dt)
        assert np.abs(ctrl.offset).max() <= x0
        assert np.all(np.isfinite(ctrl.offset))


def _wall_run(cfg: AdmittanceConfig, axis: int, action: float, k_env: float, depth: float,
              steps: int = 1500, lag_s: float = 0.0) -> tuple[np.ndarray, float]:
    """Closed loop with a unilateral spring wall on one axis. The wall's force is computed from
    the commanded pose and fed back at the next tick (one-period delay); ``lag_s`` > 0: from
    where an arm that lags its command by that much is (the command interpolated back)."""
    ctrl = AdmittanceController(cfg)
    ctrl.set_stiffness_action(np.full(6, action))
    T0 = _T()
    ctrl.reset(T0)
    # reference `depth` beyond a wall that sits 2 mm (or 0.02 rad) ahead of the start
    gap = 0.002 if axis < 3 else 0.02
    ref = T0.copy()
    if axis < 3:
        ref[axis, 3] += gap + depth
    else:
        rv = np.zeros(3)
        rv[axis - 3] = gap + depth
        ref[:3, :3] = rotvec_to_matrix(rv) @ T0[:3, :3]
    ctrl.set_reference(ref)
    forces = np.empty(steps)
    w = np.zeros(6)
    s_prev = 0.0
    for k in range(steps):
        T = ctrl.command()
        if axis < 3:
            s = T[axis, 3] - T0[axis, 3]
        else:
            s = matrix_to_rotvec(T[:3, :3] @ T0[:3, :3].T)[axis - 3]
        s, s_prev = s - lag_s / DT * (s - s_prev), s
        pen = s - gap
        f = -k_env * pen if pen > 0.0 else 0.0
        forces[k] = f
        w[axis] = f
        ctrl.update(w, DT)
    K = float(ctrl.stiffness[axis])
    f_eq = -K * k_env / (K + k_env) * depth
    return forces, f_eq


# The contact cell's flange drive: the stiffest environment in pdlor's simulator (it is in series
# with the contact), and the lag of the daemon's command path (IK, ruckig, the simulated UR's
# servo and joint motors) behind its command at that contact's 50-60 Hz:
# `bench/bench_servo_response.py --smoother 10` measures 0.84-0.99 ms, of which ruckig's stream
# follower 0.41-0.63 ms (0.4 ms was the servo and motors alone, and the floor sized on it, 300
# N*s/m, does not settle behind 0.9 ms).
CELL = ContactCellConfig()
CELL_K_N_M, CELL_K_NM_RAD = CELL.drive_stiffness_n_m[2], CELL.drive_rot_stiffness_nm_rad
ARM_LAG_S = 0.0009


@pytest.mark.parametrize("axis,k_env,depth,lag_s", [
    (0, 1e5, 0.005, 0.0), (2, 1e5, 0.005, 0.0), (4, 1e3, 0.05, 0.0),
    (2, CELL_K_N_M, 0.005, 0.0), (4, CELL_K_NM_RAD, 0.05, 0.0),
    (0, CELL_K_N_M, 0.005, ARM_LAG_S), (2, CELL_K_N_M, 0.005, ARM_LAG_S), (4, CELL_K_NM_RAD, 0.05, ARM_LAG_S)])
def test_stiff_wall_contact_is_stable_over_whole_stiffness_range(axis: int, k_env: float, depth: float,
                                                                 lag_s: float) -> None:
    cfg = AdmittanceConfig()  # default damping floor
    for a in np.linspace(0.0, 1.0, 8):
        forces, f_eq = _wall_run(cfg, axis, a, k_env, depth, lag_s=lag_s)
        contact = np.nonzero(forces != 0.0)[0]
        assert len(contact) > 0, "never touched the wall"
        # impacts: none after the first one is harder than the first
        off = np.nonzero(forces[contact[0]:] == 0.0)[0]
        first_end = contact[0] + (off[0] if len(off) else len(forces) - contact[0])
        first_peak = np.abs(forces[contact[0]:first_end]).max()
        assert np.abs(forces[first_end:]).max(initial=0.0) <= first_peak + 1e-9
        # once in permanent contact, the envelope of the deviation from equilibrium (its
        # maximum over consecutive 40 ms windows) never grows
        last_off = np.nonzero(forces == 0.0)[0][-1]
        dev = np.abs(forces[last_off + 1:] - f_eq)
        n = len(dev) // 20 * 20
        assert n >= 200, "did not stay in contact"
        env = dev[:n].reshape(-1, 20).max(axis=1)
        assert np.all(np.diff(env) <= 1e-6 * abs(f_eq) + 1e-9), (a, env[:10])
        assert np.all(np.abs(forces) < 5 * abs(f_eq) + 1.0)  # bounded
        assert forces[-1] == pytest.approx(f_eq, rel=0.01)  # settles on the wall


def test_stiff_wall_without_damping_floor_goes_unstable() -> None:
    """The negative control: the paper's damping alone (28 N*s/m at K=100 N/m, M=2 kg) is
    below k_env*dt/2 = 100 N*s/m, so the same loop does not settle."""
    forces, f_eq = _wall_run(PAPER, 0, 0.0, 1e5, 0.005)
    contact = np.nonzero(forces != 0.0)[0]
    tail = np.abs(forces[-200:] - f_eq)
    assert tail.max() > 0.5 * abs(f_eq)
    assert len(contact) > 0


@pytest.mark.parametrize("lag_s", [0.0, ARM_LAG_S])
def test_the_former_floor_goes_unstable_against_the_contact_cell(lag_s: float) -> None:
    """The floor before (150 N*s/m) is below k_env*dt/2 = 200 N*s/m for the cell's 2e5 N/m:
    through the daemon's arm that loop fell into a 60 Hz limit cycle on the tool face."""
    old = dataclasses.replace(AdmittanceConfig(), damping_min=(150.0, 150.0, 150.0, 1.5, 1.5, 1.5))
    forces, f_eq = _wall_run(old, 2, 0.5, CELL_K_N_M, 0.005, lag_s=lag_s)
    assert np.abs(forces[-200:] - f_eq).max() > 0.5 * abs(f_eq)


@pytest.mark.parametrize("axis,k_env,depth", [(2, CELL_K_N_M, 0.005), (4, CELL_K_NM_RAD, 0.05)])
def test_the_floor_sized_on_the_servo_alone_does_not_settle_behind_the_whole_path(axis: int, k_env: float,
                                                                                   depth: float) -> None:
    """300 N*s/m and 3 N*m*s/rad covered the 0.4 ms of the simulated UR's servo and motors
    alone; behind the whole path's 0.9 ms (ruckig's stream follower included) the wall contact
    does not settle, while the default floor does (the parametrized stable-wall test above)."""
    before = dataclasses.replace(AdmittanceConfig(), damping_min=(300.0, 300.0, 300.0, 3.0, 3.0, 3.0))
    forces, f_eq = _wall_run(before, axis, 0.5, k_env, depth, lag_s=ARM_LAG_S)
    assert np.abs(forces[-200:] - f_eq).max() > 0.5 * abs(f_eq)
    forces, f_eq = _wall_run(AdmittanceConfig(), axis, 0.5, k_env, depth, lag_s=ARM_LAG_S)
    assert np.abs(forces[-200:] - f_eq).max() < 0.01 * abs(f_eq)


def test_lag_costs_k_env_tau_of_damping() -> None:
    """Just above k_env*dt/2 the loop settles with a perfect arm but not behind the daemon's
    0.9 ms lag; above k_env*(dt/2 + tau) it settles behind it too."""
    def settles(b: float, lag_s: float) -> bool:
        cfg = dataclasses.replace(AdmittanceConfig(), damping_min=(b,) * 3 + (3.0,) * 3)
        forces, f_eq = _wall_run(cfg, 2, 0.0, CELL_K_N_M, 0.005, lag_s=lag_s)
        return bool(np.abs(forces[-200:] - f_eq).max() < 0.01 * abs(f_eq))

    k = CELL_K_N_M
    assert settles(1.1 * k * DT / 2, 0.0) and not settles(1.1 * k * DT / 2, ARM_LAG_S)
    assert settles(1.1 * k * (DT / 2 + ARM_LAG_S), ARM_LAG_S)


def test_a_peg_stuck_on_the_cells_drive_settles_behind_the_arms_lag_at_the_default_floor() -> None:
    """Laterally a stuck peg (friction holds it) leaves the cell's drive as the environment, on
    both sides: its spring and its damper. In this linear model, behind the daemon's 0.9 ms lag,
    the default floor settles; the ripple the daemon shows laterally (README, Backends) is
    therefore not this loop's margin alone. Without the drive's damper, 200 N*s/m does not."""
    def tail(b: float, c_env: float) -> float:
        cfg = dataclasses.replace(AdmittanceConfig(), damping_min=(b,) * 3 + (3.0,) * 3)
        ctrl = AdmittanceController(cfg)
        ctrl.set_stiffness_action(np.full(6, 0.5))
        T0 = _T()
        ctrl.reset(T0)
        ref = T0.copy()
        ref[0, 3] += 0.001  # pulled 1 mm sideways against the stuck peg
        ctrl.set_reference(ref)
        w = np.zeros(6)
        s_prev = p_prev = 0.0
        forces = []
        for _ in range(1500):
            s = ctrl.command()[0, 3] - T0[0, 3]
            s, s_prev = s - ARM_LAG_S / DT * (s - s_prev), s  # where the lagging arm is
            f = -CELL_K_N_M * s - CELL.drive_damping_n_s_m[0] * c_env * (s - p_prev) / DT
            p_prev = s
            forces.append(f)
            w[0] = f
            ctrl.update(w, DT)
        return float(np.abs(np.asarray(forces[-200:]) - forces[-1]).max())

    assert tail(AdmittanceConfig().damping_min[0], 1.0) < 1e-6
    assert tail(200.0, 0.0) > 1.0


def test_damping_floor_threshold_is_k_env_dt_over_2() -> None:
    m, k, k_env = np.array([2.0]), np.array([100.0]), 1e5
    for b, stable in ((0.9 * k_env * DT / 2, False), (1.1 * k_env * DT / 2, True)):
        a00, a01, a10, a11, b0, b1 = discretize_msd(m, k, np.array([b]), DT)
        A = np.array([[a00[0] - b0[0] * k_env, a01[0]], [a10[0] - b1[0] * k_env, a11[0]]])
        assert (max(abs(np.linalg.eigvals(A))) < 1.0) == stable


def test_stiffness_change_online_keeps_command_continuous() -> None:
    cfg = dataclasses.replace(AdmittanceConfig(), damping_ratio=0.7)
    ctrl = AdmittanceController(cfg)
    ctrl.reset(_T())
    rng = np.random.default_rng(3)
    m = np.asarray(cfg.mass_kg_or_kgm2)
    w = np.array([15.0, -8.0, 20.0, 0.3, -0.2, 0.1])
    T_prev = ctrl.command()
    for k in range(2000):
        if k % 37 == 0:
            before = ctrl.command()
            ctrl.set_stiffness_action(rng.uniform(0, 1, 6))
            assert np.array_equal(ctrl.command(), before)  # changing K moves nothing by itself
        x, v = ctrl.offset, ctrl.velocity
        acc = (np.abs(w) + ctrl.stiffness * np.abs(x) + ctrl.damping * np.abs(v)) / m
        bound = np.abs(v) * DT + 0.5 * acc * DT**2 + 1e-12
        T = ctrl.update(w, DT)
        assert np.all(np.abs(ctrl.offset - x) <= bound)
        assert np.linalg.norm(T[:3, 3] - T_prev[:3, 3]) <= np.linalg.norm(bound[:3]) + 1e-12
        T_prev = T


@pytest.mark.parametrize("axes", ["base", "ctrl"])
def test_set_reference_does_not_move_the_command(axes: str) -> None:
    ctrl = AdmittanceController(dataclasses.replace(AdmittanceConfig(), offset_axes=axes))
    ctrl.reset(_T())
    w = np.array([5.0, 3.0, -4.0, 0.1, 0.2, -0.1])
    for _ in range(100):
        ctrl.update(w, DT)
    before = ctrl.command()
    new_ref = _T(p=(0.51, -0.19, 0.41), rv=(np.pi - 0.05, 0.02, 0.01))
    ctrl.set_reference(new_ref)
    assert np.allclose(ctrl.command(), before, atol=1e-12)
    assert np.allclose(ctrl.reference, new_ref)
    # and it now relaxes toward the new reference
    for _ in range(3000):
        ctrl.update(np.zeros(6), DT)
    assert np.allclose(ctrl.command(), new_ref, atol=1e-6)


def test_ctrl_axes_offset_is_in_tool_axes() -> None:
    ctrl = AdmittanceController(dataclasses.replace(AdmittanceConfig(), offset_axes="ctrl"))
    T0 = _T()  # tool z points down (rotated pi about x)
    ctrl.reset(T0)
    for _ in range(3000):
        T = ctrl.update(np.array([0, 0, 10.0, 0, 0, 0]), DT)
    dz = 10.0 / ctrl.stiffness[2]
    assert np.allclose(T[:3, 3] - T0[:3, 3], T0[:3, 2] * dz, atol=1e-7)


@pytest.mark.parametrize("bad", [[np.nan] * 6, [0.5] * 5 + [np.inf], [0.5] * 5, [0.5] * 7,
                                 [0.5] * 5 + [-0.01], [0.5] * 5 + [1.01], "abc"])
def test_bad_stiffness_action_is_rejected_and_not_applied(bad) -> None:
    ctrl = AdmittanceController()
    ctrl.set_stiffness_action(np.full(6, 0.25))
    k, b = ctrl.stiffness, ctrl.damping
    with pytest.raises(LimitViolation):
        ctrl.set_stiffness_action(bad)
    assert np.array_equal(ctrl.stiffness, k) and np.array_equal(ctrl.damping, b)


def test_action_maps_linearly_to_configured_range() -> None:
    cfg = AdmittanceConfig()
    ctrl = AdmittanceController(cfg)
    for a in (0.0, 0.3, 1.0):
        ctrl.set_stiffness_action(np.full(6, a))
        assert np.allclose(ctrl.stiffness, np.asarray(cfg.k_min) + a * (np.asarray(cfg.k_max) - np.asarray(cfg.k_min)))
    assert np.all(ctrl.damping >= np.asarray(cfg.damping_min))


def test_offset_is_clamped_and_bad_wrench_holds() -> None:
    cfg = dataclasses.replace(AdmittanceConfig(), max_offset_m=0.01, max_offset_rad=0.05)
    ctrl = AdmittanceController(cfg)
    ctrl.set_stiffness_action(np.zeros(6))
    ctrl.reset(_T())
    for _ in range(2000):
        ctrl.update(np.array([90.0, 0, 0, 0, 0, 0.9]), DT)
    assert ctrl.offset[0] == pytest.approx(0.01) and ctrl.offset[5] == pytest.approx(0.05)
    held = ctrl.command()
    assert np.array_equal(ctrl.update(np.array([np.nan, 0, 0, 0, 0, 0]), DT), held)
    assert np.array_equal(ctrl.update(np.zeros(5), DT), held)
    assert np.array_equal(ctrl.update(np.zeros(6), 0.0), held)


def test_bad_config_and_reference_rejected() -> None:
    with pytest.raises(ConfigError):
        AdmittanceConfig(k_min=(0.0,) * 6)
    with pytest.raises(ConfigError):
        AdmittanceConfig(k_max=(50.0,) * 6)
    with pytest.raises(ConfigError):
        AdmittanceConfig(damping_ratio=0.0)
    ctrl = AdmittanceController()
    with pytest.raises(LimitViolation):
        ctrl.reset(np.full((4, 4), np.nan))
    with pytest.raises(LimitViolation):
        ctrl.reset(np.diag([2.0, 1.0, 1.0, 1.0]))
