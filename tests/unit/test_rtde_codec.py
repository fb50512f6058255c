"""RTDE codec against byte sequences recorded from ur_rtde 1.6.5 (shared/specs/rtde.md)."""

from __future__ import annotations

import struct

import pytest

from pdlor.drivers import rtde_codec as rc
from pdlor.errors import ProtocolError


def test_request_protocol_version_bytes() -> None:
    # 'V' with version 2: size 5, type 0x56, 00 02
    assert rc.encode_request_protocol_version(2) == bytes.fromhex("0005560002")
    assert rc.decode_request_protocol_version(bytes.fromhex("0002")) == 2
    assert rc.encode_accepted(rc.PackageType.REQUEST_PROTOCOL_VERSION, True) == bytes.fromhex("00045601")


def test_clear_command_package_bytes() -> None:
    # ur_rtde "clear": recipe 4 = input_int_register_0 only, value 0 -> 00 08 55 04 00000000
    r = rc.Recipe(4, ("input_int_register_0",), ("INT32",))
    pkg = r.pack([0])
    assert pkg == bytes.fromhex("0008550400000000")
    (ptype, payload), = list(rc.PackageReader().feed(pkg))
    assert ptype == rc.PackageType.DATA_PACKAGE
    assert r.unpack(payload) == [0]


def test_movej_package_layout() -> None:
    # recipe 1: I0, D0..D7, I1 -> 76-byte U package: 01 | 00000001 | 8 x f64 | 00000000
    names = ("input_int_register_0",) + tuple(f"input_double_register_{i}" for i in range(8)) + (
        "input_int_register_1",)
    types = ("INT32",) + ("DOUBLE",) * 8 + ("INT32",)
    r = rc.Recipe(1, names, types)
    q = [0.1, -1.5, 1.4, -1.6, -1.57, 0.2]
    pkg = r.pack([1, *q, 1.05, 1.4, 0])
    assert len(pkg) == 76 == r.package_size
    assert pkg[:4] == bytes.fromhex("004c5501")
    assert pkg[4:8] == bytes.fromhex("00000001")
    assert struct.unpack(">8d", pkg[8:72]) == (*q, 1.05, 1.4)
    assert pkg[72:] == bytes.fromhex("00000000")
    assert r.unpack(pkg[3:]) == [1, *q, 1.05, 1.4, 0]


def test_urcontrol_version_roundtrip() -> None:
    v = rc.ControllerVersion(5, 15, 0, 0)
    pkg = rc.encode_urcontrol_version(v)
    assert pkg == bytes.fromhex("0013") + b"v" + bytes.fromhex("00000005" "0000000f" "00000000" "00000000")
    assert rc.decode_urcontrol_version(pkg[3:]) == v
    assert rc.ControllerVersion.parse("5.15") == v
    assert str(v) == "5.15.0.0"


def test_setup_outputs_trailing_comma_and_reply() -> None:
    pkg = rc.encode_package(rc.PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS,
                            struct.pack(">d", 500.0) + b"timestamp,actual_q,")
    (ptype, payload), = list(rc.PackageReader().feed(pkg))
    assert ptype == ord("O")
    freq, names = rc.decode_setup_outputs(payload)
    assert freq == 500.0 and names == ["timestamp", "actual_q"]
    reply = rc.encode_setup_reply(ptype, 1, ["DOUBLE", "VECTOR6D"])
    assert reply == rc.encode_package(ord("O"), b"\x01DOUBLE,VECTOR6D")
    assert rc.decode_setup_reply(reply[3:]) == (1, ["DOUBLE", "VECTOR6D"])


