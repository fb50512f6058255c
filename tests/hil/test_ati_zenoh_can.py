"""The ``pdlor_zenoh`` python-can interface over real Zenoh on loopback, and the ATI driver
polling ``pdlor sim ati`` running in another process through it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid

import can
import numpy as np
import pytest

from pdlor.drivers.ati_can import AtiCanConfig, AtiCanForceTorque
from pdlor.drivers.zenoh_can import (
    ZenohCanBus,
    decode_frame,
    decode_sample,
    encode_burst,
    encode_frame,
)
from pdlor.errors import DeviceTimeoutError

pytestmark = pytest.mark.hil

WRENCH = [3.0, -4.0, 25.0, 0.2, -0.1, 0.05]


def test_frame_encoding_roundtrip_all_flags():
    m = can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(12)), timestamp=12.5)
    sender, back = decode_frame(encode_frame(m, b"ABCDEFGH", timestamp=12.5))
    assert sender == b"ABCDEFGH"
    assert back.equals(m, timestamp_delta=0.0) and back.is_rx
    r = can.Message(arbitration_id=0x205, is_extended_id=False, is_remote_frame=True, dlc=4)
    _, back = decode_frame(encode_frame(r, bytes(8)))
    assert back.is_remote_frame and back.dlc == 4 and not back.is_extended_id
    with pytest.raises(ValueError):
        decode_frame(b"\x01\x00")
    with pytest.raises(ValueError):
        decode_frame(b"\x09" + encode_frame(r, bytes(8))[1:])


def test_burst_encoding_roundtrip_and_malformed_bursts():
    ms = [can.Message(arbitration_id=0x200 + i, data=bytes([i] * (i + 1)), is_extended_id=False) for i in range(3)]
    frames = [encode_frame(m, b"ABCDEFGH", timestamp=1.0 + i) for i, m in enumerate(ms)]
    out = decode_sample(encode_burst(frames))
    assert [s for s, _ in out] == [b"ABCDEFGH"] * 3
    assert all(b.equals(m, timestamp_delta=None) for (_, b), m in zip(out, ms, strict=True))
    assert [b.timestamp for _, b in out] == [1.0, 2.0, 3.0]
    assert len(decode_sample(frames[0])) == 1  # a plain frame is a sample of one
    burst = encode_burst(frames)
    for bad in (burst[:-1], burst + b"\x00", b"\x02\x00", b"\x02", burst[:2] + b"\x05" + burst[3:]):
        with pytest.raises(ValueError):
            decode_sample(bad)
    with pytest.raises(ValueError):
        encode_burst([])


def test_a_burst_arrives_as_its_frames_in_order_and_a_bad_one_is_counted(tcp_port):
    import zenoh

    ep = f"tcp/127.0.0.1:{tcp_port}"
    ch = uuid.uuid4().hex
    a = can.Bus(interface="pdlor_zenoh", channel=ch, listen=[ep], ignore_config=True)
    b = can.Bus(interface="pdlor_zenoh", channel=ch, connect=[ep], wait_for_peer_s=10.0, ignore_config=True)
    try:
        deadline = time.monotonic() + 10.0
        while not a.peer_connected:
            assert time.monotonic() < deadline, "a never saw b"
            time.sleep(0.005)
        for k in range(10):
            a.send_burst([can.Message(arbitration_id=0x201, data=bytes([k, i]), is_extended_id=False)
                          for i in range(2)])
        got = [b.recv(2.0) for _ in range(20)]
        assert None not in got
        assert [tuple(m.data) for m in got] == [(k, i) for k in range(10) for i in range(2)]
        # a truncated burst on the channel's key is dropped whole and counted (by a: the raw
        # session connects to a's endpoint)
        with zenoh.open(_peer_config(ep)) as s:
            deadline = time.monotonic() + 5.0
            while a.rx_malformed == 0 and time.monotonic() < deadline:  # until routes are up
                s.put(f"pdlor/can/{ch}", encode_burst([encode_frame(got[0], bytes(8))])[:-1])
                time.sleep(0.05)
        assert a.rx_malformed >= 1 and a.recv(0.1) is None
    finally:
        b.shutdown()
        a.shutdown()


def _peer_config(connect: str):  # noqa: ANN202 - zenoh.Config
    from pdlor.transport import zenoh_config

    return zenoh_config(connect=[connect])


def test_two_buses_exchange_frames_and_drop_their_own(tcp_port):
    ep = f"tcp/127.0.0.1:{tcp_port}"
    ch = uuid.uuid4().hex
    a = can.Bus(interface="pdlor_zenoh", channel=ch, listen=[ep], ignore_config=True)
    b = can.Bus(interface="pdlor_zenoh", channel=ch, connect=[ep], wait_for_peer_s=10.0, ignore_config=True)
    try:
        assert isinstance(a, ZenohCanBus)
        deadline = time.monotonic() + 10.0
        while not a.peer_connected:  # b waited for a; now a waits until it can reach b
            assert time.monotonic() < deadline, "a never saw b"
            time.sleep(0.005)
        for i in range(50):
            a.send(can.Message(arbitration_id=0x200 + (i % 16), data=bytes([i]), is_extended_id=False))
        got = [b.recv(2.0) for _ in range(50)]
        assert None not in got
        assert [m.data[0] for m in got] == list(range(50))  # reliable and ordered
        assert all(m.is_rx and m.channel == ch for m in got)
        assert a.recv(0.1) is None  # its own frames did not come back
        b.send(can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False))
        m = a.recv(5.0)
        assert m.arbitration_id == 0x7FF and bytes(m.data) == b"\x01\x02"
    finally:
        b.shutdown()
        b.shutdown()  # idempotent
        a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1))


def test_receive_handler_gets_frames_instead_of_the_queue(tcp_port):
    ep = f"tcp/127.0.0.1:{tcp_port}"
    ch = uuid.uuid4().hex
    a = can.Bus(interface="pdlor_zenoh", channel=ch, listen=[ep], ignore_config=True)
    b = can.Bus(interface="pdlor_zenoh", channel=ch, connect=[ep], wait_for_peer_s=10.0, ignore_config=True)
    got: list[can.Message] = []
    try:
        deadline = time.monotonic() + 10.0
        while not a.peer_connected:
            assert time.monotonic() < deadline, "a never saw b"
            time.sleep(0.005)

        def handler(m: can.Message) -> None:
            if m.data[0] == 13:
                raise RuntimeError("a faulty handler must not kill the bus")
            got.append(m)

        b.set_receive_handler(handler)
        for i in range(20):
            a.send(can.Message(arbitration_id=0x200, data=bytes([i]), is_extended_id=False))
        deadline = time.monotonic() + 5.0
        while len(got) < 19 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert [m.data[0] for m in got] == [i for i in range(20) if i != 13]
        assert b.handler_errors == 1
        assert b.recv(0.1) is None  # handled frames are not queued as well
        b.set_receive_handler(None)
        a.send(can.Message(arbitration_id=0x201, data=b"\x07", is_extended_id=False))
        m = b.recv(5.0)
        assert m is not None and m.arbitration_id == 0x201  # back to queueing
    finally:
        b.shutdown()
        a.shutdown()


def test_busy_poll_receives_in_order_times_out_and_rejects_bad_values(tcp_port):
    ep = f"tcp/127.0.0.1:{tcp_port}"
    ch = uuid.uuid4().hex
    with pytest.raises(can.CanInitializationError, match="busy_poll_s"):
        ZenohCanBus(ch, listen=[ep], busy_poll_s=-1.0)
    a = can.Bus(interface="pdlor_zenoh", channel=ch, listen=[ep], ignore_config=True)
    b = can.Bus(interface="pdlor_zenoh", channel=ch, connect=[ep], wait_for_peer_s=10.0, ignore_config=True,
                busy_poll_s=0.002)
    try:
        deadline = time.monotonic() + 10.0
        while not a.peer_connected:
            assert time.monotonic() < deadline, "a never saw b"
            time.sleep(0.005)
        for i in range(20):
            a.send(can.Message(arbitration_id=0x210, data=bytes([i]), is_extended_id=False))
        got = [b.recv(2.0) for _ in range(20)]
        assert None not in got and [m.data[0] for m in got] == list(range(20))
        for timeout in (0.001, 0.03):  # shorter than the busy poll, and longer (then blocking)
            t0 = time.perf_counter()
            assert b.recv(timeout) is None
            assert time.perf_counter() - t0 >= timeout * 0.9
        assert b.recv(0) is None
    finally:
        b.shutdown()
        a.shutdown()


def test_wait_for_peer_times_out_with_clear_error(tcp_port):
    with pytest.raises(can.CanInitializationError, match="no peer"):
        ZenohCanBus(uuid.uuid4().hex, connect=[f"tcp/127.0.0.1:{tcp_port}"], wait_for_peer_s=0.3)


@pytest.fixture
def sim_process(tcp_port):
    ep = f"tcp/127.0.0.1:{tcp_port}"
    channel = uuid.uuid4().hex
    proc = subprocess.Popen(
        [sys.executable, "-m", "pdlor.cli", "sim", "ati", "--interface", "pdlor_zenoh", "--channel", channel,
         "--listen", ep, "--serial", "HIL0042", "--gauge-offset", "0", "0", "0", "0", "0", "0",
         "--wrench", *map(str, WRENCH)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert json.loads(line)["ready"], line
        yield proc, ep, channel
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.communicate(timeout=10)


def test_driver_polls_simulated_sensor_in_another_process(sim_process):
    proc, ep, channel = sim_process
    cfg = AtiCanConfig(interface="pdlor_zenoh", channel=channel,
                       bus_options={"connect": [ep], "wait_for_peer_s": 10.0, "ignore_config": True},
                       read_timeout_s=0.25, startup_step_timeout_s=1.0)
    d = AtiCanForceTorque(cfg)
    d.configure()
    try:
        assert d.calibration.serial == "HIL0042"
        tol = np.abs(d.matrix_si).sum(axis=1)  # one gauge count
        for _ in range(200):
            w = d.read()
            assert np.all(np.abs(w.as_array() - WRENCH) <= tol)
        assert d.timeouts == 0 and d.frames_wrong_length == 0
        proc.terminate()
        proc.wait(timeout=10)
        with pytest.raises(DeviceTimeoutError):
            for _ in range(10):  # the sensor process is gone: the next poll times out
                d.read()
                time.sleep(0.01)
    finally:
        d.shutdown()
    out = proc.stdout.read()
    assert json.loads(out.strip().splitlines()[-1])["polls"] >= 200


def test_receive_own_messages_and_shared_session(tcp_port):
    from pdlor.transport import open_session

    ch = uuid.uuid4().hex
    own = ZenohCanBus(ch, listen=[f"tcp/127.0.0.1:{tcp_port}"], receive_own_messages=True)
    sess = open_session()
    x = ZenohCanBus(ch, session=sess)
    y = ZenohCanBus(ch, session=sess)
    try:
        own.send(can.Message(arbitration_id=0x206, data=b"\x03", is_extended_id=False))
        m = own.recv(2.0)
        assert m is not None and not m.is_rx and bytes(m.data) == b"\x03"
        x.send(can.Message(arbitration_id=0x10, data=b"\x07", is_extended_id=False))
        m = y.recv(5.0)  # two buses on one session still see each other
        assert m is not None and bytes(m.data) == b"\x07"
        assert x.recv(0.1) is None
    finally:
        for b in (own, x, y):
            b.shutdown()
        sess.close()
