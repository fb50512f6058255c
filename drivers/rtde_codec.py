"""Universal Robots RTDE protocol, version 2: framing, requests and replies, recipes.

One codec for both sides: the simulated controller (:mod:`pdlor.sim_hardware.rtde_server`)
decodes requests and encodes replies and data packages with it; tests and tools can speak the
client side with the same functions.

Wire format (all big-endian, floats IEEE-754 float64)::

    package  = uint16 size (whole package, header included) | uint8 type | payload
    'V' req  = uint16 protocol_version              reply = uint8 accepted
    'v' req  = (empty)                              reply = uint32 major, minor, bugfix, build
    'O' req  = float64 frequency_hz | names         reply = uint8 recipe_id | types
    'I' req  = names                                reply = uint8 recipe_id | types
    'S'/'P'  = (empty)                              reply = uint8 accepted
    'U'      = uint8 recipe_id | fields packed back to back in recipe order, no padding
    'M' (v2) = uint8 len | message | uint8 len | source | uint8 level   (both directions)

Name and type lists are comma-separated with no terminator; empty items (SDU's ur_rtde sends
a trailing comma) are dropped. A name the controller does not know is answered with the type
``NOT_FOUND``; an input already written by another client with ``IN_USE``.

Nothing here allocates per field at run time: each :class:`Recipe` precompiles one
:class:`struct.Struct` for its fields.
"""

from __future__ import annotations

import enum
import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from pdlor.errors import ProtocolError

PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size  # 3
MAX_PACKAGE_SIZE = 0xFFFF
NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"


class PackageType(enum.IntEnum):
    """RTDE package type codes (the ASCII letter of each)."""

    REQUEST_PROTOCOL_VERSION = ord("V")  # 86
    GET_URCONTROL_VERSION = ord("v")  # 118
    TEXT_MESSAGE = ord("M")  # 77
    DATA_PACKAGE = ord("U")  # 85
    CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")  # 79
    CONTROL_PACKAGE_SETUP_INPUTS = ord("I")  # 73
    CONTROL_PACKAGE_START = ord("S")  # 83
    CONTROL_PACKAGE_PAUSE = ord("P")  # 80


class MessageLevel(enum.IntEnum):
    EXCEPTION = 0
    ERROR = 1
    WARNING = 2
    INFO = 3


# ----------------------------------------------------------------------------- data types

# type name -> (struct format of one value, number of scalars)
TYPE_FORMATS: dict[str, tuple[str, int]] = {
    "BOOL": ("B", 1),
    "UINT8": ("B", 1),
    "UINT32": ("I", 1),
    "UINT64": ("Q", 1),
    "INT32": ("i", 1),
    "DOUBLE": ("d", 1),
    "VECTOR3D": ("3d", 3),
    "VECTOR6D": ("6d", 6),
    "VECTOR6INT32": ("6i", 6),
    "VECTOR6UINT32": ("6I", 6),
}
TYPE_SIZES: dict[str, int] = {t: struct.calcsize(">" + f) for t, (f, _) in TYPE_FORMATS.items()}


class ControllerVersion(NamedTuple):
    """URControl version as answered to ``v`` (5.15.0.0 = PolyScope 5.15)."""

    major: int
    minor: int
    bugfix: int = 0
    build: int = 0

    @classmethod
    def parse(cls, text: str) -> ControllerVersion:
        parts = [int(p) for p in text.strip().split(".")]
        if not 2 <= len(parts) <= 4:
            raise ValueError(f"version must look like 5.15.0.0, got {text!r}")
        return cls(*(parts + [0] * (4 - len(parts))))

    def __str__(self) -> str:
        return ".".join(str(p) for p in self)


# --- field table (controller outputs). Types as UR documents them; SDU's ur_rtde decodes with
# its own copy of this table and ignores what the server says, so these must be exact.
_OUTPUT_FIXED: dict[str, str] = {}


def _add(type_name: str, names: Iterable[str]) -> None:
    for n in names:
        _OUTPUT_FIXED[n] = type_name


