"""The simulated controller's RTDE server under bad and hostile input, over raw sockets on
127.0.0.1 (free ports), speaking the protocol with pdlor's own codec. The arm behind it is the
kinematic fake (these tests are about the protocol, not the physics)."""

from __future__ import annotations

import socket
import struct
import sys
import time

import numpy as np
import pytest

from pdlor.drivers import rtde_codec as rc
from pdlor.drivers.fake import FakeArm, FakeForceTorque
from pdlor.sim_hardware.tcp_server import ThreadedTcpServer
from pdlor.sim_hardware.ur10_controller import Ur10Controller, Ur10ControllerConfig
from pdlor.sim_hardware.ur_dashboard import WELCOME
from pdlor.sim_hardware.ur_script_emulator import _looks_complete, program_kind

P = rc.PackageType


class Client:
    """Minimal blocking RTDE client for tests."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.reader = rc.PackageReader()
        self.queue: list[tuple[int, bytes]] = []

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def recv(self) -> tuple[int, bytes]:
        while not self.queue:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            self.queue.extend(self.reader.feed(data))
        return self.queue.pop(0)

    def request(self, data: bytes) -> tuple[int, bytes]:
        self.send(data)
        return self.recv()

    def recv_type(self, ptype: int) -> bytes:
        while True:
            t, payload = self.recv()
            if t == ptype:
                return payload

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def ctrl(ur10):  # noqa: ANN001, ANN201
    arm = FakeArm(fk=ur10.fk)
    ft = FakeForceTorque()
    c = Ur10Controller(Ur10ControllerConfig(rtde_port=0, dashboard_port=0, script_port=0), arm=arm, ft=ft)
    c.start(realtime=True)
    yield c
    c.stop()


def rtde(c: Ur10Controller) -> Client:
    assert c.rtde is not None
    return Client(c.rtde.port)


def setup_inputs(cl: Client, names: list[str]) -> tuple[int, list[str]]:
    t, payload = cl.request(rc.encode_setup_inputs(names))
    assert t == P.CONTROL_PACKAGE_SETUP_INPUTS
    return rc.decode_setup_reply(payload)


def test_version_negotiation_and_controller_version(ctrl) -> None:  # noqa: ANN001
    cl = rtde(ctrl)
    t, payload = cl.request(rc.encode_request_protocol_version(2))
    assert (t, payload) == (P.REQUEST_PROTOCOL_VERSION, b"\x01")
    t, payload = cl.request(rc.encode_request_protocol_version(1))  # v1 is not implemented
    assert payload == b"\x00"
    t, payload = cl.request(rc.encode_get_urcontrol_version())
    assert rc.decode_urcontrol_version(payload) == (5, 15, 0, 0)
    t, payload = cl.request(rc.encode_package(P.REQUEST_PROTOCOL_VERSION, b"\x02"))  # malformed
    assert payload == b"\x00"  # answered (clients block on every reply), refused
    cl.close()


def test_output_setup_not_found_and_version_gating(ctrl) -> None:  # noqa: ANN001
    cl = rtde(ctrl)
    t, payload = cl.request(rc.encode_setup_outputs(500.0, ["timestamp", "no_such_thing", "actual_current_as_torque"]))
    rid, types = rc.decode_setup_reply(payload)
    assert rid == 0 and types == ["DOUBLE", "NOT_FOUND", "NOT_FOUND"]  # 5.23+ field on 5.15
    t, payload = cl.request(rc.encode_package(P.CONTROL_PACKAGE_START))
    assert payload == b"\x00"  # no output recipe: refused
    cl.close()


def test_start_reply_comes_before_data_and_stream_runs(ctrl) -> None:  # noqa: ANN001
    cl = rtde(ctrl)
    names = ["timestamp", "actual_q", "robot_mode", "safety_status_bits", "joint_mode", "ft_raw_wrench"]
    _, payload = cl.request(rc.encode_setup_outputs(250.0, [*names, ""]))
    rid, types = rc.decode_setup_reply(payload)
    assert rid == 1 and types == ["DOUBLE", "VECTOR6D", "INT32", "UINT32", "VECTOR6INT32", "VECTOR6D"]
    recipe = rc.Recipe(rid, tuple(names), tuple(types))
    cl.send(rc.encode_start())
    t, payload = cl.recv()
    assert (t, payload) == (P.CONTROL_PACKAGE_START, b"\x01")  # the reply, before any U
    stamps = []
    for _ in range(20):
        v = recipe.as_dict(cl.recv_type(P.DATA_PACKAGE))
        stamps.append(v["timestamp"])
        assert v["robot_mode"] == 7 and v["safety_status_bits"] & 1 and v["joint_mode"] == (253,) * 6
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    np.testing.assert_allclose(v["actual_q"], ctrl.arm.read().q_rad, atol=1e-9)
    t, payload = cl.request(rc.encode_pause())
    while t == P.DATA_PACKAGE:  # packages already in flight
        t, payload = cl.recv()
    assert (t, payload) == (P.CONTROL_PACKAGE_PAUSE, b"\x01")
    cl.sock.settimeout(0.3)
    with pytest.raises(TimeoutError):
        cl.recv()  # paused: nothing more
    cl.close()


def test_input_recipe_ids_overlap_and_in_use(ctrl) -> None:  # noqa: ANN001
    a, b = rtde(ctrl), rtde(ctrl)
    assert setup_inputs(a, ["input_int_register_0", "input_double_register_0"]) == (1, ["INT32", "DOUBLE"])
    assert setup_inputs(a, ["input_int_register_0"]) == (2, ["INT32"])  # same connection may overlap
    rid, types = setup_inputs(b, ["input_int_register_1", "input_int_register_0"])
    assert rid == 0 and types == ["INT32", "IN_USE"]
    assert setup_inputs(b, ["input_int_register_1"]) == (1, ["INT32"])  # ids count per connection
    rid, types = setup_inputs(b, ["input_int_register_99", "actual_q"])
    assert rid == 0 and types == ["NOT_FOUND", "NOT_FOUND"]
    a.close()
    deadline = time.monotonic() + 3.0
    while "input_int_register_0" in ctrl.rtde.owners and time.monotonic() < deadline:
        time.sleep(0.01)
    assert setup_inputs(b, ["input_int_register_0"]) == (2, ["INT32"])  # freed by the owner leaving
    b.close()


def test_wrong_length_and_unknown_data_packages_are_dropped_not_fatal(ctrl) -> None:  # noqa: ANN001
    cl = rtde(ctrl)
    rid, _ = setup_inputs(cl, ["input_int_register_5", "input_double_register_5"])
    recipe = rc.Recipe(rid, ("input_int_register_5", "input_double_register_5"), ("INT32", "DOUBLE"))
    stats = ctrl.rtde.stats
    before = stats.dropped_data_packages
    cl.send(rc.encode_package(P.DATA_PACKAGE, bytes([rid]) + struct.pack(">i", 7)))  # 4 bytes short
    cl.send(rc.encode_package(P.DATA_PACKAGE, b""))  # no recipe id at all
    cl.send(rc.encode_package(P.DATA_PACKAGE, bytes([9]) + b"\x00" * 12))  # unknown recipe
    cl.send(rc.encode_package(ord("Z"), b"junk"))  # unknown package type: ignored
    t, payload = cl.request(rc.encode_request_protocol_version(2))  # still served
    assert payload == b"\x01"
    assert stats.dropped_data_packages == before + 3
    assert ctrl.in_int[5] == 0  # nothing of the bad packages was applied
    cl.send(recipe.pack([42, 2.5]))
    cl.request(rc.encode_get_urcontrol_version())
    assert ctrl.in_int[5] == 42 and ctrl.in_double[5] == 2.5
    cl.close()


def test_data_without_start_is_accepted(ctrl) -> None:  # noqa: ANN001
    # RTDEIOInterface writes inputs without ever sending S
    cl = rtde(ctrl)
    names = ["standard_digital_output_mask", "standard_digital_output"]
    rid, types = setup_inputs(cl, names)
    assert types == ["UINT8", "UINT8"]
    cl.send(rc.Recipe(rid, tuple(names), tuple(types)).pack([0b1000, 0b1000]))
    cl.request(rc.encode_get_urcontrol_version())
    assert ctrl.digital_out_bits == 0b1000
    cl.close()


def test_unframeable_stream_closes_only_that_connection(ctrl) -> None:  # noqa: ANN001
    bad, good = rtde(ctrl), rtde(ctrl)
    bad.send(bytes.fromhex("000155"))  # size 1 < header: framing is lost
    with pytest.raises((ConnectionError, OSError)):
        for _ in range(3):
            bad.request(rc.encode_request_protocol_version(2))
    assert good.request(rc.encode_request_protocol_version(2))[1] == b"\x01"
    good.close()


def test_stalled_cycle_still_streams_stale_state(ur10) -> None:  # noqa: ANN001
    # No cycle thread (a host that stopped cycling): the stream resends the last state.
    c = Ur10Controller(Ur10ControllerConfig(rtde_port=0, dashboard_port=-1, script_port=-1, stale_resend_s=0.05),
                       arm=FakeArm(fk=ur10.fk), ft=FakeForceTorque())
    c.start(realtime=False)
    try:
        cl = rtde(c)
        _, payload = cl.request(rc.encode_setup_outputs(500.0, ["timestamp"]))
        assert rc.decode_setup_reply(payload)[0] == 1
        cl.request(rc.encode_start())
        got = [cl.recv_type(P.DATA_PACKAGE) for _ in range(3)]
        assert len({g for g in got}) == 1  # same (stale) state, but it keeps coming
        cl.close()
    finally:
        c.stop()


def test_dashboard_strings(ctrl) -> None:  # noqa: ANN001
    s = socket.create_connection(("127.0.0.1", ctrl.dashboard.port), timeout=5.0)
    f = s.makefile("rw", newline="\n")
    assert f.readline().strip() == WELCOME

    def ask(cmd: str) -> str:
        f.write(cmd + "\n")
        f.flush()
        return f.readline().strip()

    assert ask("PolyscopeVersion").startswith("URSoftware 5.15.0.0 (")
    assert ask("get serial number").isdigit()
    assert ask("is in remote control") == "true"
    assert ask("robotmode") == "Robotmode: RUNNING"
    assert ask("safetystatus") == "Safetystatus: NORMAL"
    assert ask("running") == "Program running: false"
    assert ask("programState").startswith("STOPPED")
    assert ask("stop") == "Stopped"
    assert ask("close popup") == "closing popup"
    assert ask("frobnicate") == "could not understand: 'frobnicate'"
    ctrl.protective_stop("test")
    assert ask("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    assert ask("unlock protective stop").startswith("Cannot unlock protective stop until 5s")
    assert ask("power off") == "Powering off" and ask("robotmode") == "Robotmode: POWER_OFF"
    assert ask("brake release").startswith("Failed")
    assert ask("power on") == "Powering on" and ask("robotmode") == "Robotmode: IDLE"
    assert ask("brake release") == "Brake releasing" and ask("robotmode") == "Robotmode: RUNNING"
    assert ask("quit") == "Disconnected"
    s.close()


def test_program_recognition() -> None:
    assert program_kind("# comment\ndef rtde_control():\n  x = 1\nend\n") == "rtde_control"
    assert program_kind("def my_prog():\n  movej([0,0,0,0,0,0])\nend\n") == "other"
    assert _looks_complete("def rtde_control():\n  while True:\n    sync()\n  end\nend\n")
    assert not _looks_complete("def rtde_control():\n  while True:\n    sync()\n  end\n")
    assert not _looks_complete("def rtde_control():\nend\ndef\n")


def test_a_register_has_one_spelling_so_its_owner_keeps_it(ctrl) -> None:  # noqa: ANN001
    """``input_int_register_00`` used to be accepted as register 0, past the IN_USE check of
    the client that owns ``input_int_register_0``: it could stop that client's script."""
    owner, intruder = rtde(ctrl), rtde(ctrl)
    assert setup_inputs(owner, ["input_int_register_0"]) == (1, ["INT32"])
    for alias in ("input_int_register_00", "input_int_register_000", "input_double_register_01",
                  "input_int_register_" + "0" * 4400 + "1"):
        rid, types = setup_inputs(intruder, [alias])
        assert rid == 0 and types == ["NOT_FOUND"], alias
    assert setup_inputs(intruder, ["input_bit_register_064"]) == (0, ["NOT_FOUND"])
    assert setup_inputs(intruder, ["input_bit_register_64"]) == (1, ["BOOL"])
    assert setup_inputs(intruder, ["input_int_register_0"]) == (0, ["IN_USE"])
    assert ctrl.rtde.stats.handler_errors == 0
    owner.close()
    intruder.close()


