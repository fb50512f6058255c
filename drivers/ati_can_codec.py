"""ATI NETCANOEM frame codec, shared by the driver (host side) and the simulated sensor.

Protocol (ATI manual 9610-05-1030, sections 7.2, 7.3 and 10; summary in
``specs/ati_ft_can.md``):

* 11-bit identifiers: ``id = (base_id << 4) | opcode``; base_id is 7 bits (default 0x20, so the
  sensor occupies 0x200-0x20F). Requests and their answers use the same id; multi-frame answers
  continue on the following opcodes (Read SG on op 0 and 1, matrix rows on ops 2, 3, 4).
* All multi-byte values are big-endian.
* The board sends raw strain-gauge counts; the host computes ``counts = M (sg - bias)`` and
  divides by counts-per-force / counts-per-torque, in the units named by the unit codes.

This module only turns values into payload bytes and back. It knows nothing about buses or
timing; every decoder validates the payload length and raises
:class:`~pdlor.errors.ProtocolError` on a mismatch. Requests and answers that share an id are
told apart by their length (:data:`REQUEST_DLC`, :data:`RESPONSE_DLC`), except Set Active
Calibration, whose request and echo are byte-identical: an endpoint must not receive its own
frames.
"""

from __future__ import annotations

import enum
import numbers
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pdlor import units
from pdlor.errors import LimitViolation, ProtocolError

DEFAULT_BASE_ID = 0x20
"""Factory base id (SW2-1 ON restores it): the sensor answers on 0x200-0x20F."""
MAX_BASE_ID = 0x7F
DEFAULT_BITRATE = 250_000
"""Factory bit rate in bit/s."""
N_GAUGES = 6
N_CAL_SLOTS = 16
GAUGE_MAX = 32767
GAUGE_MIN = -32768
LEGACY_COUNTS_PER_UNIT = 1_000_000
"""Counts per force and per torque to use when the firmware is older than 3.7 (ATI section 10)."""
FIRMWARE_COUNTS_PER_UNIT = (3, 7)
"""First firmware that answers Read Counts Per Unit and Read Unit Codes."""
FIRMWARE_DIAG_ADC = (3, 8)
"""First firmware that answers Read Diagnostic ADC Voltage."""


class Opcode(enum.IntEnum):
    """Low 4 bits of the CAN id."""

    READ_SG = 0x0
    READ_SG_2 = 0x1  # second answer frame of READ_SG only
    READ_MATRIX = 0x2
    READ_MATRIX_2 = 0x3  # answer-only continuation
    READ_MATRIX_3 = 0x4  # answer-only continuation
    READ_SERIAL = 0x5
    SET_ACTIVE_CALIBRATION = 0x6
    READ_COUNTS_PER_UNIT = 0x7
    READ_UNIT_CODES = 0x8
    READ_DIAG_ADC = 0x9
    RESET = 0xC
    SET_BASE_ID = 0xD
    SET_BAUD = 0xE
    READ_FIRMWARE = 0xF


REQUEST_DLC: dict[Opcode, int] = {
    Opcode.READ_SG: 0,
    Opcode.READ_MATRIX: 1,
    Opcode.READ_SERIAL: 0,
    Opcode.SET_ACTIVE_CALIBRATION: 1,
    Opcode.READ_COUNTS_PER_UNIT: 0,
    Opcode.READ_UNIT_CODES: 0,
    Opcode.READ_DIAG_ADC: 1,
    Opcode.RESET: 0,
    Opcode.SET_BASE_ID: 1,
    Opcode.SET_BAUD: 1,
    Opcode.READ_FIRMWARE: 0,
}
"""Payload length of each request (ops 1, 3, 4 are never requested)."""

RESPONSE_DLC: dict[Opcode, int] = {
    Opcode.READ_SG: 8,
    Opcode.READ_SG_2: 6,
    Opcode.READ_MATRIX: 8,
    Opcode.READ_MATRIX_2: 8,
    Opcode.READ_MATRIX_3: 8,
    Opcode.READ_SERIAL: 8,
    Opcode.SET_ACTIVE_CALIBRATION: 1,
    Opcode.READ_COUNTS_PER_UNIT: 8,
    Opcode.READ_UNIT_CODES: 2,
    Opcode.READ_DIAG_ADC: 2,
    Opcode.SET_BASE_ID: 0,
    Opcode.SET_BAUD: 0,
    Opcode.READ_FIRMWARE: 4,
}
"""Payload length of each answer frame, by the id (opcode) it arrives on. Reset has none."""


