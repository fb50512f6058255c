"""Packaging, lifecycle, fakes, geometry and config loading."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from pdlor.config import from_mapping, load_toml
from pdlor.drivers.base import Lifecycle
from pdlor.drivers.fake import FakeArm, FakeCamera, FakeForceTorque
from pdlor.errors import ConfigError, LifecycleError, LimitViolation, NotConnectedError
from pdlor.geometry import Pose, matrix_to_rotvec, quat_to_rotvec, rotvec_to_matrix, rotvec_to_quat

# ----------------------------------------------------------------------------- packaging


@pytest.mark.parametrize("sub", ["drivers", "kinematics", "control", "learning", "sim_hardware"])
def test_every_folder_is_a_pdlor_subpackage(sub):
    mod = importlib.import_module(f"pdlor.{sub}")
    assert Path(mod.__file__).parent.name == sub


def test_bare_top_level_folders_are_not_importable():
    # 'control' must never resolve to our folder (it would shadow python-control).
    for name in ("control", "drivers", "core", "sim_hardware"):
        spec = importlib.util.find_spec(name)
        assert spec is None or "pdlor" not in str(spec.origin or ""), name


def test_typed_marker_ships():
    import pdlor

    assert (Path(pdlor.__file__).parent / "py.typed").exists()


# ----------------------------------------------------------------------------- lifecycle and fakes


def test_commands_refused_unless_active():
    arm = FakeArm()
    with pytest.raises(LifecycleError, match="cannot read while unconfigured"):
        arm.read()
    arm.configure()
    assert arm.lifecycle is Lifecycle.INACTIVE
    arm.read()
    with pytest.raises(LifecycleError, match="servo_joint"):
        arm.servo_joint(np.zeros(6))
    arm.activate()
    arm.servo_joint(np.zeros(6))
    assert np.allclose(arm.read().q_rad, 0.0)
    arm.deactivate()
    with pytest.raises(LifecycleError):
        arm.move_joint(np.ones(6))
    arm.shutdown()
    arm.shutdown()  # idempotent
    assert arm.lifecycle is Lifecycle.FINALIZED
    with pytest.raises(LifecycleError):
        arm.activate()


@pytest.mark.parametrize("bad", [[np.nan] * 6, [0.0] * 5, [np.inf, 0, 0, 0, 0, 0], "abc"])
def test_bad_commands_are_rejected_and_never_applied(bad):
    with FakeArm() as arm:
        arm.activate()
        q_before = arm.read().q_rad
        with pytest.raises(LimitViolation):
            arm.servo_joint(bad)
        assert np.array_equal(arm.read().q_rad, q_before)
        assert arm.commands == []


def test_fake_speed_command_integrates_on_the_injected_clock():
    from pdlor.clock import SteppedClock

    clock = SteppedClock()
    with FakeArm(clock=clock, q0_rad=np.zeros(6)) as arm:
        arm.activate()
        arm.speed_joint(np.array([0.1, 0, 0, 0, 0, -0.2]))
        clock.advance(0.5)
        assert np.allclose(arm.read().q_rad, [0.05, 0, 0, 0, 0, -0.1])
        arm.stop()
        clock.advance(1.0)
        assert np.allclose(arm.read().q_rad, [0.05, 0, 0, 0, 0, -0.1])


def test_fake_arm_pose_uses_kinematics(ur10):
    with FakeArm(fk=ur10.fk, ik=ur10.ik) as arm:
        arm.activate()
        target = Pose.from_matrix(ur10.fk(np.array([0.2, -1.2, 1.4, -1.8, -1.57, 0.1])))
        arm.move_pose(target)
        st = arm.read()
        assert st.tcp_pose_b.frame == "base" and st.tcp_pose_b.child == "tool0"
        assert np.allclose(st.tcp_pose_b.position_m, target.position_m, atol=1e-6)


def test_disconnected_fakes_raise_not_connected():
    for dev in (FakeArm(), FakeForceTorque(), FakeCamera()):
        dev.activate()
        dev.read()
        dev.disconnect()
        with pytest.raises(NotConnectedError):
            dev.read()
        with pytest.raises(ConnectionError):  # also a builtin ConnectionError
            dev.read()
        dev.shutdown()


def test_fake_ft_zero_removes_bias():
    ft = FakeForceTorque()
    ft.activate()
    ft.wrench = np.array([1.0, 2.0, -9.8, 0.1, 0.0, 0.0])
    assert np.allclose(ft.read().as_array(), ft.wrench)
    ft.zero()
    ft.wrench = ft.wrench + np.array([0, 0, -5.0, 0, 0, 0])
    w = ft.read()
    assert w.frame == "ft_sensor"
    assert np.allclose(w.force_n, [0, 0, -5.0]) and np.allclose(w.torque_nm, 0)


def test_read_array_is_read_as_an_array_and_is_refused_as_read_is():
    """ForceTorqueSensor.read_array (what the control loop reads): the reading as
    [fx fy fz tx ty tz], a fresh array each time, under the same lifecycle and connection
    rules as read()."""
    ft = FakeForceTorque()
    with pytest.raises(LifecycleError):
        ft.read_array()
    ft.activate()
    ft.wrench = np.array([1.0, 2.0, -9.8, 0.1, 0.0, -0.2])
    a = ft.read_array()
    assert np.array_equal(a, ft.read().as_array()) and np.array_equal(a, ft.wrench)
    a[:] = 0.0
    assert np.array_equal(ft.read_array(), ft.wrench)
    ft.disconnect()
    with pytest.raises(NotConnectedError):
        ft.read_array()


# ----------------------------------------------------------------------------- geometry


def test_rotvec_quat_matrix_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(200):
        axis = rng.normal(size=3)
        rv = axis / np.linalg.norm(axis) * rng.uniform(0, np.pi - 1e-3)
        assert np.allclose(quat_to_rotvec(rotvec_to_quat(rv)), rv, atol=1e-9)
        assert np.allclose(matrix_to_rotvec(rotvec_to_matrix(rv)), rv, atol=1e-9)


def test_pose_composition_checks_frames():
    T_b_t = Pose.from_rotvec([0.1, 0.2, 0.3], [0, 0, np.pi / 2], "base", "tool0")
    T_t_p = Pose.from_rotvec([0.0, 0.0, 0.05], [0, 0, 0], "tool0", "peg0")
    T_b_p = T_b_t @ T_t_p
    assert (T_b_p.frame, T_b_p.child) == ("base", "peg0")
    assert np.allclose(T_b_p.position_m, [0.1, 0.2, 0.35])
    with pytest.raises(ValueError, match="cannot compose"):
        T_t_p @ T_b_t
    assert np.allclose((T_b_t @ T_b_t.inverse()).matrix(), np.eye(4), atol=1e-12)


def test_pose_rejects_nan():
    with pytest.raises(LimitViolation):
        Pose(np.array([0, np.nan, 0]), np.array([0, 0, 0, 1.0]))
    with pytest.raises(LimitViolation):
        Pose(np.zeros(3), np.zeros(4))


def test_trusted_constructors_build_what_the_dataclass_constructors_build():
    """ArmState.trusted, Pose.trusted and the pipeline's output skip the frozen dataclasses'
    per-field setattr on the 500 Hz path: the objects are equal to the constructors', carry
    exactly the dataclass fields, and stay frozen."""
    from pdlor.control.pipeline import ControlPipeline, PipelineConfig, PipelineOutput
    from pdlor.drivers.base import ArmState, RobotMode, SafetyMode
    from pdlor.kinematics import UR10Kinematics

    pose = Pose.trusted(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.6, 0.8]), "base", "tool0")
    assert repr(pose) == repr(Pose(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.6, 0.8]), "base", "tool0"))
    q = np.linspace(-0.5, 0.5, 6)
    args = (1.25, q, q * 0.1, pose, RobotMode.RUNNING, SafetyMode.PROTECTIVE_STOP, q + 0.01)
    for cls, obj, ref in ((Pose, pose, None), (ArmState, ArmState.trusted(*args), ArmState(*args))):
        assert set(vars(obj)) == {f.name for f in dataclasses.fields(cls)}
        if ref is not None:
            assert repr(obj) == repr(ref)  # numpy fields: the dataclass's == is ambiguous
        with pytest.raises(dataclasses.FrozenInstanceError):
            obj.frame = "x"  # type: ignore[misc]
    kin = UR10Kinematics()
    pipe = ControlPipeline(PipelineConfig(), kin)
    q0 = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    st = ArmState(0.0, q0, np.zeros(6), Pose.from_matrix(kin.fk(q0)), target_q_rad=q0)
    out = pipe.tick(st, np.zeros(6), 0.0)
    assert type(out) is PipelineOutput
    assert set(vars(out)) == {f.name for f in dataclasses.fields(PipelineOutput)}
    again = dataclasses.replace(out)  # through the constructor
    assert repr(again) == repr(out)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.status = "x"  # type: ignore[misc]


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class _Inner:
    gain: float = 1.0
    """a gain"""


@dataclasses.dataclass(frozen=True)
class _Outer:
    rate_hz: float
    name: str = "x"
    limits_n: tuple[float, float] = (0.0, 100.0)
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def test_config_loads_nested_and_converts_types():
    cfg = from_mapping(_Outer, {"rate_hz": 500, "limits_n": [1, 2], "inner": {"gain": 3}})
    assert cfg == _Outer(500.0, "x", (1.0, 2.0), _Inner(3.0))


@pytest.mark.parametrize(
    "data, match",
    [
        ({"rate_hz": 500, "rate_hzz": 1}, r"unknown key\(s\) \['rate_hzz'\]"),
        ({"rate_hz": "fast"}, "rate_hz: expected a number"),
        ({"rate_hz": 1, "inner": {"gian": 2}}, r"inner: unknown key"),
        ({"rate_hz": 1, "limits_n": [1]}, "expected 2 values"),
        ({}, "rate_hz"),
    ],
)
def test_config_errors_name_the_offending_key(data, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(_Outer, data)


def test_load_toml_section(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nrate_hz = 250\n[loop.inner]\ngain = 0.5\n")
    assert load_toml(_Outer, f, "loop") == _Outer(250.0, inner=_Inner(0.5))
    with pytest.raises(ConfigError, match="cannot read config"):
        load_toml(_Outer, tmp_path / "missing.toml")