def test_a_recipe_too_big_for_one_package_is_refused_and_claims_nothing(ctrl) -> None:  # noqa: ANN001
    cl, other = rtde(ctrl), rtde(ctrl)
    refused = ctrl.rtde.stats.refused_requests
    t, payload = cl.request(rc.encode_setup_outputs(500.0, ["actual_q"] * 1400))  # 67 kB a package
    assert t == P.CONTROL_PACKAGE_SETUP_OUTPUTS and rc.decode_setup_reply(payload)[0] == 0
    rid, _ = setup_inputs(cl, ["external_force_torque"] * 1366)
    assert rid == 0
    assert ctrl.rtde.stats.refused_requests == refused + 2
    assert ctrl.rtde.stats.handler_errors == 0
    assert cl.request(rc.encode_request_protocol_version(2))[1] == b"\x01"  # still served
    assert setup_inputs(other, ["external_force_torque"]) == (1, ["VECTOR6D"])  # not claimed
    cl.close()
    other.close()


def test_a_refused_256th_recipe_claims_nothing(ctrl) -> None:  # noqa: ANN001
    cl, other = rtde(ctrl), rtde(ctrl)
    for i in range(255):
        assert setup_inputs(cl, ["input_int_register_5"])[0] == i + 1
    assert setup_inputs(cl, ["input_int_register_6"]) == (0, ["INT32"])  # no id left
    assert setup_inputs(other, ["input_int_register_6"]) == (1, ["INT32"])  # still free
    cl.close()
    other.close()