_add("DOUBLE", (
    "timestamp", "actual_execution_time", "target_execution_time", "speed_scaling",
    "target_speed_fraction", "actual_momentum", "actual_main_voltage", "actual_robot_voltage",
    "actual_robot_current", "standard_analog_input0", "standard_analog_input1",
    "standard_analog_output0", "standard_analog_output1", "io_current", "tool_analog_input0",
    "tool_analog_input1", "tool_output_current", "tool_temperature", "tcp_force_scalar", "payload",
    "joint_position_deviation_ratio", "collision_detection_ratio", "euromap67_24V_voltage",
    "euromap67_24V_current", "actual_robot_energy_consumed",
    "actual_robot_braking_energy_dissipated",
))
_add("VECTOR6D", (
    "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
    "actual_qd", "actual_current", "actual_current_window", "actual_current_as_torque",
    "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force",
    "target_TCP_pose", "target_TCP_speed", "joint_temperatures", "actual_joint_voltage",
    "tcp_offset", "ft_raw_wrench", "wrench_calc_from_currents", "payload_inertia",
    "target_base_acceleration", "target_base_wrench",
))
_add("VECTOR3D", (
    "actual_tool_accelerometer", "elbow_position", "elbow_velocity", "payload_cog",
    "target_gravity",
))
_add("INT32", (
    "robot_mode", "safety_mode", "safety_status", "tool_output_voltage", "encoder0_raw",
    "encoder1_raw", "time_scale_source",
))
_add("UINT32", (
    "runtime_state", "robot_status_bits", "safety_status_bits", "analog_io_types", "tool_mode",
    "tool_analog_input_types", "euromap67_input_bits", "euromap67_output_bits",
    "script_control_line", "output_bit_registers0_to_31", "output_bit_registers32_to_63",
))
_add("UINT64", (
    "actual_digital_input_bits", "actual_digital_output_bits",
    "actual_configurable_digital_input_bits", "actual_configurable_digital_output_bits",
    "control_step",
))
_add("VECTOR6INT32", ("joint_mode",))
_add("UINT8", ("tool_output_mode", "tool_digital_output0_mode", "tool_digital_output1_mode"))

# Controller inputs (clients write; every input is also readable as an output).
_INPUT_FIXED: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}

# The index as the controller spells it: no leading zeros (``input_int_register_00`` is not a
# name, so it can never be a second spelling of a register that another client owns).
_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(0|[1-9][0-9]{0,2})$")
_REGISTER_TYPES = {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}

# Version gates (first version with the field), per controller generation. A field absent here
# exists on every version. Source: the version-gated additions ur_rtde 1.6.5 makes.
_GATES: dict[str, dict[int, tuple[int, ...]]] = {
    "actual_current_as_torque": {5: (5, 23), 10: (10, 9)},
    "ft_raw_wrench": {5: (5, 9)},
    "payload": {3: (3, 11), 5: (5, 5, 1)},
    "payload_cog": {3: (3, 11), 5: (5, 5, 1)},
    "payload_inertia": {3: (3, 15), 5: (5, 11)},
}


def _gate_ok(name: str, version: ControllerVersion | None) -> bool:
    gate = _GATES.get(name)
    if gate is None or version is None:
        return True
    first = gate.get(version.major)
    if first is None:
        # Not listed for this generation: CB3 (3.x) lacks 5.x-only fields; 10.x has everything.
        return version.major >= 10
    return tuple(version)[: len(first)] >= first


def register_type(name: str) -> str | None:
    """Type of an ``{input,output}_{int,double,bit}_register_N`` name, None if not one.

    int and double registers exist for N = 0..47, bit registers for N = 64..127.
    """
    m = _REGISTER.match(name)
    if m is None:
        return None
    kind, n = m.group(2), int(m.group(3))
    if kind == "bit":
        return "BOOL" if 64 <= n <= 127 else None
    return _REGISTER_TYPES[kind] if 0 <= n <= 47 else None


