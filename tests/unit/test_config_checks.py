"""Settings that used to pass and break later (found by fuzzing the configs and CLIs,
2026-12-15): each is now a ConfigError (or an argparse error) naming the setting, before
anything starts."""

from __future__ import annotations

import math

import pytest

from pdlor.errors import ConfigError

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize("kw", [
    {"q_min_rad": (-INF,) * 6}, {"q_max_rad": (NAN,) * 6}, {"dq_max_rad_s": (INF,) * 6},
    {"workspace_min_b_m": (-INF, -1.0, -1.0)}, {"workspace_max_b_m": (1.0, NAN, 1.0)},
    {"stiffness_max": (NAN,) * 6}, {"stiffness_max": (-1.0,) * 6}, {"workspace_frames": ()},
])
def test_safety_limits_that_would_switch_a_check_off_are_refused(kw):
    """inf limits made the joint, speed and workspace checks pass anything; a NaN stiffness cap
    accepted 1e12; an empty frame list dropped the workspace check."""
    from pdlor.control.safety import SafetyConfig

    with pytest.raises(ConfigError, match=next(iter(kw))):
        SafetyConfig(**kw)


def test_an_unknown_workspace_frame_is_refused_when_the_pipeline_is_built(ur10):
    """It used to pass, and the daemon died on its first tick after printing 'ready'."""
    from pdlor.control.pipeline import ControlPipeline, PipelineConfig
    from pdlor.control.safety import SafetyConfig

    with pytest.raises(ConfigError, match="workspace_frames.*nosuchframe"):
        ControlPipeline(PipelineConfig(safety=SafetyConfig(workspace_frames=("nosuchframe",))), ur10)