class Status(enum.IntFlag):
    """Status word, first two bytes of the first Read SG answer (ATI Table 4.3)."""

    WATCHDOG_RESET = 1 << 0
    DAC_ADC_TOO_HIGH = 1 << 1
    DAC_ADC_TOO_LOW = 1 << 2
    ARTIFICIAL_GROUND = 1 << 3
    SUPPLY_HIGH = 1 << 4
    SUPPLY_LOW = 1 << 5
    BAD_ACTIVE_CALIBRATION = 1 << 6
    EEPROM_FAILURE = 1 << 7
    CONFIG_INVALID = 1 << 8
    TEMPERATURE_HIGH = 1 << 11
    TEMPERATURE_LOW = 1 << 12
    CAN_BUS_ERROR = 1 << 14
    ANY_ERROR = 1 << 15


CRITICAL_STATUS = (
    Status.DAC_ADC_TOO_HIGH
    | Status.DAC_ADC_TOO_LOW
    | Status.ARTIFICIAL_GROUND
    | Status.SUPPLY_HIGH
    | Status.SUPPLY_LOW
    | Status.BAD_ACTIVE_CALIBRATION
    | Status.EEPROM_FAILURE
    | Status.TEMPERATURE_HIGH
    | Status.TEMPERATURE_LOW
    | Status.CAN_BUS_ERROR
)
"""Bits after which the gauge data must not be used. ATI marks 1-7, 11, 12 critical; CAN bus
error (14) is added because samples may be stale or lost. Watchdog reset (0), invalid stored
configuration (8) and the summary bit (15) alone are warnings."""


def status_names(status: int) -> list[str]:
    """Names of the set bits of ``status`` (reserved bits as ``BIT<n>``)."""
    out = []
    for bit in range(16):
        if status & (1 << bit):
            try:
                out.append(Status(1 << bit).name or f"BIT{bit}")
            except ValueError:
                out.append(f"BIT{bit}")
    return out


@dataclass(frozen=True)
class UnitCode:
    code: int
    name: str
    to_si: float
    """Multiply a value in this unit by ``to_si`` to get N or N*m."""


FORCE_UNITS: dict[int, UnitCode] = {
    1: UnitCode(1, "lbf", units.LBF_TO_N),
    2: UnitCode(2, "N", 1.0),
    3: UnitCode(3, "klbf", units.KLBF_TO_N),
    4: UnitCode(4, "kN", units.KN_TO_N),
    5: UnitCode(5, "kgf", units.KGF_TO_N),
    6: UnitCode(6, "gf", units.GF_TO_N),
}
"""Force unit codes of opcode 0x8 (ATI numbering)."""

TORQUE_UNITS: dict[int, UnitCode] = {
    1: UnitCode(1, "lbf-in", units.LBFIN_TO_NM),
    2: UnitCode(2, "lbf-ft", units.LBFFT_TO_NM),
    3: UnitCode(3, "N-m", 1.0),
    4: UnitCode(4, "N-mm", units.NMM_TO_NM),
    5: UnitCode(5, "kgf-cm", units.KGFCM_TO_NM),
    6: UnitCode(6, "kN-m", units.KNM_TO_NM),
}
"""Torque unit codes of opcode 0x8 (ATI numbering)."""


def force_unit(code: int) -> UnitCode:
    """The force unit for ``code``; unknown codes raise ProtocolError (never guessed)."""
    try:
        return FORCE_UNITS[code]
    except KeyError:
        raise ProtocolError(f"unknown ATI force unit code {code} (known: {sorted(FORCE_UNITS)})") from None


def torque_unit(code: int) -> UnitCode:
    """The torque unit for ``code``; unknown codes raise ProtocolError (never guessed)."""
    try:
        return TORQUE_UNITS[code]
    except KeyError:
        raise ProtocolError(f"unknown ATI torque unit code {code} (known: {sorted(TORQUE_UNITS)})") from None


# ----------------------------------------------------------------------------- ids