def input_field_type(name: str) -> str | None:
    """Type of a controller input (writable) field, or None if unknown."""
    t = _INPUT_FIXED.get(name)
    if t is not None:
        return t
    if name.startswith("input_"):
        return register_type(name)
    return None


def output_field_type(name: str, version: ControllerVersion | None = None) -> str | None:
    """Type of a readable field for controller ``version``, or None (``NOT_FOUND``)."""
    t = _OUTPUT_FIXED.get(name)
    if t is not None:
        return t if _gate_ok(name, version) else None
    t = register_type(name)
    if t is not None:
        return t
    return _INPUT_FIXED.get(name)


def output_field_names(version: ControllerVersion | None = None) -> list[str]:
    """Every readable field name for ``version`` (registers included)."""
    names = [n for n in _OUTPUT_FIXED if _gate_ok(n, version)]
    names += list(_INPUT_FIXED)
    for io in ("input", "output"):
        names += [f"{io}_int_register_{i}" for i in range(48)]
        names += [f"{io}_double_register_{i}" for i in range(48)]
        names += [f"{io}_bit_register_{i}" for i in range(64, 128)]
    return names


# ----------------------------------------------------------------------------- framing


def encode_package(ptype: int, payload: bytes = b"") -> bytes:
    """Frame ``payload`` as one package of type ``ptype``."""
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKAGE_SIZE:
        raise ProtocolError(f"RTDE package too large: {size} bytes (max {MAX_PACKAGE_SIZE})")
    return HEADER.pack(size, int(ptype)) + payload


def decode_header(data: bytes) -> tuple[int, int]:
    """``(size, type)`` from the first 3 bytes. ``size`` counts the header itself."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"RTDE header needs {HEADER_SIZE} bytes, got {len(data)}")
    size, ptype = HEADER.unpack_from(data)
    if size < HEADER_SIZE:
        raise ProtocolError(f"RTDE package size {size} is smaller than its header")
    return size, ptype


class PackageReader:
    """Splits a TCP byte stream into ``(type, payload)`` packages.

    Feed whatever ``recv`` returned; complete packages come out, a partial one waits for more.
    A size field below 3 cannot be framed past and raises :class:`ProtocolError` (the stream is
    lost; the caller should close the connection).
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> Iterator[tuple[int, bytes]]:
        self._buf += data
        buf = self._buf
        pos = 0
        n = len(buf)
        try:
            while n - pos >= HEADER_SIZE:
                size, ptype = HEADER.unpack_from(buf, pos)
                if size < HEADER_SIZE:
                    raise ProtocolError(f"RTDE package size {size} is smaller than its header")
                if n - pos < size:
                    break
                yield ptype, bytes(buf[pos + HEADER_SIZE: pos + size])
                pos += size
        finally:
            del buf[:pos]

    @property
    def pending(self) -> int:
        """Bytes buffered that do not yet form a complete package."""
        return len(self._buf)


# ----------------------------------------------------------------------------- requests / replies

_U16 = struct.Struct(">H")
_U8 = struct.Struct(">B")
_F64 = struct.Struct(">d")
_VERSION = struct.Struct(">IIII")


def split_names(text: str) -> list[str]:
    """Comma-separated list to items, empty ones (trailing comma) dropped."""
    return [s.strip() for s in text.split(",") if s.strip()]


def _text(payload: bytes) -> str:
    try:
        return payload.decode("ascii")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"RTDE name/type list is not ASCII: {payload[:40]!r}") from e


def encode_request_protocol_version(version: int = PROTOCOL_VERSION) -> bytes:
    return encode_package(PackageType.REQUEST_PROTOCOL_VERSION, _U16.pack(version))


def decode_request_protocol_version(payload: bytes) -> int:
    if len(payload) != 2:
        raise ProtocolError(f"'V' request payload must be 2 bytes, got {len(payload)}")
    return _U16.unpack(payload)[0]


def encode_accepted(ptype: int, accepted: bool) -> bytes:
    """Reply to ``V``, ``S`` or ``P``: one byte, 1 accepted / 0 refused."""
    return encode_package(ptype, _U8.pack(1 if accepted else 0))