def test_the_toml_loader_refuses_nan_bad_files_and_missing_tables(tmp_path):
    from pdlor.config import load_toml
    from pdlor.control.pipeline import PipelineConfig
    from pdlor.daemon import load_config

    f = tmp_path / "c.toml"
    f.write_text("[control.safety]\nforce_limit_n = nan\n")
    with pytest.raises(ConfigError, match="force_limit_n: nan"):
        load_toml(PipelineConfig, f, "control")
    with pytest.raises(ConfigError, match=r"no \[contrl\] table"):
        load_toml(PipelineConfig, f, "contrl")  # a typo used to load the defaults in silence
    (tmp_path / "x.toml").write_text("[other]\n")
    assert load_toml(PipelineConfig, tmp_path / "x.toml", "control", required=False) == PipelineConfig()
    f.write_bytes(b"\xff\xfe[daemon]\n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(f)
    f.write_text("daemon = 5\n")
    with pytest.raises(ConfigError, match="expected a table"):
        load_config(f)


@pytest.mark.parametrize("kw, key", [
    ({"rate_hz": 0.0}, "rate_hz"), ({"rate_hz": NAN}, "rate_hz"), ({"safety_status_rate_hz": INF}, "safety_status"),
    ({"camera_rate_hz": INF}, "camera_rate_hz"), ({"stats_window": 0}, "stats_window"),
    ({"listen": ("tcp/",)}, "listen"), ({"listen": ("tcp/127.0.0.1:99999",)}, "listen"),
    ({"connect": ("udp/x",)}, "connect"), ({"robot_id": "ur10\n"}, "robot_id"),
])
def test_daemon_settings_are_checked(kw, key):
    from pdlor.daemon import DaemonConfig

    with pytest.raises(ConfigError, match=key):
        DaemonConfig(**kw)


def test_hil_timeouts_must_be_finite():
    from pdlor.hardware import HilConfig

    with pytest.raises(ConfigError, match="connect_timeout_s"):
        HilConfig(connect_timeout_s=INF)  # the daemon waited for ever, deaf to SIGTERM


def test_client_timeouts_and_arguments_are_checked(capsys):
    from pdlor.client import RobotClient
    from pdlor.client_cli import main

    for t in (NAN, INF, 0.0, -1.0):
        with pytest.raises(ConfigError, match="timeout_s"):
            RobotClient("ur10", timeout_s=t)  # NaN and inf used to wait for ever
    for argv in (["--timeout-s", "nan", "info"], ["move", "--delta-joints", "0", "0", "0", "0", "0", "0", "--speed", "0"],
                 ["move", "--joints", "nan", "0", "0", "0", "0", "0"], ["state", "--follow", "inf"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    assert main(["--robot-id", "a/b", "info"]) == 1  # a message, not a traceback
    assert "robot id 'a/b'" in capsys.readouterr().err


def test_world_settings_are_checked():
    from pdlor.sim_hardware.world import SimWorldConfig

    for kw, key in (({"gravity_m_s2": NAN}, "gravity"), ({"camera_hfov_deg": 0.0}, "hfov"), ({"seed": -1}, "seed"),
                    ({"q_home_rad": (0.0, 0.0, 0.0, 0.0, 0.0, INF)}, "q_home"),
                    ({"move_pose_waypoint_dt_s": 0.0}, "waypoint"), ({"solver_iterations": 0}, "solver")):
        with pytest.raises(ConfigError, match=key):
            SimWorldConfig(**kw)


def test_simulator_command_lines_are_checked(capsys):
    from pdlor.sim_hardware import ati_sim, ur10_controller
    from pdlor.sim_hardware.ur10_controller import Ur10ControllerConfig

    with pytest.raises(ConfigError, match="rtde_port"):
        Ur10ControllerConfig(rtde_port=99999)
    assert ur10_controller.main(["--duration-s", "inf"]) == 2
    assert ur10_controller.main(["--version", "bogus"]) == 2
    assert "pdlor sim ur10:" in capsys.readouterr().err
    for argv in (["--duration-s", "inf"], ["--seed", "-1"], ["--channel", ""], ["--wrench", "nan", "0", "0", "0", "0", "0"]):
        with pytest.raises(SystemExit) as e:
            ati_sim.main(argv)
        assert e.value.code == 2


def test_the_evaluation_command_line_is_checked():
    """--episodes 0 was an IndexError after the run, an unknown policy a traceback, and a
    negative or NaN hand-off error was taken (NaN failed mid-run)."""
    from pdlor.learning.evaluate import main

    for argv in (["--episodes", "0"], ["--episodes", "-1"], ["--policy", "bogus"], ["--seed", "-5"],
                 ["--handoff-error-mm", "nan"], ["--handoff-error-mm", "-1"], ["--max-episode-steps", "0"],
                 ["--damping-min", "300,3"], ["--damping-min", "nan,0,0,0,0,0"], ["--damping-min", "-1,0,0,0,0,0"],
                 ["--damping-min", "a,b,c,d,e,f"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv


def test_the_evaluations_damping_floor_reaches_the_controller(capsys):
    """--damping-min is the floor the episodes run with: the default's figures come back with
    the default floor given explicitly, and other ones without it."""
    import json

    from pdlor.learning.evaluate import main

    def run(*extra: str) -> dict:
        assert main(["--policy", "fixed-mid", "--one-peg", "--episodes", "1", "--max-episode-steps", "30",
                     "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)

    default, same, low = run(), run("--damping-min", "400,400,400,4,4,4"), run("--damping-min", "50,50,50,1,1,1")
    assert same["damping_min"] == [400.0, 400.0, 400.0, 4.0, 4.0, 4.0]
    assert same["mean_abs_fz_n"] == default["mean_abs_fz_n"]
    assert low["mean_abs_fz_n"] != default["mean_abs_fz_n"]


def test_a_table_setting_must_be_a_table():
    """bus_options = "x" was taken, and the daemon failed later inside can.Bus(**options)."""
    from pdlor.config import from_mapping
    from pdlor.drivers.ati_can import AtiCanConfig

    with pytest.raises(ConfigError, match="bus_options: expected a table"):
        from_mapping(AtiCanConfig, {"bus_options": "x"})
    assert from_mapping(AtiCanConfig, {"bus_options": {"receive_own_messages": True}}).bus_options == {
        "receive_own_messages": True}


@pytest.mark.parametrize("cls_path", [
    "pdlor.control.admittance:AdmittanceConfig", "pdlor.control.smoothing:SmootherConfig",
    "pdlor.control.pd_force:PdForceConfig", "pdlor.control.wrench:WrenchProcessorConfig",
    "pdlor.sim_hardware.contact_cell:ContactCellConfig", "pdlor.robot_loop:LoopConfig",
    "pdlor.control.safety:SafetyConfig", "pdlor.sim_hardware.world:SimWorldConfig",
])
def test_no_number_of_a_config_may_be_nan_or_inf(cls_path):
    """Every float field (and every float in a tuple field) of these configs, one at a time."""
    import dataclasses
    import importlib

    mod, name = cls_path.split(":")
    cls = getattr(importlib.import_module(mod), name)
    base = cls()
    n = 0
    for f in dataclasses.fields(base):
        v = getattr(base, f.name)
        for bad in (NAN, INF):
            if isinstance(v, float):
                kw = {f.name: bad}
            elif isinstance(v, tuple) and v and all(isinstance(x, float) for x in v):
                kw = {f.name: (bad,) + v[1:]}
            else:
                continue
            with pytest.raises(ConfigError):
                cls(**kw)
            n += 1
    assert n >= 2
