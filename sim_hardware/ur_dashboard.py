"""Dashboard server (port 29999) of the simulated UR controller: one text line in, one out.

The replies follow UR's documented dashboard strings for PolyScope 5 (the ones SDU's ur_rtde
parses are exact: ``PolyscopeVersion`` carries a dotted four-part version, ``get serial number``
is digits only, ``is in remote control`` contains ``true``, ``stop`` answers ``Stopped``,
``unlock protective stop`` answers ``Protective stop releasing``). Commands that change state
go to the controller through :class:`DashboardBackend`.
"""

from __future__ import annotations

import logging
import socket
from typing import Protocol

from pdlor.sim_hardware.tcp_server import ThreadedTcpServer

log = logging.getLogger(__name__)

WELCOME = "Connected: Universal Robots Dashboard Server"

MAX_LINE_BYTES = 4096
"""Longest command line accepted (bytes, without its newline). Real dashboard commands are
short; the longest carry a message (``popup <text>``, ``addToLog <text>``) of a few hundred
characters. The cap bounds what one client can make its connection thread buffer: a client
that exceeds it, with or without a newline, gets :data:`LINE_TOO_LONG_REPLY` and is
disconnected."""

LINE_TOO_LONG_REPLY = f"could not understand: line longer than {MAX_LINE_BYTES} bytes, disconnecting"

ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE",
}
SAFETY_STATUS_NAMES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
    10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}


class DashboardBackend(Protocol):
    polyscope_version: str
    serial_number: str
    robot_model: str
    remote_control: bool

    @property
    def robot_mode(self) -> int: ...
    @property
    def safety_mode(self) -> int: ...
    @property
    def program_running(self) -> bool: ...
    @property
    def program_name(self) -> str: ...

    def dashboard_stop(self) -> bool: ...
    def dashboard_pause(self) -> bool: ...
    def dashboard_play(self) -> bool: ...
    def power_on(self) -> bool: ...
    def power_off(self) -> bool: ...
    def brake_release(self) -> bool: ...
    def unlock_protective_stop(self) -> tuple[bool, str]: ...
    def restart_safety(self) -> bool: ...


def reply_for(backend: DashboardBackend, line: str) -> tuple[str, bool]:
    """Reply text for one command line and whether to close the connection afterwards."""
    cmd = line.strip()
    low = cmd.lower()
    b = backend
    if low == "polyscopeversion":
        return f"URSoftware {b.polyscope_version} (Jan 01 2024)", False
    if low == "version":
        return b.polyscope_version, False
    if low == "get serial number":
        return b.serial_number, False
    if low == "get robot model":
        return b.robot_model, False
    if low == "is in remote control":
        return "true" if b.remote_control else "false", False
    if low == "robotmode":
        return f"Robotmode: {ROBOT_MODE_NAMES.get(b.robot_mode, 'UNKNOWN')}", False
    if low == "safetystatus":
        return f"Safetystatus: {SAFETY_STATUS_NAMES.get(b.safety_mode, 'UNDEFINED_SAFETY_MODE')}", False
    if low == "safetymode":
        return f"Safetymode: {SAFETY_STATUS_NAMES.get(b.safety_mode, 'UNDEFINED_SAFETY_MODE')}", False
    if low == "running":
        return f"Program running: {'true' if b.program_running else 'false'}", False
    if low == "programstate":
        state = "PLAYING" if b.program_running else "STOPPED"
        return f"{state} {b.program_name or '<unnamed>'}", False
    if low == "get loaded program":
        return "No program loaded", False
    if low == "isprogramsaved":
        return "false <unnamed>", False
    if low == "stop":
        return ("Stopped" if b.dashboard_stop() else "Failed to execute: stop"), False
    if low == "pause":
        return ("Pausing program" if b.dashboard_pause() else "Failed to execute: pause"), False
    if low == "play":
        return ("Starting program" if b.dashboard_play() else "Failed to execute: play"), False
    if low == "power on":
        return ("Powering on" if b.power_on() else "Failed to execute: power on"), False
    if low == "power off":
        return ("Powering off" if b.power_off() else "Failed to execute: power off"), False
    if low == "brake release":
        return ("Brake releasing" if b.brake_release() else "Failed to execute: brake release"), False
    if low == "unlock protective stop":
        ok, why = b.unlock_protective_stop()
        return ("Protective stop releasing" if ok else why), False
    if low == "close safety popup":
        return "closing safety popup", False
    if low == "close popup":
        return "closing popup", False
    if low.startswith("popup "):
        return "showing popup", False
    if low == "restart safety":
        return ("Restarting safety" if b.restart_safety() else "Failed to execute: restart safety"), False
    if low.startswith("addtolog"):
        return ("Added log message" if cmd[8:].strip() else "No log message to add"), False
    if low.startswith("load "):
        return f"File not found: {cmd[5:].strip()}", False
    if low == "quit":
        return "Disconnected", True
    return f"could not understand: '{cmd}'", False


class DashboardServer(ThreadedTcpServer):
    """Line-oriented TCP server; one thread per client."""

    thread_name = "dashboard"

    def __init__(self, backend: DashboardBackend, host: str = "127.0.0.1", port: int = 29999) -> None:
        super().__init__(host, port)
        self.backend = backend
        self.commands: list[str] = []
        """Every command line received (for tests and diagnostics; bounded to the last 1000)."""
        self.lines_too_long = 0
        """Connections dropped for a line over :data:`MAX_LINE_BYTES` (for tests and diagnostics)."""

    def _serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        buf = bytearray()
        sock.sendall((WELCOME + "\n").encode())
        while self._running:
            data = sock.recv(4096)
            if not data:
                break
            # The bytes already in buf hold no newline (complete lines were consumed), so only
            # the new ones are searched: a client trickling bytes costs O(bytes), not O(n^2).
            scan = len(buf)
            buf += data
            start = 0
            while (nl := buf.find(b"\n", scan)) >= 0:
                raw = bytes(buf[start:nl])
                start = scan = nl + 1
                if len(raw) > MAX_LINE_BYTES:
                    self._refuse_long_line(sock, addr, len(raw))
                    return
                if not self._handle_line(sock, raw):
                    return
            del buf[:start]
            if len(buf) > MAX_LINE_BYTES:
                self._refuse_long_line(sock, addr, len(buf))
                return

    def _handle_line(self, sock: socket.socket, raw: bytes) -> bool:
        """Answer one command line; False when the connection is to be closed."""
        line = raw.decode("utf-8", "replace").strip("\r")
        if not line.strip():
            return True
        self.commands.append(line)
        del self.commands[:-1000]
        try:
            reply, close = reply_for(self.backend, line)
        except Exception as e:  # noqa: BLE001 - never kill the server on one command
            log.exception("dashboard: %r failed", line)
            reply, close = f"Failed to execute: {line} ({e})", False
        sock.sendall((reply + "\n").encode())
        return not close

    def _refuse_long_line(self, sock: socket.socket, addr: tuple[str, int], n: int) -> None:
        """One error line, then the caller returns and the base closes the connection: a
        line this long is no dashboard command, and buffering it further would let one
        client grow this thread's memory without bound."""
        with self._lock:
            self.lines_too_long += 1
        log.warning("dashboard: %s:%d sent %d bytes in one line (limit %d); disconnecting",
                    addr[0], addr[1], n, MAX_LINE_BYTES)
        sock.sendall((LINE_TOO_LONG_REPLY + "\n").encode())
