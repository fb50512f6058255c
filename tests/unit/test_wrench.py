"""Wrench processing: bias, gravity compensation in many orientations, lever-arm transport,
output axes, filter."""

from __future__ import annotations

import numpy as np
import pytest

from pdlor.control.wrench import WrenchProcessor, WrenchProcessorConfig
from pdlor.errors import ConfigError
from pdlor.geometry import rotvec_to_matrix

G = np.array([0.0, 0.0, -9.80665])


def _random_rotations(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rotvec_to_matrix(rng.normal(size=3) * 1.5) for _ in range(n)]


def _payload_reading(R_base_ft: np.ndarray, m: float, com: np.ndarray) -> np.ndarray:
    """What an ideal sensor reads from a hanging payload: the payload's weight (and its moment
    about the sensor origin), expressed in the sensor frame, computed independently."""
    weight_b = m * G
    moment_b = np.cross(R_base_ft @ com, weight_b)
    return np.concatenate([R_base_ft.T @ weight_b, R_base_ft.T @ moment_b])


def test_gravity_compensation_of_known_payload_in_many_orientations() -> None:
    m, com = 1.3, np.array([0.004, -0.002, 0.035])
    bias = np.array([1.5, -2.0, 0.7, 0.03, -0.01, 0.02])
    wp = WrenchProcessor(WrenchProcessorConfig(payload_mass_kg=m, payload_com_ft_m=tuple(com), bias_ft=tuple(bias)))
    for R in _random_rotations(25):
        raw = bias + _payload_reading(R, m, com)
        assert np.abs(raw[:3]).max() > 1.0  # the payload is really there
        out = wp.process(raw, R, 0.002)
        assert np.allclose(out, 0.0, atol=1e-9)
        assert np.allclose(wp.external_ft, 0.0, atol=1e-9)


def test_zero_takes_bias_with_gravity_removed() -> None:
    m, com = 0.8, np.array([0.0, 0.01, 0.03])
    bias = np.array([-3.0, 1.0, 4.0, 0.1, 0.05, -0.02])
    wp = WrenchProcessor(WrenchProcessorConfig(payload_mass_kg=m, payload_com_ft_m=tuple(com)))
    Rs = _random_rotations(6, seed=1)
    wp.zero(bias + _payload_reading(Rs[0], m, com), Rs[0])
    assert np.allclose(wp.bias_ft, bias, atol=1e-12)
    for R in Rs[1:]:  # zeroed in one pose, correct in every other
        assert np.allclose(wp.process(bias + _payload_reading(R, m, com), R, 0.002), 0.0, atol=1e-9)


def test_lever_arm_transport_and_base_axes() -> None:
    r = np.array([0.0, 0.0, 0.0275])  # control point 27.5 mm below the sensor origin
    wp = WrenchProcessor(WrenchProcessorConfig(ctrl_position_ft_m=tuple(r)))
    R = rotvec_to_matrix(np.array([0.3, -1.1, 0.4]))
    # a pure force applied AT the control point: at the sensor it reads f and r x f
    f_ft = np.array([4.0, -7.0, 12.0])
    raw = np.concatenate([f_ft, np.cross(r, f_ft)])
    out = wp.process(raw, R, 0.002)
    assert np.allclose(out[:3], R @ f_ft, atol=1e-12)
    assert np.allclose(out[3:], 0.0, atol=1e-12)  # no moment about the point it acts at
    # a pure couple is the same about every point
    raw = np.array([0, 0, 0, 0.2, -0.1, 0.05])
    out = wp.process(raw, R, 0.002)
    assert np.allclose(out[3:], R @ raw[3:], atol=1e-12) and np.allclose(out[:3], 0.0)


def test_ctrl_axes_output() -> None:
    rv = np.array([0.0, 0.0, np.pi / 2])
    wp = WrenchProcessor(WrenchProcessorConfig(ctrl_rotvec_ft_rad=tuple(rv), output_axes="ctrl"))
    out = wp.process(np.array([1.0, 0, 0, 0, 0, 0]), np.eye(3), 0.002)
    assert np.allclose(out[:3], [0.0, -1.0, 0.0], atol=1e-12)  # ctrl x is ft y


def test_low_pass_filter_step_response() -> None:
    fc, dt = 20.0, 0.002
    wp = WrenchProcessor(WrenchProcessorConfig(cutoff_hz=fc))
    wp.process(np.zeros(6), np.eye(3), dt)
    tau = 1.0 / (2 * np.pi * fc)
    n = int(round(tau / dt))
    for _ in range(n):
        out = wp.process(np.array([10.0, 0, 0, 0, 0, 0]), np.eye(3), dt)
    assert out[0] == pytest.approx(10.0 * (1 - np.exp(-n * dt / tau)), rel=1e-9)


def test_non_finite_reading_holds_last_output_and_bad_config_rejected() -> None:
    wp = WrenchProcessor()
    good = wp.process(np.array([1.0, 2, 3, 0, 0, 0]), np.eye(3), 0.002)
    assert np.array_equal(wp.process(np.array([np.nan, 0, 0, 0, 0, 0]), np.eye(3), 0.002), good)
    assert np.array_equal(wp.process(np.array([0, 0, 0, 0, 0, np.inf]), np.eye(3), 0.002), good)
    R_bad = np.eye(3)
    R_bad[1, 2] = np.nan
    assert np.array_equal(wp.process(np.array([1.0, 2, 3, 0, 0, 0]), R_bad, 0.002), good)
    assert np.array_equal(wp.process(np.array([4.0, 0, 0, 0, 0, 0]), np.eye(3), 0.002), [4.0, 0, 0, 0, 0, 0])
    with pytest.raises(ConfigError):
        WrenchProcessorConfig(payload_mass_kg=-1.0)
    with pytest.raises(ConfigError):
        WrenchProcessorConfig(cutoff_hz=0.0)
