"""The simulated UR10 controller's dashboard and script ports, and the control-script
emulator, under over-long, over-size and non-finite input (found by fuzzing): each bad input is
refused with a logged reason, and nothing of it reaches the state other clients see. Raw
sockets on 127.0.0.1 (free ports), RTDE spoken with pdlor's own codec; the arm is the kinematic
fake."""

from __future__ import annotations

import logging
import math
import queue
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from pdlor.drivers import rtde_codec as rc
from pdlor.drivers.fake import FakeArm, FakeForceTorque
from pdlor.sim_hardware.ur10_controller import (
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    Ur10Controller,
    Ur10ControllerConfig,
)
from pdlor.sim_hardware.ur_dashboard import LINE_TOO_LONG_REPLY, MAX_LINE_BYTES, WELCOME
from pdlor.sim_hardware.ur_script_emulator import (
    DONE,
    MAX_PROGRAM_BYTES,
    ScriptServer,
    _looks_complete,
    _ProgramScanner,
    program_kind,
)

P = rc.PackageType
CONTROL_SCRIPT = b'def rtde_control():\n  textmsg("x")\nend\n'
INT_NAMES = [f"input_int_register_{i}" for i in range(8)]
DOUBLE_NAMES = [f"input_double_register_{i}" for i in range(18)]