def can_id(base_id: int, opcode: int) -> int:
    """The 11-bit CAN id of ``opcode`` for a sensor on ``base_id``."""
    if not 0 <= base_id <= MAX_BASE_ID:
        raise ValueError(f"base_id must be 0..0x7F, got {base_id:#x}")
    if not 0 <= opcode <= 0xF:
        raise ValueError(f"opcode must be 0..15, got {opcode}")
    return (base_id << 4) | opcode


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(base_id, opcode)`` of an 11-bit id."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"not an 11-bit id: {arbitration_id:#x}")
    return arbitration_id >> 4, arbitration_id & 0xF


def _check_len(what: str, data: bytes | bytearray, n: int) -> None:
    if len(data) != n:
        raise ProtocolError(f"ATI {what}: expected {n} data bytes, got {len(data)}: {bytes(data).hex()}")


def _check_u8(what: str, value: int, lo: int, hi: int) -> int:
    """``value`` as an int in ``lo..hi``; anything else (a float, a bool, out of range) raises
    LimitViolation (a ValueError): an argument is never truncated into another request."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise LimitViolation(f"ATI {what}: must be an integer, got {value!r}")
    v = int(value)
    if not lo <= v <= hi:
        raise LimitViolation(f"ATI {what}: {value} outside {lo}..{hi}")
    return v


# ----------------------------------------------------------------------------- requests
# (host -> sensor). Each returns the payload; the id is can_id(base, op).


def encode_read_sg_request() -> bytes:
    return b""


def encode_read_matrix_request(axis: int) -> bytes:
    """Request row ``axis`` (0 Fx, 1 Fy, 2 Fz, 3 Tx, 4 Ty, 5 Tz) of the active matrix."""
    return bytes([_check_u8("matrix axis", axis, 0, 5)])


def encode_read_serial_request() -> bytes:
    return b""


def encode_set_active_calibration(slot: int) -> bytes:
    """Select calibration ``slot`` (0..15). The sensor echoes the same single byte."""
    return bytes([_check_u8("calibration slot", slot, 0, N_CAL_SLOTS - 1)])


def encode_read_counts_per_unit_request() -> bytes:
    return b""


def encode_read_unit_codes_request() -> bytes:
    return b""


def encode_read_diag_adc_request(index: int) -> bytes:
    """Request diagnostic ADC ``index`` (0 MID_VSG, 2 thermistor, 3 power, 4 DAC, 5 ground)."""
    return bytes([_check_u8("diagnostic ADC index", index, 0, 5)])


def encode_reset_request() -> bytes:
    return b""


def encode_set_base_id(base_id: int) -> bytes:
    """New base id (7 bits, right-justified); effective at the next power-up."""
    return bytes([_check_u8("base id", base_id, 0, MAX_BASE_ID)])


def baud_code(bitrate: int) -> int:
    """Divisor code d for ``bitrate`` = 2 Mbit/s / (d + 1); non-exact rates raise LimitViolation."""
    if not isinstance(bitrate, numbers.Integral) or isinstance(bitrate, bool) or bitrate <= 0:
        raise LimitViolation(f"bit rate must be a positive integer (bit/s), got {bitrate!r}")
    d, rem = divmod(2_000_000, int(bitrate))
    if rem or not 1 <= d <= 256:
        raise LimitViolation(f"bit rate {bitrate} is not 2 Mbit/s divided by an integer 1..256")
    return d - 1


def bitrate_of_code(code: int) -> int:
    """Bit rate (bit/s) selected by divisor code ``code``."""
    return 2_000_000 // (_check_u8("baud code", code, 0, 255) + 1)


def encode_set_baud(code: int) -> bytes:
    """Baud divisor code (see :func:`baud_code`); effective at the next power-up."""
    return bytes([_check_u8("baud code", code, 0, 255)])


def encode_read_firmware_request() -> bytes:
    return b""


def decode_u8_request(what: str, data: bytes | bytearray) -> int:
    """The single argument byte of a 1-byte request (matrix axis, slot, ADC index, base, baud)."""
    _check_len(what, data, 1)
    return data[0]


# ----------------------------------------------------------------------------- answers
# (sensor -> host): encoders for the simulator, decoders for the driver.

_SG_A = struct.Struct(">Hhhh")
_SG_B = struct.Struct(">hhh")
_F2 = struct.Struct(">ff")
_CPU = struct.Struct(">II")
_FW = struct.Struct(">BBH")
_U16 = struct.Struct(">H")


def encode_sg_answer(status: int, gauges: Sequence[int]) -> tuple[bytes, bytes]:
    """The two Read SG answer payloads: ``(B+0: status, sg0, sg2, sg4; B+1: sg1, sg3, sg5)``.
    Gauges must already be clipped to the 16-bit range."""
    g = [int(x) for x in gauges]
    if len(g) != N_GAUGES:
        raise ValueError(f"need 6 gauges, got {len(g)}")
    return _SG_A.pack(int(status) & 0xFFFF, g[0], g[2], g[4]), _SG_B.pack(g[1], g[3], g[5])


def decode_sg_first(data: bytes | bytearray) -> tuple[int, int, int, int]:
    """``(status, sg0, sg2, sg4)`` from the B+0 answer."""
    _check_len("Read SG answer 1", data, 8)
    return _SG_A.unpack(data)


def decode_sg_second(data: bytes | bytearray) -> tuple[int, int, int]:
    """``(sg1, sg3, sg5)`` from the B+1 answer."""
    _check_len("Read SG answer 2", data, 6)
    return _SG_B.unpack(data)


def decode_sg_answer(first: bytes | bytearray, second: bytes | bytearray) -> tuple[int, np.ndarray]:
    """``(status, gauges sg0..sg5 as int array)`` from both answers."""
    status, g0, g2, g4 = decode_sg_first(first)
    g1, g3, g5 = decode_sg_second(second)
    return status, np.array([g0, g1, g2, g3, g4, g5], dtype=np.int64)


def encode_matrix_row(row: Sequence[float]) -> tuple[bytes, bytes, bytes]:
    """Three answer payloads (B+2, B+3, B+4) holding the coefficients of gauges (0,1), (2,3),
    (4,5) of one matrix row as float32."""
    r = [float(x) for x in row]
    if len(r) != N_GAUGES:
        raise ValueError(f"a matrix row has 6 coefficients, got {len(r)}")
    return _F2.pack(r[0], r[1]), _F2.pack(r[2], r[3]), _F2.pack(r[4], r[5])


def decode_matrix_part(data: bytes | bytearray) -> tuple[float, float]:
    """Two float32 coefficients from one matrix answer frame."""
    _check_len("matrix row answer", data, 8)
    return _F2.unpack(data)


def encode_serial(serial: str) -> bytes:
    """8 ASCII bytes, NUL padded."""
    b = serial.encode("ascii")
    if len(b) > 8:
        raise ValueError(f"serial {serial!r} longer than 8 characters")
    return b.ljust(8, b"\0")


def decode_serial(data: bytes | bytearray) -> str:
    """The serial: printable ASCII, NUL (or space) padded at the end; control characters, or a
    NUL before the last character, are refused (they end up in logs and in the info reply)."""
    _check_len("serial answer", data, 8)
    b = bytes(data).rstrip(b"\0 ")
    if not all(0x20 <= c <= 0x7E for c in b):
        raise ProtocolError(f"ATI serial answer is not printable ASCII: {bytes(data).hex()}")
    return b.decode("ascii")


def encode_calibration_echo(slot: int) -> bytes:
    return encode_set_active_calibration(slot)


def decode_calibration_echo(data: bytes | bytearray) -> int:
    _check_len("set-calibration echo", data, 1)
    return data[0]


def encode_counts_per_unit(counts_per_force: int, counts_per_torque: int) -> bytes:
    return _CPU.pack(int(counts_per_force), int(counts_per_torque))


def decode_counts_per_unit(data: bytes | bytearray) -> tuple[int, int]:
    """``(counts per force unit, counts per torque unit)``, read as unsigned 32-bit; zero is
    refused (a division by it would be meaningless)."""
    _check_len("counts-per-unit answer", data, 8)
    cpf, cpt = _CPU.unpack(data)
    if cpf == 0 or cpt == 0:
        raise ProtocolError(f"ATI counts per unit must be > 0, got CpF={cpf} CpT={cpt}")
    return cpf, cpt


def encode_unit_codes(force_code: int, torque_code: int) -> bytes:
    return bytes([force_code & 0xFF, torque_code & 0xFF])


def decode_unit_codes(data: bytes | bytearray) -> tuple[int, int]:
    """``(force unit code, torque unit code)``, not yet validated (see :func:`force_unit`)."""
    _check_len("unit-codes answer", data, 2)
    return data[0], data[1]


def encode_diag_adc(raw: int) -> bytes:
    return _U16.pack(int(raw) & 0xFFFF)


def decode_diag_adc(data: bytes | bytearray) -> int:
    """Raw ADC reading (unsigned 16-bit)."""
    _check_len("diagnostic ADC answer", data, 2)
    return _U16.unpack(data)[0]


def encode_empty_ack() -> bytes:
    """Answer to Set Base ID and Set Baud: a frame with no data."""
    return b""


def decode_empty_ack(what: str, data: bytes | bytearray) -> None:
    _check_len(what, data, 0)


def encode_firmware(major: int, minor: int, build: int) -> bytes:
    return _FW.pack(major, minor, build)


def decode_firmware(data: bytes | bytearray) -> tuple[int, int, int]:
    """``(major, minor, build)``."""
    _check_len("firmware answer", data, 4)
    return _FW.unpack(data)
