"""Daemon configuration: the shipped example loads, unknown keys and tables are rejected,
command-line options override the file."""

from __future__ import annotations

from pathlib import Path

import pytest

from pdlor.daemon import DaemonConfig, build_parser, config_from_args, load_config
from pdlor.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[2] / "configs" / "daemon_sim.toml"


def test_example_config_loads() -> None:
    f = load_config(EXAMPLE)
    assert f.daemon.robot_id == "ur10" and f.daemon.rate_hz == 500.0 and f.daemon.clock == "realtime"
    assert f.pipeline.safety.force_limit_n == 100.0
    assert f.sim is not None and f.sim.camera_width_px == 320


@pytest.mark.parametrize("text,match", [
    ("[daemon]\nrate_hx = 500\n", "rate_hx"),
    ("[deamon]\nrate_hz = 500\n", "deamon"),
    ("[pipeline.safety]\nforce_limit = 5\n", "force_limit"),
    ("[daemon]\nclock = 'fast'\n", "fast"),
    ("[daemon]\nrobot_id = 'a/b'\n", "robot id"),
])
def test_bad_config_is_rejected(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "d.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_command_line_overrides_the_file() -> None:
    args = build_parser().parse_args(["--config", str(EXAMPLE), "--clock", "lockstep", "--robot-id", "left",
                                      "--listen", "tcp/127.0.0.1:7500", "--no-camera"])
    f = config_from_args(args)
    assert f.daemon.clock == "lockstep" and f.daemon.robot_id == "left"
    assert f.daemon.listen == ("tcp/127.0.0.1:7500",) and f.daemon.camera is False
    assert DaemonConfig().listen == ("tcp/127.0.0.1:7447",)