def wait_until(pred: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    """Poll ``pred`` (a bound against a hang, not a timing assertion)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


@pytest.fixture
def ctrl(ur10):  # noqa: ANN001, ANN201
    c = Ur10Controller(Ur10ControllerConfig(rtde_port=0, dashboard_port=0, script_port=0),
                       arm=FakeArm(fk=ur10.fk), ft=FakeForceTorque())
    c.start(realtime=True)
    yield c
    c.stop()


def send_program(c: Ur10Controller, text: bytes) -> None:
    assert c.script_port is not None
    n = c.script_port.programs_received
    with socket.create_connection(("127.0.0.1", c.script_port.port), timeout=3.0) as s:
        s.sendall(text)
        assert wait_until(lambda: c.script_port.programs_received > n)


def start_control_script(c: Ur10Controller) -> None:
    send_program(c, CONTROL_SCRIPT)
    assert wait_until(lambda: c.runtime_state == RUNTIME_PLAYING)


class Registers:
    """The command registers of ur_rtde's control script, written over RTDE (raw codec)."""

    def __init__(self, c: Ur10Controller) -> None:
        assert c.rtde is not None
        self.c = c
        self.sock = socket.create_connection(("127.0.0.1", c.rtde.port), timeout=3.0)
        self.reader = rc.PackageReader()
        self.queue: list[tuple[int, bytes]] = []
        self.sock.sendall(rc.encode_setup_inputs(INT_NAMES + DOUBLE_NAMES))
        rid, types = rc.decode_setup_reply(self._recv())
        assert rid > 0 and "IN_USE" not in types
        self.recipe = rc.Recipe(rid, tuple(INT_NAMES + DOUBLE_NAMES), tuple(types))

    def _recv(self) -> bytes:
        while not self.queue:
            data = self.sock.recv(65536)
            assert data, "RTDE connection closed"
            self.queue.extend(self.reader.feed(data))
        return self.queue.pop(0)[1]

    def command(self, cmd: int, doubles: dict[int, float], ints: tuple[int, ...] = ()) -> None:
        """Write command ``cmd`` with the given double arguments (index: value), others 0."""
        d = [0.0] * 18
        for i, v in doubles.items():
            d[i] = v
        i_args = list(ints) + [0] * (7 - len(ints))
        self.sock.sendall(self.recipe.pack([cmd, *i_args, *d]))
        # the registers are applied when the package is read: a request after it orders them
        self.sock.sendall(rc.encode_get_urcontrol_version())
        self._recv()

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def regs(ctrl):  # noqa: ANN001, ANN201
    r = Registers(ctrl)
    r.command(0, {})
    start_control_script(ctrl)
    yield r
    r.close()


def expect_script_stopped(c: Ur10Controller, why: str) -> None:
    """The script stopped (runtime_state 1, the client's call returns False) with a reason,
    and the controller cycle keeps running."""
    assert wait_until(lambda: c.runtime_state == RUNTIME_STOPPED), "the script did not stop"
    assert why in c.last_program_error
    n = c.cycle_count
    assert wait_until(lambda: c.cycle_count > n + 10)


# ----------------------------------------------------------------------------- 1. dashboard


def dashboard(c: Ur10Controller) -> socket.socket:
    assert c.dashboard is not None
    s = socket.create_connection(("127.0.0.1", c.dashboard.port), timeout=3.0)
    assert s.recv(100).decode().strip() == WELCOME
    return s


def read_until_closed(s: socket.socket) -> bytes:
    out = b""
    while True:
        try:
            data = s.recv(4096)
        except ConnectionResetError:
            return out
        if not data:
            return out
        out += data


def test_dashboard_line_without_newline_over_the_cap_is_refused_and_disconnected(ctrl, caplog) -> None:  # noqa: ANN001
    caplog.set_level(logging.WARNING, logger="pdlor.sim_hardware.ur_dashboard")
    bad = dashboard(ctrl)
    good = dashboard(ctrl)
    for _ in range(MAX_LINE_BYTES // 512 + 2):  # trickled, no newline
        bad.sendall(b"x" * 512)
    assert read_until_closed(bad) == (LINE_TOO_LONG_REPLY + "\n").encode()  # one error line, then EOF
    bad.close()
    assert ctrl.dashboard.lines_too_long == 1
    assert "disconnecting" in caplog.text and str(MAX_LINE_BYTES) in caplog.text
    good.sendall(b"robotmode\n")  # the other client is served as before
    assert good.recv(100) == b"Robotmode: RUNNING\n"
    good.close()


def test_dashboard_long_line_with_newline_is_refused_and_commands_before_it_answered(ctrl) -> None:  # noqa: ANN001
    s = dashboard(ctrl)
    s.sendall(b"running\n" + b"y" * (MAX_LINE_BYTES + 1) + b"\nrobotmode\n")
    got = read_until_closed(s)
    s.close()
    assert got == ("Program running: false\n" + LINE_TOO_LONG_REPLY + "\n").encode()
    assert ctrl.dashboard.lines_too_long == 1
    assert all(len(x) <= MAX_LINE_BYTES for x in ctrl.dashboard.commands)


def test_dashboard_line_at_the_cap_and_split_commands_are_still_served(ctrl) -> None:  # noqa: ANN001
    s = dashboard(ctrl)
    f = s.makefile("rb")
    s.sendall(b"z" * MAX_LINE_BYTES + b"\n")  # exactly the cap: an ordinary unknown command
    assert f.readline().startswith(b"could not understand: 'zzz")
    for b in b"robotmode\r\n":  # one byte per send: the newline is found wherever it lands
        s.sendall(bytes([b]))
    assert f.readline() == b"Robotmode: RUNNING\n"
    assert ctrl.dashboard.lines_too_long == 0
    s.close()


# ----------------------------------------------------------------------------- 2. script port


def test_script_port_program_over_the_cap_is_dropped_and_not_run(ctrl, caplog) -> None:  # noqa: ANN001
    caplog.set_level(logging.WARNING, logger="pdlor.sim_hardware.ur_script_emulator")
    start_control_script(ctrl)
    assert ctrl.script_port is not None
    received = ctrl.script_port.programs_received
    s = socket.create_connection(("127.0.0.1", ctrl.script_port.port), timeout=3.0)
    body = b"  x = 1\n" * 8192  # 64 KiB, an unterminated def block
    try:
        s.sendall(b"def f():\n")
        for _ in range(MAX_PROGRAM_BYTES // len(body) + 2):
            s.sendall(body)
    except (BrokenPipeError, ConnectionResetError):
        pass  # dropped while still sending
    assert read_until_closed(s) == b""  # the server closed it
    s.close()
    assert wait_until(lambda: ctrl.script_port.programs_too_large == 1)
    time.sleep(0.05)
    assert ctrl.script_port.programs_received == received  # the partial text was not delivered
    assert ctrl.runtime_state == RUNTIME_PLAYING  # so it did not stop the control script
    assert "dropping the connection" in caplog.text


def test_script_port_large_program_under_the_cap_trickled_is_delivered() -> None:
    # quiet_s far beyond the bound: delivery can only come from the completeness check.
    got: queue.Queue[str] = queue.Queue()
    srv = ScriptServer(got.put, port=0, quiet_s=30.0)
    srv.start()
    try:
        text = CONTROL_SCRIPT[:-4] + b"  # pad\n" * 40000 + b"end"  # ~320 KB, no final newline
        with socket.create_connection(("127.0.0.1", srv.port), timeout=3.0) as s:
            for i in range(0, len(text), 4093):
                s.sendall(text[i:i + 4093])
            assert got.get(timeout=5.0).encode() == text
            assert program_kind(text.decode()) == "rtde_control"
            s.sendall(b"def a():\n  if")  # a second program on the same connection, split
            s.sendall(b" x:\n    y()\n  e")  # inside the words "if" and "end"
            s.sendall(b"nd\nend\n")
            assert got.get(timeout=5.0) == "def a():\n  if x:\n    y()\n  end\nend\n"
        assert srv.programs_too_large == 0
    finally:
        srv.stop()


@pytest.mark.parametrize("text", [
    "def rtde_control():\n  while True:\n    sync()\n  end\nend\n",
    "def rtde_control():\n  while True:\n    sync()\n  end\n",
    "def rtde_control():\nend\ndef\n",
    "def f():\r\n  x = 1 # end\r\nend  ",
    "sec s():\n  textmsg(\"hi\")\nend",
    "def f():\n  legend = 1\n",
    "x = 1\n",
])
def test_incremental_scanner_agrees_with_looks_complete(text: str) -> None:
    for step in (1, 3, len(text)):
        sc, buf, last = _ProgramScanner(), bytearray(), False
        for i in range(0, len(text), step):
            buf += text[i:i + step].encode()
            last = sc.feed(buf)
        assert last == _looks_complete(text), (text, step)


# ----------------------------------------------------------------------------- 3. sec programs


def test_secondary_program_leaves_the_control_script_running(ctrl, caplog) -> None:  # noqa: ANN001
    caplog.set_level(logging.WARNING, logger="pdlor.sim_hardware.ur10_controller")
    start_control_script(ctrl)
    emu = ctrl.emulator
    send_program(ctrl, b'sec s():\n  textmsg("hi")\nend\n')
    time.sleep(0.05)
    assert ctrl.runtime_state == RUNTIME_PLAYING and ctrl.emulator is emu
    assert "secondary program not interpreted" in caplog.text
    send_program(ctrl, b"def my_prog():\n  movej([0,0,0,0,0,0])\nend\n")  # a def program still stops it
    assert wait_until(lambda: ctrl.runtime_state == RUNTIME_STOPPED)
    assert program_kind("# c\n  sec  s ( ) :\nend\n") == "sec"
    assert program_kind("second():\nend\n") == "other"


# ----------------------------------------------------------------------------- 4. jogStart, catch-all

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize("doubles", [
    {6: NAN, 7: 1.0},  # feature NaN: int(round(nan)) raised ValueError
    {6: INF, 7: 1.0},  # feature inf: OverflowError
    {0: NAN, 7: 1.0},  # a speed NaN
    {7: NAN},  # acceleration NaN (max(nan, 1e-3) is nan)
    {6: 2.0, 7: 1.0, 12: NAN},  # custom frame NaN
])
def test_jog_start_with_non_finite_argument_stops_the_script(ctrl, regs, doubles) -> None:  # noqa: ANN001
    arm = ctrl.arm
    regs.command(41, doubles)
    expect_script_stopped(ctrl, "jogStart: arguments must be finite")  # validated, not the catch-all
    assert ctrl.out_int[0] != DONE
    assert np.all(np.isfinite(arm.read().q_rad))
    assert not [c for c in arm.commands if not np.all(np.isfinite(np.asarray(c[1], dtype=float)))]


def test_jog_start_with_finite_arguments_still_runs(ctrl, regs) -> None:  # noqa: ANN001
    regs.command(41, {0: 0.01, 6: 0.0, 7: 1.0})
    assert wait_until(lambda: ctrl.out_int[0] == DONE)
    assert ctrl.runtime_state == RUNTIME_PLAYING


def test_unexpected_error_in_one_command_stops_the_script_cleanly(ctrl, regs, monkeypatch, caplog) -> None:  # noqa: ANN001
    caplog.set_level(logging.WARNING, logger="pdlor.sim_hardware.ur_script_emulator")

    def broken() -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(ctrl, "zero_ft_sensor", broken)
    regs.command(8, {})  # zeroFtSensor
    expect_script_stopped(ctrl, "boom")
    assert "zeroFtSensor" in ctrl.last_program_error
    assert "unexpected error in command 8" in caplog.text


# ----------------------------------------------------------------------------- 5. setGravity, setPayload, setTcp


@pytest.mark.parametrize(("cmd", "doubles", "name"), [
    (59, {0: NAN, 1: NAN, 2: NAN}, "setGravity"),
    (59, {2: INF}, "setGravity"),
    (59, {2: 1e4}, "setGravity"),  # 1000 g
    (17, {0: NAN}, "setPayload"),
    (17, {0: 1e6}, "setPayload"),
    (17, {0: 1.0, 3: 1e3}, "setPayload"),  # cog 1 km from the flange
    (65, {0: 1.0, 4: NAN}, "setTargetPayload"),  # inertia NaN
    (29, {3: NAN}, "setTcp"),
    (29, {2: 1e9}, "setTcp"),
])
def test_non_finite_or_absurd_settings_are_refused(ctrl, regs, cmd, doubles, name) -> None:  # noqa: ANN001
    g0, m0, cog0, tcp0 = ctrl.gravity_b.copy(), ctrl.payload_kg, ctrl.payload_cog_m.copy(), ctrl.tcp_offset
    inertia0 = ctrl.payload_inertia.copy()
    regs.command(cmd, doubles)
    expect_script_stopped(ctrl, name)
    np.testing.assert_array_equal(ctrl.gravity_b, g0)
    assert ctrl.payload_kg == m0
    np.testing.assert_array_equal(ctrl.payload_cog_m, cog0)
    np.testing.assert_array_equal(ctrl.payload_inertia, inertia0)
    np.testing.assert_array_equal(ctrl.tcp_offset, tcp0)
    snap = ctrl.snapshot()
    for field in ("actual_TCP_force", "target_gravity", "payload_inertia", "actual_TCP_pose"):
        assert np.all(np.isfinite(snap[field])), field


def test_plausible_settings_are_still_applied(ctrl, regs) -> None:  # noqa: ANN001
    regs.command(59, {0: 0.0, 1: 6.94, 2: 6.94})  # mounted at 45 degrees
    assert wait_until(lambda: ctrl.out_int[0] == DONE)
    np.testing.assert_allclose(ctrl.gravity_b, [0.0, 6.94, 6.94])
    regs.command(0, {})
    assert wait_until(lambda: ctrl.out_int[0] == 1)
    regs.command(17, {0: 2.5, 3: 0.05})
    assert wait_until(lambda: ctrl.out_int[0] == DONE)
    assert ctrl.payload_kg == 2.5
    assert ctrl.runtime_state == RUNTIME_PLAYING


def test_the_rtde_watchdog_does_not_count_the_controllers_own_stall(ur10) -> None:  # noqa: ANN001
    """The simulated controller is a process that can be descheduled; a real one is not. A
    cycle that comes 300 ms late (the client's updates waited in the socket meanwhile) does not
    stop the script on a 100 ms watchdog, while cycles without an update do, after 100 ms of
    them, naming the gap. (A clean-clone run saw the HIL test's control script stop on its 2 Hz
    watchdog, a gap of 375 ms or more, whose cause the log did not name.)"""
    c = Ur10Controller(Ur10ControllerConfig(rtde_port=0, dashboard_port=0, script_port=0),
                       arm=FakeArm(fk=ur10.fk), ft=FakeForceTorque())
    c.start(realtime=False)  # hosted: the test runs the cycles
    try:
        send_program(c, CONTROL_SCRIPT)
        assert wait_until(lambda: c.runtime_state == RUNTIME_PLAYING)
        reg = 23  # an input register the control script leaves alone
        c.set_watchdog(10.0, reg)
        for k in range(20):
            c.apply_inputs([("int", reg)], [k])
            c.cycle()
            time.sleep(c.dt_s)
        time.sleep(0.3)  # the controller stalls; the client's kick arrives when it is back
        c.cycle()
        assert c.runtime_state == RUNTIME_PLAYING, c.last_program_error
        assert c.watchdog_stall_s > 0.25
        c.apply_inputs([("int", reg)], [99])
        t_kick = time.monotonic()
        while c.runtime_state == RUNTIME_PLAYING and time.monotonic() < t_kick + 3.0:
            c.cycle()  # the controller cycles, the client is silent
            time.sleep(c.dt_s)
        assert c.runtime_state == RUNTIME_STOPPED
        assert "RTDE watchdog" in c.last_program_error and "limit 100 ms" in c.last_program_error
    finally:
        c.stop()
