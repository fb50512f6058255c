"""Shared helper of the daemon benchmarks: start ``pdlor daemon`` on a free loopback port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """``with Daemon(args...) as d:`` -> d.endpoint, d.robot_id; SIGTERM on exit."""

    def __init__(self, *args: str, robot_id: str = "bench", config_text: str | None = None) -> None:
        self.robot_id = robot_id
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.cmd = [sys.executable, "-m", "pdlor.cli", "daemon", "--robot-id", robot_id, "--listen",
                    self.endpoint, "--log-level", "warning", *args]
        if config_text:
            f = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
            f.write(config_text)
            f.close()
            self.cmd += ["--config", f.name]

    def __enter__(self) -> Daemon:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if "ready" not in line:
            self.proc.kill()
            raise RuntimeError(f"daemon did not start: {line!r}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=15)


def wake_text(info: dict) -> str:
    """The daemon's CPU wake-latency request, from its info reply, in words."""
    w = info.get("cpu_wake_latency") or {}
    if w.get("held"):
        return f"idle CPUs held at {w['requested_us']} us wake latency (PM QoS)"
    return f"CPU idle as the system has it ({w.get('error') or 'not requested'})"
