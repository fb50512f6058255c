"""The console commands end to end: ``pdlor demo`` and ``pdlor client`` against a daemon."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.hil


def _pdlor(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdlor.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_demo_moves_above_the_rack_and_exits_cleanly() -> None:
    r = _pdlor("demo")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "arrived" in out and "daemon stopped (exit 0)" in out
    assert "tcp (tool0 in base)" in out and "wrench_ft" in out
    err_mm = float(out.split("position error ")[1].split(" mm")[0])
    assert err_mm < 1.0


def test_client_cli_info_state_move(rt_daemon) -> None:
    base = ["client", "--robot-id", rt_daemon.robot_id, "--connect", rt_daemon.endpoint]
    r = _pdlor(*base, "info")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["robot_id"] == rt_daemon.robot_id and info["schema_version"] == 1
    r = _pdlor(*base, "state")
    assert r.returncode == 0 and "q_rad" in r.stdout and "wrench_ctrl" in r.stdout
    q_before = np.array([float(x) for x in r.stdout.split("q_rad")[1].split("[")[1].split("]")[0].split(",")])
    r = _pdlor(*base, "move", "--delta-joints", "0", "0", "0", "0", "0", "0.05")
    assert r.returncode == 0, r.stderr
    q_after = np.array([float(x) for x in r.stdout.split("q_rad")[1].split("[")[1].split("]")[0].split(",")])
    assert q_after[5] - q_before[5] == pytest.approx(0.05, abs=3e-3)


def test_client_cli_without_daemon_says_so(tcp_port) -> None:
    r = _pdlor("client", "--robot-id", "ghost", "--connect", f"tcp/127.0.0.1:{tcp_port}", "--timeout-s", "1", "info")
    assert r.returncode == 1 and "no pdlor daemon for robot 'ghost'" in r.stderr
