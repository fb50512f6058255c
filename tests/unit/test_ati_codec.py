"""ATI NETCANOEM codec against byte sequences written out by hand from the manual's tables
(specs/ati_ft_can.md sections 1-3): big-endian, interleaved gauges, float32 matrix rows."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from pdlor import units
from pdlor.drivers import ati_can_codec as c
from pdlor.errors import ProtocolError


def test_ids_default_block_and_custom_base():
    assert c.can_id(0x20, c.Opcode.READ_SG) == 0x200
    assert c.can_id(0x20, c.Opcode.READ_FIRMWARE) == 0x20F
    assert c.can_id(0x7F, 0xD) == 0x7FD
    assert c.split_id(0x203) == (0x20, 3)
    with pytest.raises(ValueError):
        c.can_id(0x80, 0)
    with pytest.raises(ValueError):
        c.can_id(0x20, 16)


def test_read_sg_answer_bytes_interleaved_big_endian():
    # status 0x8040, gauges sg0..sg5 = 1, -2, 256, -32768, 32767, 0x1234
    first = bytes([0x80, 0x40, 0x00, 0x01, 0x01, 0x00, 0x7F, 0xFF])  # status, sg0, sg2, sg4
    second = bytes([0xFF, 0xFE, 0x80, 0x00, 0x12, 0x34])  # sg1, sg3, sg5
    status, g = c.decode_sg_answer(first, second)
    assert status == 0x8040
    assert g.tolist() == [1, -2, 256, -32768, 32767, 0x1234]
    assert c.encode_sg_answer(0x8040, [1, -2, 256, -32768, 32767, 0x1234]) == (first, second)


def test_read_sg_length_validation():
    with pytest.raises(ProtocolError, match="expected 8"):
        c.decode_sg_first(bytes(7))
    with pytest.raises(ProtocolError, match="expected 6"):
        c.decode_sg_second(bytes(8))


def test_matrix_row_three_frames_of_two_float32():
    row = [1.5, -2.0, 1e4, -0.25, 3.0, 0.0]
    p = c.encode_matrix_row(row)
    assert p[0] == bytes([0x3F, 0xC0, 0, 0, 0xC0, 0x00, 0, 0])  # 1.5, -2.0
    assert p[1] == bytes([0x46, 0x1C, 0x40, 0x00, 0xBE, 0x80, 0, 0])  # 1e4, -0.25
    assert p[2] == bytes([0x40, 0x40, 0, 0, 0, 0, 0, 0])  # 3.0, 0.0
    assert [x for part in p for x in c.decode_matrix_part(part)] == row
    with pytest.raises(ProtocolError):
        c.decode_matrix_part(bytes(4))


def test_requests():
    assert c.encode_read_matrix_request(5) == b"\x05"
    with pytest.raises(ValueError):
        c.encode_read_matrix_request(6)
    assert c.encode_set_active_calibration(15) == b"\x0f"
    with pytest.raises(ValueError):
        c.encode_set_active_calibration(16)
    assert c.encode_read_sg_request() == b""
    assert c.encode_reset_request() == b""
    assert c.encode_set_base_id(0x21) == b"\x21"
    assert c.encode_read_diag_adc_request(2) == b"\x02"
    assert c.REQUEST_DLC[c.Opcode.READ_SG] == 0 and c.RESPONSE_DLC[c.Opcode.READ_SG] == 8


def test_serial_calibration_echo_firmware():
    assert c.decode_serial(b"FT12345\x00") == "FT12345"
    assert c.encode_serial("FT12345") == b"FT12345\x00"
    with pytest.raises(ProtocolError):
        c.decode_serial(b"FT1234")
    assert c.decode_calibration_echo(b"\x03") == 3
    with pytest.raises(ProtocolError):
        c.decode_calibration_echo(b"")
    # firmware 3.8 build 0x0102: major u8, minor u8, build u16 BE
    assert c.decode_firmware(bytes([3, 8, 0x01, 0x02])) == (3, 8, 258)
    assert c.encode_firmware(3, 8, 258) == bytes([3, 8, 1, 2])


def test_counts_per_unit_and_unit_codes():
    data = bytes([0x00, 0x0F, 0x42, 0x40, 0x00, 0x00, 0x03, 0xE8])  # 1 000 000, 1000
    assert c.decode_counts_per_unit(data) == (1_000_000, 1000)
    assert c.encode_counts_per_unit(1_000_000, 1000) == data
    with pytest.raises(ProtocolError, match="> 0"):
        c.decode_counts_per_unit(bytes(8))
    assert c.decode_unit_codes(b"\x01\x01") == (1, 1)
    assert c.force_unit(1).to_si == pytest.approx(4.4482216152605)
    assert c.torque_unit(1).to_si == pytest.approx(0.1129848290276167)
    assert c.torque_unit(4).to_si == units.NMM_TO_NM
    with pytest.raises(ProtocolError, match="unknown ATI force unit"):
        c.force_unit(7)
    with pytest.raises(ProtocolError, match="unknown ATI torque unit"):
        c.torque_unit(0)


def test_diag_adc_and_empty_acks():
    assert c.decode_diag_adc(b"\xff\xfe") == 0xFFFE
    c.decode_empty_ack("set base id", b"")
    with pytest.raises(ProtocolError):
        c.decode_empty_ack("set base id", b"\x00")


def test_baud_codes():
    assert c.baud_code(2_000_000) == 0
    assert c.baud_code(1_000_000) == 1
    assert c.baud_code(500_000) == 3
    assert c.baud_code(250_000) == 7
    assert c.bitrate_of_code(15) == 125_000
    with pytest.raises(ValueError):
        c.baud_code(300_000)


def test_status_names_and_critical_mask():
    s = c.Status.BAD_ACTIVE_CALIBRATION | c.Status.ANY_ERROR
    assert c.status_names(s) == ["BAD_ACTIVE_CALIBRATION", "ANY_ERROR"]
    assert c.status_names(1 << 9) == ["BIT9"]
    assert s & c.CRITICAL_STATUS
    assert not (c.Status.WATCHDOG_RESET | c.Status.CONFIG_INVALID | c.Status.ANY_ERROR) & c.CRITICAL_STATUS


def test_float32_roundtrip_of_arbitrary_matrix_row():
    rng = np.random.default_rng(1)
    row = rng.normal(0, 1e4, 6).astype(np.float32).tolist()
    parts = c.encode_matrix_row(row)
    assert struct.unpack(">ff", parts[1]) == tuple(row[2:4])


def test_a_serial_with_control_characters_or_an_inner_nul_is_refused():
    assert c.decode_serial(b"FT 12345") == "FT 12345"
    assert c.decode_serial(bytes(8)) == ""  # a board without a serial programmed
    for bad in (b"F\x00\x1b[2J\x07\x00", b"FT\x0012345", b"FT\n12345", b"FT\x7f12345"):
        with pytest.raises(ProtocolError, match="printable"):
            c.decode_serial(bad)


def test_request_arguments_must_be_integers_in_range():
    from pdlor.errors import LimitViolation

    for bad in (1.5, 1.0, True, "1", None):
        with pytest.raises(LimitViolation, match="integer"):
            c.encode_read_diag_adc_request(bad)
    assert c.encode_set_base_id(np.int64(0x21)) == b"\x21"
    for bad in (0, -1, 2.0e6, 3_000_000):
        with pytest.raises(LimitViolation):
            c.baud_code(bad)