@pytest.mark.parametrize(
    ("name", "type_name"),
    [
        ("timestamp", "DOUBLE"), ("actual_q", "VECTOR6D"), ("actual_TCP_pose", "VECTOR6D"),
        ("actual_tool_accelerometer", "VECTOR3D"), ("payload_cog", "VECTOR3D"),
        ("robot_mode", "INT32"), ("runtime_state", "UINT32"), ("safety_status_bits", "UINT32"),
        ("actual_digital_input_bits", "UINT64"), ("joint_mode", "VECTOR6INT32"),
        ("tool_output_mode", "UINT8"), ("output_bit_register_64", "BOOL"),
        ("output_int_register_47", "INT32"), ("output_double_register_12", "DOUBLE"),
        ("input_int_register_24", "INT32"), ("speed_slider_fraction", "DOUBLE"),
    ],
)
def test_output_type_table(name: str, type_name: str) -> None:
    assert rc.output_field_type(name, rc.ControllerVersion(5, 15)) == type_name


def test_unknown_and_version_gated_fields() -> None:
    v515 = rc.ControllerVersion(5, 15)
    assert rc.output_field_type("no_such_field", v515) is None
    assert rc.output_field_type("output_int_register_48", v515) is None
    assert rc.output_field_type("output_bit_register_63", v515) is None
    assert rc.output_field_type("actual_current_as_torque", v515) is None  # 5.23+
    assert rc.output_field_type("actual_current_as_torque", rc.ControllerVersion(5, 23)) == "VECTOR6D"
    assert rc.output_field_type("ft_raw_wrench", rc.ControllerVersion(5, 8)) is None
    assert rc.output_field_type("ft_raw_wrench", v515) == "VECTOR6D"
    assert rc.output_field_type("payload", rc.ControllerVersion(5, 5, 1)) == "DOUBLE"
    assert rc.output_field_type("payload", rc.ControllerVersion(5, 5, 0)) is None
    assert rc.input_field_type("actual_q") is None
    assert rc.input_field_type("input_double_register_3") == "DOUBLE"
    assert rc.input_field_type("input_bit_register_64") == "BOOL"
    assert rc.input_field_type("external_force_torque") == "VECTOR6D"


def test_all_types_roundtrip() -> None:
    types = tuple(rc.TYPE_FORMATS)
    names = tuple(f"f{i}" for i in range(len(types)))
    r = rc.Recipe(7, names, types)
    values = [True, 200, 2**32 - 1, 2**64 - 1, -5, 3.25, (1.0, 2.0, 3.0), tuple(float(i) for i in range(6)),
              (-1, 2, -3, 4, -5, 6), (1, 2, 3, 4, 5, 6)]
    pkg = r.pack(values)
    assert len(pkg) == 3 + 1 + sum(rc.TYPE_SIZES[t] for t in types)
    back = r.unpack(pkg[3:])
    assert back[0] is True
    assert back == values


def test_reader_splits_partial_and_concatenated_packages() -> None:
    a = rc.encode_request_protocol_version(2)
    b = rc.encode_get_urcontrol_version()
    c = rc.encode_start()
    stream = a + b + c
    reader = rc.PackageReader()
    got = []
    for i in range(0, len(stream), 2):
        got += list(reader.feed(stream[i: i + 2]))
    assert [t for t, _ in got] == [ord("V"), ord("v"), ord("S")]
    assert got[0][1] == b"\x00\x02" and got[1][1] == b"" and reader.pending == 0


def test_reader_rejects_size_below_header() -> None:
    with pytest.raises(ProtocolError):
        list(rc.PackageReader().feed(bytes.fromhex("000255")))


def test_wrong_length_data_package_raises() -> None:
    r = rc.Recipe(2, ("input_int_register_0", "input_double_register_0"), ("INT32", "DOUBLE"))
    with pytest.raises(ProtocolError):
        r.unpack(b"\x02\x00\x00\x00\x01")
    with pytest.raises(ProtocolError):
        rc.Recipe.from_reply(1, ["a", "b"], ["DOUBLE", "IN_USE"])


def test_text_message_v2_roundtrip() -> None:
    pkg = rc.encode_text_message("hello", "ctrl", rc.MessageLevel.WARNING)
    assert pkg == bytes.fromhex("000f4d") + b"\x05hello\x04ctrl\x02"
    m = rc.decode_text_message(pkg[3:])
    assert (m.message, m.source, m.level) == ("hello", "ctrl", rc.MessageLevel.WARNING)
    with pytest.raises(ProtocolError):
        rc.decode_text_message(b"\x09abc")