def decode_accepted(payload: bytes) -> bool:
    if len(payload) != 1:
        raise ProtocolError(f"accepted reply must be 1 byte, got {len(payload)}")
    return payload[0] != 0


def encode_get_urcontrol_version() -> bytes:
    return encode_package(PackageType.GET_URCONTROL_VERSION)


def encode_urcontrol_version(version: ControllerVersion) -> bytes:
    return encode_package(PackageType.GET_URCONTROL_VERSION, _VERSION.pack(*version))


def decode_urcontrol_version(payload: bytes) -> ControllerVersion:
    if len(payload) != _VERSION.size:
        raise ProtocolError(f"'v' reply must be 16 bytes, got {len(payload)}")
    return ControllerVersion(*_VERSION.unpack(payload))


def encode_setup_outputs(frequency_hz: float, names: Sequence[str]) -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS,
                          _F64.pack(frequency_hz) + ",".join(names).encode("ascii"))


def decode_setup_outputs(payload: bytes) -> tuple[float, list[str]]:
    """``(frequency_hz, names)`` from an ``O`` request (v2)."""
    if len(payload) < 8:
        raise ProtocolError(f"'O' request needs a float64 frequency, got {len(payload)} bytes")
    return _F64.unpack_from(payload)[0], split_names(_text(payload[8:]))


def encode_setup_inputs(names: Sequence[str]) -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_SETUP_INPUTS, ",".join(names).encode("ascii"))


def decode_setup_inputs(payload: bytes) -> list[str]:
    return split_names(_text(payload))


def encode_setup_reply(ptype: int, recipe_id: int, types: Sequence[str]) -> bytes:
    """Reply to ``O`` or ``I``: recipe id then the types (or NOT_FOUND / IN_USE) in order."""
    return encode_package(ptype, _U8.pack(recipe_id) + ",".join(types).encode("ascii"))


def decode_setup_reply(payload: bytes) -> tuple[int, list[str]]:
    if len(payload) < 1:
        raise ProtocolError("setup reply needs a recipe id")
    return payload[0], split_names(_text(payload[1:]))


def encode_start() -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_START)


def encode_pause() -> bytes:
    return encode_package(PackageType.CONTROL_PACKAGE_PAUSE)


@dataclass(frozen=True)
class TextMessage:
    message: str
    source: str
    level: MessageLevel


def encode_text_message(message: str, source: str = "pdlor", level: int = MessageLevel.INFO) -> bytes:
    m, s = message.encode("utf-8")[:255], source.encode("utf-8")[:255]
    return encode_package(PackageType.TEXT_MESSAGE, bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level]))


def decode_text_message(payload: bytes) -> TextMessage:
    try:
        n = payload[0]
        msg = payload[1: 1 + n]
        k = payload[1 + n]
        src = payload[2 + n: 2 + n + k]
        level = payload[2 + n + k]
    except IndexError as e:
        raise ProtocolError(f"truncated text message: {payload!r}") from e
    if len(msg) != n or len(src) != k:
        raise ProtocolError(f"truncated text message: {payload!r}")
    lvl = MessageLevel(level) if level in MessageLevel._value2member_map_ else MessageLevel.INFO
    return TextMessage(msg.decode("utf-8", "replace"), src.decode("utf-8", "replace"), lvl)


# ----------------------------------------------------------------------------- recipes


