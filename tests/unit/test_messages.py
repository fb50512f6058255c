"""The wire schema: every message round-trips byte for byte, every malformed payload is
refused with a ProtocolError, and the key space is defined once and consistently."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from pdlor import messages as m
from pdlor.errors import ConfigError, ProtocolError


def _examples() -> list[m.Message]:
    pose = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0])
    arm = m.ArmStateMsg(np.arange(6) * 0.1, np.arange(6) * -0.01, pose, 123456789, 7, 3, 1,
                        m.STATUS_PROTECTIVE_STOP | m.STATUS_MOVING, 12.5, 77)
    wr = m.WrenchMsg(np.arange(6) + 0.5, np.arange(6) - 0.5, "ft_sensor", "flange", 12.5, 78, 2)
    safety = m.SafetyStatusMsg(m.SafetyRule.FORCE_LIMIT, m.STATUS_PROTECTIVE_STOP, 3, True, 2, "force 120 N", 1.0, 5)
    return [
        arm, wr, safety,
        m.SafetyStatusMsg(m.SafetyRule.WATCHDOG, 0, 1, False, 0, "watchdog", 2.0, 6, event=True),
        m.ImageMsg(m.ImageKind.COLOR, np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3), 9, 1, stamp_s=3.0),
        m.ImageMsg(m.ImageKind.DEPTH, np.linspace(0, 2, 20, dtype=np.float32).reshape(4, 5), 9, stamp_s=3.0),
        m.CameraIntrinsicsMsg(640, 480, 615.0, 616.0, 319.5, 239.5, (0.1, 0.0, 0.0, 0.0, 0.01)),
        m.ServoJoint(np.linspace(-1, 1, 6), 1.0, 1),
        m.MoveJoint(np.zeros(6), 0.5, 1.0, 1.0, 2),
        m.MovePose(pose, 0.1, 0.5),
        m.Stop(3.0),
        m.Stiffness(np.full(6, 0.25)),
        m.TargetPose(pose),
        m.PoseOffset(np.array([0.001, 0, 0, 0, 0, 0.01])),
        m.SelectController(m.ControllerMode.ADMITTANCE),
        m.ResetProtectiveStop(),
        m.EmergencyStop("operator pressed the button"),
        m.CommandAck(int(m.MsgType.MOVE_POSE), False, 42, "unreachable"),
        m.StepRequest(50, m.ServoJoint(np.zeros(6)), flags=m.FLAG_RENDER),
        m.StepRequest(1),
        m.StepRequest(10**6, timeout_s=30.0, client_id=2**64 - 1),
        m.ResetRequest(0, client_id=0x1234),
        m.ResetRequest(2, np.zeros(6), pose),
        m.StepReply(arm, wr, safety, 12.5),
        m.ErrorReply(m.ErrorCode.WRONG_CLOCK_MODE, "realtime"),
        m.InfoReply({"robot_id": "ur10", "rates": [500, 30]}),
    ]


@pytest.mark.parametrize("msg", _examples(), ids=lambda x: type(x).__name__)
def test_round_trip_is_byte_exact(msg: m.Message) -> None:
    b = msg.encode()
    assert b[:4] == m.MAGIC and b[4] == m.SCHEMA_VERSION
    h = m.decode_header(b)
    assert h.body_len == len(b) - m.HEADER_SIZE
    back = m.decode(b)
    assert type(back) is type(msg)
    assert back.encode() == b
    assert back.stamp_s == msg.stamp_s and back.seq == msg.seq


@pytest.mark.parametrize("msg", _examples(), ids=lambda x: type(x).__name__)
def test_a_decoded_message_equals_the_sent_one_and_a_changed_one_does_not(msg: m.Message) -> None:
    import dataclasses

    back = m.decode(msg.encode())
    assert back == msg and not (back != msg)  # arrays inside used to raise ValueError here
    changed = dataclasses.replace(msg, seq=msg.seq + 1)
    assert changed != msg and not (changed == msg)
    assert msg != "not a message"


def test_messages_with_arrays_compare_arrays_by_value_and_shape() -> None:
    a = m.MoveJoint(np.zeros(6))
    assert a == m.MoveJoint(np.zeros(6)) and a != m.MoveJoint(np.full(6, 1e-9))
    assert m.ServoJoint(np.zeros(6)) != m.Stiffness(np.zeros(6))  # same fields, other command
    color = np.zeros((4, 5, 3), dtype=np.uint8)
    img = m.ImageMsg(m.ImageKind.COLOR, color, 1)
    assert img != m.ImageMsg(m.ImageKind.COLOR, color.reshape(5, 4, 3), 1)
    nan = m.Stiffness(np.array([np.nan, 0, 0, 0, 0, 0]))  # built locally: the wire refuses NaN
    assert nan != nan  # as float NaN
    with pytest.raises(TypeError):
        hash(a)  # mutable arrays: unhashable, as before
    assert hash(m.Stop(1.0)) == hash(m.Stop(1.0))  # messages without arrays stay hashable


def test_arm_state_fields_survive() -> None:
    arm = _examples()[0]
    back = m.decode(arm.encode())
    assert isinstance(back, m.ArmStateMsg)
    np.testing.assert_array_equal(back.q_rad, arm.q_rad)
    np.testing.assert_array_equal(back.tcp_pose_b, arm.tcp_pose_b)
    assert back.tick == 123456789 and back.safety_mode == 3 and back.protective_stop and not back.emergency_stop
    assert len(arm.encode()) == 24 + 164


def test_image_payload_is_raw_pixels() -> None:
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    b = m.ImageMsg(m.ImageKind.COLOR, img, 3).encode()
    assert len(b) == m.HEADER_SIZE + 24 + img.nbytes
    assert b[-img.nbytes:] == img.tobytes()
    back = m.decode(b)
    np.testing.assert_array_equal(back.data, img)


# ----------------------------------------------------------------------------- malformed

def _cases() -> list[tuple[str, bytes]]:
    good = m.ServoJoint(np.zeros(6)).encode()
    nan = m.encode_header(m.MsgType.SERVO_JOINT, 48) + struct.pack("<6d", 0, 0, float("nan"), 0, 0, 0)
    inf = m.encode_header(m.MsgType.MOVE_JOINT, 64) + struct.pack("<8d", 0, 0, 0, 0, 0, float("inf"), 1, 1)
    return [
        ("empty", b""),
        ("truncated header", good[:10]),
        ("truncated body", good[:-1]),
        ("wrong magic", b"XXXX" + good[4:]),
        ("wrong version", good[:4] + bytes([m.SCHEMA_VERSION + 1]) + good[5:]),
        ("unknown type", good[:5] + bytes([200]) + good[6:]),
        ("trailing bytes", good + b"\x00"),
        ("NaN", nan),
        ("inf", inf),
        ("short body for type", m.encode_header(m.MsgType.SERVO_JOINT, 8) + struct.pack("<d", 0.0)),
        ("zero speed", m.encode_header(m.MsgType.MOVE_JOINT, 64) + struct.pack("<8d", 0, 0, 0, 0, 0, 0, 0, 1)),
        ("bad controller code", m.encode_header(m.MsgType.SELECT_CONTROLLER, 1) + b"\x09"),
        ("reset with body", m.encode_header(m.MsgType.RESET_PROTECTIVE_STOP, 1) + b"\x00"),
        ("estop not utf-8", m.encode_header(m.MsgType.EMERGENCY_STOP, 2) + b"\xff\xfe"),
        ("zero quaternion", m.encode_header(m.MsgType.MOVE_POSE, 72) + struct.pack("<9d", 0, 0, 0, 0, 0, 0, 0, 1, 1)),
        ("step zero ticks", m.encode_header(m.MsgType.STEP_REQUEST, 4) + struct.pack("<I", 0)),
        ("step embeds a state", m.encode_header(m.MsgType.STEP_REQUEST, 4 + 188) + struct.pack("<I", 1)
         + _examples()[0].encode()),
        ("image size mismatch", m.encode_header(m.MsgType.IMAGE, 24 + 5)
         + struct.pack("<BBBB3III", 0, 1, 3, 7, 2, 2, 3, 0, 0) + b"\x00" * 5),
        ("image unknown dtype", m.encode_header(m.MsgType.IMAGE, 24)
         + struct.pack("<BBBB3III", 0, 9, 2, 7, 0, 0, 1, 0, 0)),
        ("info not json", m.encode_header(m.MsgType.INFO, 3) + b"{x}"),
    ]


@pytest.mark.parametrize("name,payload", _cases(), ids=[c[0] for c in _cases()])
def test_malformed_payload_raises_protocol_error(name: str, payload: bytes) -> None:
    with pytest.raises(ProtocolError) as e:
        m.decode(payload)
    assert str(e.value)  # a reason is given


def test_decode_enforces_the_expected_type() -> None:
    b = m.Stop(1.0).encode()
    with pytest.raises(ProtocolError, match="STOP"):
        m.decode(b, m.MsgType.SERVO_JOINT)
    assert isinstance(m.decode(b, (m.MsgType.SERVO_JOINT, m.MsgType.STOP)), m.Stop)


def test_every_truncation_of_every_message_is_refused() -> None:
    for msg in _examples():
        b = msg.encode()
        for n in range(len(b)):
            with pytest.raises(ProtocolError):
                m.decode(b[:n])


def test_constructor_rejects_wrong_length() -> None:
    with pytest.raises(ProtocolError):
        m.ServoJoint(np.zeros(5))
    with pytest.raises(ProtocolError):
        m.ImageMsg(0, np.zeros((2, 2), dtype=np.int64)).encode()


# ----------------------------------------------------------------------------- key space

def test_key_space_is_complete_and_unique() -> None:
    k = m.keys("ur10_left")
    all_keys = [row["key"] for row in k.table()]
    assert len(all_keys) == len(set(all_keys)) == len(m.KEY_TABLE)
    assert all(key.startswith("pdlor/ur10_left/") for key in all_keys)
    assert k.arm_state == "pdlor/ur10_left/state/arm"
    # every command message type has exactly one key, and the key maps back to it
    for t in set(m.COMMAND_KEY_TYPES.values()):
        key = k.command_key(t)
        assert k.command_type_of(key) == t
        assert key in all_keys
    assert k.command_type_of("pdlor/ur10_left/state/arm") is None
    assert k.command_type_of("pdlor/other/cmd/stop") is None


def test_a_client_token_key_names_its_client_and_nothing_else_does() -> None:
    k = m.keys("ur10_left")
    key = k.client_token(0xAB)
    assert key == "pdlor/ur10_left/clients/00000000000000ab" and k.client_id_of(key) == 0xAB
    assert k.client_id_of(k.client_token(2**64 - 1)) == 2**64 - 1
    for other in ("pdlor/ur10_left/clients/xyz", "pdlor/ur10_left/clients/00000000000000000",
                  "pdlor/other/clients/00000000000000ab", "pdlor/ur10_left/clients/0000000000000000",
                  k.alive):
        assert k.client_id_of(other) is None, other
    for bad in (0, -1, 2**64, True, 1.0):
        with pytest.raises(ConfigError):
            k.client_token(bad)


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "with space", "é", "a" * 65])
def test_robot_id_is_validated(bad: str) -> None:
    with pytest.raises(ValueError):
        m.keys(bad)


def test_frames_have_codes() -> None:
    for f in m.FRAMES:
        assert m.frame_name(m.frame_code(f)) == f
    with pytest.raises(ProtocolError):
        m.frame_code("nowhere")


def test_the_readme_documents_every_key_and_every_message_type() -> None:
    """The README's key-space and payload tables are the wire's reference for client authors
    in other languages: a key or a type the schema defines and they lack is a gap."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    rows = {line.split("|")[1].strip() for line in readme.splitlines() if line.startswith("| `")}
    missing_keys = [s.suffix for s in m.KEY_TABLE if f"`{s.suffix}`" not in rows]
    missing_types = [t.name for t in m.MsgType
                     if not any(r.startswith(f"`{t.name}` ({int(t)})") or f"`{t.name}` ({int(t)})" in r for r in rows)]
    assert not missing_keys, missing_keys
    assert not missing_types, missing_types


# ---------------------------------------------------------------- found by fuzzing (2026-12-15)


def test_a_step_nested_in_steps_is_refused_at_the_first_level():
    """Each level used to be decoded before its type was checked: 500 levels (14 kB) raised
    RecursionError instead of ProtocolError, and the daemon logged 3000-line tracebacks."""
    b = m.Stop(1.0).encode()
    for _ in range(500):
        b = m.encode_header(m.MsgType.STEP_REQUEST, len(b) + 20) + struct.pack("<IdQ", 1, 0.0, 0) + b
    with pytest.raises(ProtocolError, match="STEP_REQUEST is not a command"):
        m.decode(b)
    reply = m.encode_header(m.MsgType.STEP_REPLY, len(b)) + b
    with pytest.raises(ProtocolError, match="expected arm state"):
        m.decode(reply)


def test_a_step_request_carries_its_timeout_and_refuses_one_that_is_not_a_wait():
    """The daemon stops a step at its request's timeout; NaN would never stop it, a negative
    or over-a-day one is no client's wait."""
    assert m.decode(m.StepRequest(7, m.Stop(1.0), timeout_s=2.5).encode()).timeout_s == 2.5
    assert m.decode(m.StepRequest(7).encode()).timeout_s == 0.0  # 0: no deadline
    good = m.StepRequest(7, timeout_s=1.0).encode()
    for bad in (float("nan"), float("inf"), -1.0, m.MAX_STEP_TIMEOUT_S * 2):
        with pytest.raises(ProtocolError, match="timeout_s"):
            m.StepRequest(7, timeout_s=bad).encode()
        raw = good[:m.HEADER_SIZE] + struct.pack("<IdQ", 7, bad, 5)
        with pytest.raises(ProtocolError, match="timeout_s"):
            m.decode(raw)


def test_info_json_that_could_not_be_encoded_again_is_refused():
    for body in (b"[" * 100000, b'{"a":NaN}', b'{"a":Infinity}', b'{"a":1e999}', b'{"a":-Infinity}'):
        with pytest.raises(ProtocolError, match="info"):
            m.decode(m.encode_header(m.MsgType.INFO, len(body)) + body)
    ok = m.InfoReply({"a": 1.5, "b": [1, 2]}).encode()
    assert m.decode(ok).encode() == ok


def test_an_overflowing_reset_quaternion_and_non_finite_stamps_are_malformed():
    req = m.ResetRequest(2, np.zeros(6), np.array([0.4, 0.0, 0.3, 1e200, 1e200, 1e200, 1e200]))
    with pytest.raises(ProtocolError, match="quaternion norm"):
        m.decode(req.encode())
    for stamp in (float("inf"), float("-inf"), float("nan")):
        with pytest.raises(ProtocolError, match="stamp"):
            m.decode(m.Stop(1.0, stamp_s=stamp).encode())
    assert m.decode(m.Stop(1.0, stamp_s=1e308).encode()).stamp_s == 1e308  # large is fine


def test_boolean_bytes_other_than_0_and_1_are_malformed():
    for msg, where in ((m.SafetyStatusMsg(m.SafetyRule.NONE, 0, 0, True, 0, "x"), "latched"),
                       (m.CommandAck(int(m.MsgType.STOP), True, 3, "ok"), "accepted")):
        b = bytearray(msg.encode())
        body = m.HEADER_SIZE
        i = body + (3 if where == "latched" else 1)  # <B B B B I> / <B B I>: the flag's offset
        assert b[i] == 1
        b[i] = 2
        with pytest.raises(ProtocolError, match=where):
            m.decode(bytes(b))


def test_images_must_have_the_layout_of_their_kind():
    with pytest.raises(ProtocolError, match="depth must be float32"):
        m.ImageMsg(m.ImageKind.DEPTH, np.zeros((4, 5), dtype=np.uint8)).encode()
    good = bytearray(m.ImageMsg(m.ImageKind.DEPTH, np.zeros((4, 5), dtype=np.float32)).encode())
    good[m.HEADER_SIZE] = m.ImageKind.COLOR  # a float32 HxW image announced as colour
    with pytest.raises(ProtocolError, match="colour must be uint8"):
        m.decode(bytes(good))


def test_control_characters_in_reasons_cannot_forge_log_lines():
    forged = "x\n2026-12-15 00:00:00,000 ERROR pdlor.daemon: FORGED\r\x10\u2028"
    got = m.decode(m.EmergencyStop(forged).encode()).reason
    assert "\n" not in got and "\r" not in got and "\x10" not in got and "\u2028" not in got
    assert got == "x\\x0a2026-12-15 00:00:00,000 ERROR pdlor.daemon: FORGED\\x0d\\x10\\u2028"


def test_non_bytes_input_is_a_protocol_error_everywhere():
    for bad in (None, "PDLR", 5):
        with pytest.raises(ProtocolError):
            m.decode_from(bad)  # type: ignore[arg-type]
        assert m.peek_type(bad) is None  # type: ignore[arg-type]
