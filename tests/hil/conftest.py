"""Hardware-in-the-loop fixtures: ``pdlor daemon`` in a subprocess, clients over real Zenoh on
127.0.0.1 with a free port per daemon (nothing mocked)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class DaemonProcess:
    """A running daemon: its process, endpoint, robot id and log file."""

    proc: subprocess.Popen
    endpoint: str
    robot_id: str
    log_path: Path
    ready_line: str

    def client(self, timeout_s: float = 5.0):  # noqa: ANN201
        from pdlor.client import RobotClient

        return RobotClient.connect(self.robot_id, [self.endpoint], timeout_s=timeout_s)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        """Send ``sig`` and wait; returns the exit code (kills after ``timeout_s``)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"daemon did not exit within {timeout_s} s after {sig!r}:\n{self.log()[-3000:]}") from None
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode


def start_daemon(*args: str, robot_id: str = "hil", config_text: str | None = None,
                 timeout_s: float = 60.0) -> DaemonProcess:
    """Start ``python -m pdlor.cli daemon`` and wait for its ready line."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="pdlor_hil_"))
    cmd = [sys.executable, "-m", "pdlor.cli", "daemon", "--robot-id", robot_id, "--listen", ep, *args]
    if config_text is not None:
        cfg = tmp / "daemon.toml"
        cfg.write_text(config_text)
        cmd += ["--config", str(cfg)]
    log_path = tmp / "daemon.log"
    logf = open(log_path, "w")  # noqa: SIM115 - lives as long as the process
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=logf, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    logf.close()
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    line = ""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if "ready" in line:
            return DaemonProcess(proc, ep, robot_id, log_path, line.strip())
    proc.kill()
    proc.wait()
    raise AssertionError(f"daemon did not become ready ({line!r}):\n{log_path.read_text(errors='replace')[-3000:]}")


@pytest.fixture
def daemon_factory() -> Iterator:
    """Start daemons inside a test; all are stopped (SIGTERM) at its end."""
    started: list[DaemonProcess] = []

    def make(*args: str, **kw: object) -> DaemonProcess:
        d = start_daemon(*args, **kw)  # type: ignore[arg-type]
        started.append(d)
        return d

    yield make
    for d in started:
        try:
            d.stop()
        except AssertionError:
            pass


@pytest.fixture(scope="session")
def daemon_starter():  # noqa: ANN201
    """:func:`start_daemon` itself, for a module's own daemon with its own arguments (the
    module stops it)."""
    return start_daemon


@pytest.fixture(scope="module")
def rt_daemon() -> Iterator[DaemonProcess]:
    """A realtime daemon on simulated hardware, camera off (one per test module)."""
    d = start_daemon("--hardware", "sim", "--clock", "realtime", "--no-camera", robot_id="hil_rt")
    yield d
    d.stop()


@pytest.fixture(scope="module")
def ls_daemon() -> Iterator[DaemonProcess]:
    """A lockstep daemon on simulated hardware, camera frames on request (one per module)."""
    d = start_daemon("--hardware", "sim", "--clock", "lockstep", "--lockstep-camera", "request", robot_id="hil_ls")
    yield d
    d.stop()