@dataclass
class Recipe:
    """An ordered set of fields with their types, and the precompiled struct that packs them.

    Values are given per field: a Python scalar for scalar types, a sequence of 3 or 6 numbers
    for vector types. ``BOOL`` travels as one byte 0/1 and is decoded to ``bool``.
    """

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    struct: struct.Struct = field(init=False, repr=False)
    widths: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types):
            raise ProtocolError("recipe names and types differ in length")
        if not 0 <= self.recipe_id <= 255:
            raise ProtocolError(f"recipe id {self.recipe_id} outside 0..255")
        fmt = [">B"]
        widths = []
        for n, t in zip(self.names, self.types, strict=True):
            if t not in TYPE_FORMATS:
                raise ProtocolError(f"field {n!r}: type {t!r} cannot be packed")
            f, w = TYPE_FORMATS[t]
            fmt.append(f)
            widths.append(w)
        self.struct = struct.Struct("".join(fmt))
        if HEADER_SIZE + self.struct.size > MAX_PACKAGE_SIZE:
            raise ProtocolError(f"recipe of {len(self.names)} fields needs {HEADER_SIZE + self.struct.size} "
                                f"bytes per data package, over RTDE's {MAX_PACKAGE_SIZE}")
        self.widths = tuple(widths)
        self._bools = tuple(i for i, t in enumerate(self.types) if t == "BOOL")
        self._header = HEADER.pack(HEADER_SIZE + self.struct.size, PackageType.DATA_PACKAGE)

    @classmethod
    def from_reply(cls, recipe_id: int, names: Sequence[str], types: Sequence[str]) -> Recipe:
        """Build from a setup reply; raises ProtocolError if any type is NOT_FOUND / IN_USE."""
        bad = [f"{n}={t}" for n, t in zip(names, types, strict=False) if t in (NOT_FOUND, IN_USE)]
        if bad or len(names) != len(types):
            raise ProtocolError(f"recipe {recipe_id} refused: {', '.join(bad) or 'length mismatch'}")
        return cls(recipe_id, tuple(names), tuple(types))

    @property
    def payload_size(self) -> int:
        """Bytes of a data package payload: recipe id byte plus the fields."""
        return self.struct.size

    @property
    def package_size(self) -> int:
        return HEADER_SIZE + self.struct.size

    def pack_flat(self, flat: Sequence[float | int]) -> bytes:
        """Whole ``U`` package from already-flattened scalars (hot path: no per-field work)."""
        return self._header + self.struct.pack(self.recipe_id, *flat)

    def flatten(self, values: Sequence[object]) -> list[float | int]:
        flat: list[float | int] = []
        for v, w in zip(values, self.widths, strict=True):
            if w == 1:
                flat.append(int(v) if isinstance(v, bool) else v)  # type: ignore[arg-type]
            else:
                if len(v) != w:  # type: ignore[arg-type]
                    raise ProtocolError(f"expected {w} values, got {v!r}")
                flat.extend(v)  # type: ignore[arg-type]
        return flat

    def pack(self, values: Sequence[object]) -> bytes:
        """Whole ``U`` package from per-field values."""
        if len(values) != len(self.names):
            raise ProtocolError(f"recipe {self.recipe_id}: {len(self.names)} fields, got {len(values)} values")
        try:
            return self.pack_flat(self.flatten(values))
        except struct.error as e:
            raise ProtocolError(f"recipe {self.recipe_id}: cannot pack {values!r}: {e}") from e

    def unpack_flat(self, payload: bytes) -> tuple:
        """Scalars of a ``U`` payload (recipe id byte included first). Raises on wrong length."""
        if len(payload) != self.struct.size:
            raise ProtocolError(
                f"recipe {self.recipe_id}: data package payload must be {self.struct.size} bytes, got {len(payload)}")
        return self.struct.unpack(payload)

    def unpack(self, payload: bytes) -> list[object]:
        """Per-field values of a ``U`` payload (vectors as tuples, BOOL as bool)."""
        flat = self.unpack_flat(payload)
        if flat[0] != self.recipe_id:
            raise ProtocolError(f"data package for recipe {flat[0]}, expected {self.recipe_id}")
        out: list[object] = []
        i = 1
        for w in self.widths:
            out.append(flat[i] if w == 1 else flat[i: i + w])
            i += w
        for j in self._bools:
            out[j] = bool(out[j])
        return out

    def as_dict(self, payload: bytes) -> dict[str, object]:
        return dict(zip(self.names, self.unpack(payload), strict=True))


def data_package_recipe_id(payload: bytes) -> int:
    """Recipe id of a v2 ``U`` payload; ProtocolError if the payload is empty."""
    if not payload:
        raise ProtocolError("data package without a recipe id")
    return payload[0]