class _Hello(ThreadedTcpServer):
    """Says hello, then waits for the peer to go."""

    def _serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        sock.sendall(b"hello\n")
        sock.recv(1)


def test_connections_beyond_the_cap_are_closed_and_counted() -> None:
    srv = _Hello("127.0.0.1", 0)
    srv.max_connections = 3
    srv.start()
    try:
        socks = [socket.create_connection(("127.0.0.1", srv.port), timeout=5.0) for _ in range(5)]
        got = [s.recv(16) for s in socks]
        assert got[:3] == [b"hello\n"] * 3 and got[3:] == [b"", b""]
        assert srv.refused_connections == 2
        for s in socks:
            s.close()
        deadline = time.monotonic() + 3.0
        while len(srv._socks) and time.monotonic() < deadline:
            time.sleep(0.01)
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5.0) as s:
            assert s.recv(16) == b"hello\n"  # room again once they left
    finally:
        srv.stop()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc/self/fd and RLIMIT_NOFILE")
def test_the_listener_survives_running_out_of_file_descriptors() -> None:
    """A subprocess takes every free descriptor, so accept() fails with EMFILE; once
    descriptors are free again, the server must accept and serve (it used to end its accept
    thread on the first failure, leaving a port that takes connections and never answers)."""
    import pathlib
    import subprocess
    import textwrap

    code = textwrap.dedent("""
        import os, resource, socket, time
        from tests.unit.test_rtde_faults import _Hello
        srv = _Hello("127.0.0.1", 0)
        srv.start()
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 64, hard))
        client = socket.socket()  # made now: connecting later takes no descriptor
        client.settimeout(5.0)
        filler = []
        try:
            while True:  # take every descriptor left
                filler.append(os.open(os.devnull, os.O_RDONLY))
        except OSError:
            pass
        client.connect(("127.0.0.1", srv.port))  # the server cannot accept it: EMFILE
        time.sleep(0.3)
        assert srv.accept_errors > 0, "accept never failed: the limit did not bite"
        for fd in filler:
            os.close(fd)
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        assert client.recv(16) == b"hello\\n"  # taken from the backlog once descriptors are free
        client.close()
        srv.stop()
        print("served after", srv.accept_errors, "failed accepts")
    """)
    root = pathlib.Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "served after" in r.stdout


def test_a_slow_stream_comes_at_its_own_rate(ctrl) -> None:  # noqa: ANN001
    """A stream asked for at 2 Hz used to arrive at 10 Hz: the thread that keeps streams
    alive while the controller cycle stalls took it for stale every 0.1 s."""
    cl = rtde(ctrl)
    _, payload = cl.request(rc.encode_setup_outputs(2.0, ["timestamp"]))
    assert rc.decode_setup_reply(payload)[0] == 1
    cl.send(rc.encode_start())
    assert cl.recv() == (P.CONTROL_PACKAGE_START, b"\x01")
    t0 = time.monotonic()
    n = 0
    cl.sock.settimeout(0.2)
    while time.monotonic() - t0 < 2.0:
        try:
            cl.recv_type(P.DATA_PACKAGE)
            n += 1
        except TimeoutError:
            pass
    assert 3 <= n <= 6, f"{n} packages in 2 s at 2 Hz"
    cl.close()
