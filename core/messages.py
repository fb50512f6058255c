"""The wire schema: every Zenoh key expression and every payload layout of pdlor, in one place.

Nobody builds a ``pdlor/...`` key string anywhere else: use :func:`keys` (a :class:`KeySpace`
for one robot) or :data:`KEY_TABLE`.

Payloads
--------
Every payload except the info reply body starts with a fixed 24-byte little-endian header::

    offset size  field
    0      4     magic  b"PDLR"
    4      1     schema version (u8, == SCHEMA_VERSION)
    5      1     message type (u8, :class:`MsgType`)
    6      2     flags (u16, FLAG_*)
    8      4     seq (u32, per publisher, wraps)
    12     4     body length in bytes (u32)
    16     8     stamp_s (f64): the sender's clock (the daemon's control clock: sim time in
                 simulation, monotonic seconds on real hardware; a client's own monotonic
                 clock on commands)

followed by exactly ``body length`` bytes of body (layouts in each message class, ``struct``
notation, all little-endian). Arrays are raw little-endian IEEE-754 float64 unless stated;
images carry their dtype and shape. No pickle; JSON only for the info reply body.

:func:`decode` validates magic, version, type, length and, where the field must be finite,
finiteness, and raises :class:`~pdlor.errors.ProtocolError` with a reason otherwise.
Range checks that depend on configuration (joint limits, stiffness in [0, 1], workspace) are
not the codec's business: the daemon applies them and rejects the command with a reason.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from pdlor.errors import ConfigError, ProtocolError

SCHEMA_VERSION = 2
MAGIC = b"PDLR"
HEADER = struct.Struct("<4sBBHIId")
HEADER_SIZE = HEADER.size  # 24
MAX_REASON_BYTES = 512
MAX_STEP_TICKS = 1_000_000

# Header flags.
FLAG_RENDER = 0x0001
"""On a step request: render and publish a camera frame after the step."""


class MsgType(enum.IntEnum):
    """Message type codes (header byte 5)."""

    ARM_STATE = 1
    WRENCH = 2
    IMAGE = 3
    CAMERA_INTRINSICS = 4
    SERVO_JOINT = 10
    MOVE_JOINT = 11
    MOVE_POSE = 12
    STOP = 13
    STIFFNESS = 14
    TARGET_POSE = 15
    POSE_OFFSET = 16
    SELECT_CONTROLLER = 17
    RESET_PROTECTIVE_STOP = 18
    EMERGENCY_STOP = 19
    SAFETY_EVENT = 30
    SAFETY_STATUS = 31
    COMMAND_ACK = 32
    STEP_REQUEST = 40
    STEP_REPLY = 41
    ERROR_REPLY = 42
    RESET_REQUEST = 43
    INFO = 50


class ControllerMode(enum.IntEnum):
    """Controller selection codes; names match ``pdlor.control.pipeline.ControlMode``."""

    POSITION = 0
    ADMITTANCE = 1
    PD_FORCE = 2


class SafetyRule(enum.IntEnum):
    """Which rule a safety event is about (``NONE`` for a plain status or a reset)."""

    NONE = 0
    FORCE_LIMIT = 1
    TORQUE_LIMIT = 2
    WATCHDOG = 3
    WORKSPACE = 4
    JOINT_LIMIT = 5
    SPEED_LIMIT = 6
    EMERGENCY_STOP = 7
    DEVICE_FAULT = 8
    COMMAND_REJECTED = 9
    OTHER = 15


class ImageKind(enum.IntEnum):
    COLOR = 0
    DEPTH = 1


class ErrorCode(enum.IntEnum):
    """Codes of :class:`ErrorReply` (a query that could not be served)."""

    MALFORMED = 1
    WRONG_CLOCK_MODE = 2
    REJECTED = 3
    INTERNAL = 4
    TIMEOUT = 5
    HELD = 6


# Frames that travel as a u8 code.
FRAMES: tuple[str, ...] = (
    "base", "tool0", "ft_sensor", "flange", "peg0", "peg1", "peg2", "camera_color_optical",
    "tcp", "world",
)
_FRAME_CODE = {name: i for i, name in enumerate(FRAMES)}

_DTYPES: dict[int, np.dtype] = {1: np.dtype("<u1"), 2: np.dtype("<u2"), 3: np.dtype("<f4")}
_DTYPE_CODE = {dt: code for code, dt in _DTYPES.items()}

# Arm-state status bits.
STATUS_PROTECTIVE_STOP = 0x01
STATUS_EMERGENCY_STOP = 0x02
STATUS_DEVICE_FAULT = 0x04
STATUS_LOCKSTEP = 0x08
STATUS_MOVING = 0x10


def frame_code(frame: str) -> int:
    try:
        return _FRAME_CODE[frame]
    except KeyError:
        raise ProtocolError(f"frame {frame!r} has no wire code; known: {FRAMES}") from None


def frame_name(code: int) -> str:
    if not 0 <= code < len(FRAMES):
        raise ProtocolError(f"unknown frame code {code}")
    return FRAMES[code]


# ============================================================================ key space

ROBOT_ID_RE = re.compile(r"[A-Za-z0-9_\-]{1,64}")
DEFAULT_ROBOT_ID = "ur10"
DEFAULT_SIM_ROBOT_ID = "ur10-sim"
"""Key space name of ``pdlor sim robot`` (the simulated cell for hardware-in-the-loop runs).
It uses the keys of :data:`KEY_TABLE` under ``pdlor/<sim id>/``: ``alive`` (liveliness while
it runs), ``state/arm`` (``ARM_STATE``, physics ground truth, 100 Hz), ``state/wrench``
(``WRENCH``, the raw physics F/T wrench in ``ft_sensor`` before its CAN encoding) and
``internal/camera/*`` (frames of its renderer process) republished on
``camera/{color,depth,intrinsics}``, which the HIL daemon pushes into a librealsense software
device. It serves no ``info``/``cmd/*``: commands
reach the simulated arm only through RTDE. The F/T board answers on the CAN-over-Zenoh key
``pdlor/can/<channel>`` (:mod:`pdlor.drivers.zenoh_can`)."""
KEY_PREFIX = "pdlor"


@dataclass(frozen=True)
class KeySpec:
    """One key of the key space, relative to ``pdlor/<robot_id>/``."""

    name: str
    suffix: str
    kind: str
    """``pub`` (put/subscribe), ``query`` (get/queryable) or ``liveliness``."""
    direction: str
    """``daemon->client``, ``client->daemon`` or ``client<->daemon`` (a query)."""
    rate: str
    payload: str


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("alive", "alive", "liveliness", "daemon->client", "while running", "liveliness token, no payload"),
    KeySpec("clients", "clients/*", "liveliness", "client->daemon", "while connected",
            "liveliness token pdlor/<robot>/clients/<client id: 16 hex digits>, no payload (a lockstep daemon "
            "lets the client that steps it hold its world while this token lives)"),
    KeySpec("info", "info", "query", "client<->daemon", "on request", "request: empty; reply: INFO (header + JSON)"),
    KeySpec("step", "step", "query", "client<->daemon", "on request (lockstep only)", "request: STEP_REQUEST; reply: STEP_REPLY or ERROR_REPLY"),
    KeySpec("reset", "reset", "query", "client<->daemon", "on request (simulation only)", "request: RESET_REQUEST; reply: STEP_REPLY or ERROR_REPLY"),
    KeySpec("arm_state", "state/arm", "pub", "daemon->client", "every control tick (500 Hz)", "ARM_STATE, 24 + 164 = 188 B"),
    KeySpec("wrench", "state/wrench", "pub", "daemon->client", "every control tick (500 Hz)", "WRENCH, 24 + 98 = 122 B"),
    KeySpec("safety_status", "safety/status", "pub", "daemon->client", "10 Hz and on every change", "SAFETY_STATUS"),
    KeySpec("safety_event", "safety/event", "pub", "daemon->client", "on trip, reset, e-stop, device fault", "SAFETY_EVENT"),
    KeySpec("cmd_ack", "ack", "pub", "daemon->client", "per command (servo: only rejections)", "COMMAND_ACK"),
    KeySpec("camera_color", "camera/color", "pub", "daemon->client", "30 Hz (SHM between local processes)", "IMAGE kind=color, uint8 HxWx3 RGB"),
    KeySpec("camera_depth", "camera/depth", "pub", "daemon->client", "30 Hz, same seq as colour", "IMAGE kind=depth, float32 HxW metres (0 = hole)"),
    KeySpec("camera_intrinsics", "camera/intrinsics", "pub", "daemon->client", "1 Hz and with the first frame", "CAMERA_INTRINSICS"),
    KeySpec("internal_camera", "internal/camera/*", "pub", "camera node->daemon", "30 Hz (realtime simulation)",
            "IMAGE / CAMERA_INTRINSICS from the renderer process (color, depth, intrinsics); the daemon "
            "forwards them unchanged to camera/*"),
    KeySpec("cmd_servo_joint", "cmd/servo_joint", "pub", "client->daemon", "up to every tick", "SERVO_JOINT"),
    KeySpec("cmd_move_joint", "cmd/move_joint", "pub", "client->daemon", "on demand", "MOVE_JOINT"),
    KeySpec("cmd_move_pose", "cmd/move_pose", "pub", "client->daemon", "on demand", "MOVE_POSE"),
    KeySpec("cmd_stop", "cmd/stop", "pub", "client->daemon", "on demand", "STOP"),
    KeySpec("cmd_stiffness", "cmd/stiffness", "pub", "client->daemon", "policy rate (e.g. 10-50 Hz)", "STIFFNESS"),
    KeySpec("cmd_target_pose", "cmd/target_pose", "pub", "client->daemon", "on demand", "TARGET_POSE"),
    KeySpec("cmd_pose_offset", "cmd/pose_offset", "pub", "client->daemon", "policy rate", "POSE_OFFSET"),
    KeySpec("cmd_controller", "cmd/controller", "pub", "client->daemon", "on demand", "SELECT_CONTROLLER"),
    KeySpec("cmd_reset_protective_stop", "cmd/reset_protective_stop", "pub", "client->daemon", "on demand", "RESET_PROTECTIVE_STOP"),
    KeySpec("cmd_emergency_stop", "cmd/emergency_stop", "pub", "client->daemon", "on demand", "EMERGENCY_STOP"),
)

COMMAND_KEY_TYPES: dict[str, MsgType] = {
    "cmd/servo_joint": MsgType.SERVO_JOINT,
    "cmd/move_joint": MsgType.MOVE_JOINT,
    "cmd/move_pose": MsgType.MOVE_POSE,
    "cmd/stop": MsgType.STOP,
    "cmd/stiffness": MsgType.STIFFNESS,
    "cmd/target_pose": MsgType.TARGET_POSE,
    "cmd/pose_offset": MsgType.POSE_OFFSET,
    "cmd/controller": MsgType.SELECT_CONTROLLER,
    "cmd/reset_protective_stop": MsgType.RESET_PROTECTIVE_STOP,
    "cmd/emergency_stop": MsgType.EMERGENCY_STOP,
}
"""Command key suffix -> the only message type accepted on it."""


def check_robot_id(robot_id: str, what: str = "robot id") -> str:
    """``robot_id`` if it can be one level of a key expression; ConfigError (a ValueError)
    otherwise. ``fullmatch``: ``$`` alone also matched before a trailing newline."""
    if not isinstance(robot_id, str) or not ROBOT_ID_RE.fullmatch(robot_id):
        raise ConfigError(f"{what} {robot_id!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return robot_id


def check_client_id(client_id: int) -> int:
    """A client id: an integer in 1..2**64-1 (0 means no client on the wire)."""
    if isinstance(client_id, bool) or not isinstance(client_id, int) or not 0 < client_id < 2**64:
        raise ConfigError(f"client id {client_id!r} must be an integer in 1..2**64-1")
    return client_id


@dataclass(frozen=True)
class KeySpace:
    """All key expressions of one robot: ``pdlor/<robot_id>/<suffix>``."""

    robot_id: str
    prefix: str = field(init=False)

    def __post_init__(self) -> None:
        check_robot_id(self.robot_id)
        object.__setattr__(self, "prefix", f"{KEY_PREFIX}/{self.robot_id}")
        for spec in KEY_TABLE:
            object.__setattr__(self, spec.name, f"{self.prefix}/{spec.suffix}")

    # Declared for type checkers; filled in __post_init__ from KEY_TABLE.
    alive: str = field(init=False, default="")
    clients: str = field(init=False, default="")
    info: str = field(init=False, default="")
    step: str = field(init=False, default="")
    reset: str = field(init=False, default="")
    arm_state: str = field(init=False, default="")
    wrench: str = field(init=False, default="")
    safety_status: str = field(init=False, default="")
    safety_event: str = field(init=False, default="")
    cmd_ack: str = field(init=False, default="")
    camera_color: str = field(init=False, default="")
    camera_depth: str = field(init=False, default="")
    camera_intrinsics: str = field(init=False, default="")
    internal_camera: str = field(init=False, default="")
    cmd_servo_joint: str = field(init=False, default="")
    cmd_move_joint: str = field(init=False, default="")
    cmd_move_pose: str = field(init=False, default="")
    cmd_stop: str = field(init=False, default="")
    cmd_stiffness: str = field(init=False, default="")
    cmd_target_pose: str = field(init=False, default="")
    cmd_pose_offset: str = field(init=False, default="")
    cmd_controller: str = field(init=False, default="")
    cmd_reset_protective_stop: str = field(init=False, default="")
    cmd_emergency_stop: str = field(init=False, default="")

    def client_token(self, client_id: int) -> str:
        """``pdlor/<robot>/clients/<client id, 16 hex digits>``: a client's liveliness token."""
        return f"{self.prefix}/clients/{check_client_id(client_id):016x}"

    def client_id_of(self, key_expr: str) -> int | None:
        """The client id of a ``clients/*`` token key; None for any other key."""
        p = self.prefix + "/clients/"
        if not key_expr.startswith(p) or len(key_expr) != len(p) + 16:
            return None
        try:
            return int(key_expr[len(p):], 16) or None
        except ValueError:
            return None

    def internal_camera_key(self, leaf: str) -> str:
        """``pdlor/<robot>/internal/camera/<leaf>``, leaf = color | depth | intrinsics."""
        if leaf not in ("color", "depth", "intrinsics"):
            raise ValueError(f"unknown camera leaf {leaf!r}")
        return f"{self.prefix}/internal/camera/{leaf}"

    @property
    def commands_wildcard(self) -> str:
        """``pdlor/<robot>/cmd/*``: every command key (the daemon's one subscriber)."""
        return f"{self.prefix}/cmd/*"

    def command_key(self, msg_type: MsgType) -> str:
        for suffix, t in COMMAND_KEY_TYPES.items():
            if t == msg_type:
                return f"{self.prefix}/{suffix}"
        raise ValueError(f"{msg_type!r} is not a command")

    def command_type_of(self, key_expr: str) -> MsgType | None:
        """The message type a command key accepts, or None if ``key_expr`` is no command key."""
        p = self.prefix + "/"
        if not key_expr.startswith(p):
            return None
        return COMMAND_KEY_TYPES.get(key_expr[len(p):])

    def table(self) -> list[dict[str, str]]:
        """The key space as rows (for the info reply and docs)."""
        return [
            {"key": f"{self.prefix}/{s.suffix}", "kind": s.kind, "direction": s.direction,
             "rate": s.rate, "payload": s.payload}
            for s in KEY_TABLE
        ]


def keys(robot_id: str = DEFAULT_ROBOT_ID) -> KeySpace:
    return KeySpace(robot_id)


# ============================================================================ header


@dataclass(frozen=True)
class Header:
    msg_type: MsgType
    flags: int
    seq: int
    body_len: int
    stamp_s: float


def encode_header(msg_type: int, body_len: int, seq: int = 0, stamp_s: float = 0.0, flags: int = 0) -> bytes:
    return HEADER.pack(MAGIC, SCHEMA_VERSION, int(msg_type), flags & 0xFFFF, seq & 0xFFFFFFFF, body_len, stamp_s)


def decode_header(buf: bytes | memoryview, offset: int = 0) -> Header:
    """Parse and validate the header at ``offset``; checks the buffer holds the whole body."""
    n = len(buf) - offset
    if n < HEADER_SIZE:
        raise ProtocolError(f"truncated: {n} bytes, the header alone is {HEADER_SIZE}")
    magic, version, mtype, flags, seq, body_len, stamp = HEADER.unpack_from(buf, offset)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {version}, this build speaks {SCHEMA_VERSION}")
    try:
        t = MsgType(mtype)
    except ValueError:
        raise ProtocolError(f"unknown message type {mtype}") from None
    if n - HEADER_SIZE < body_len:
        raise ProtocolError(f"truncated: header announces {body_len} body bytes, {n - HEADER_SIZE} present")
    if not math.isfinite(stamp):
        raise ProtocolError(f"stamp is {stamp} (must be finite seconds)")
    return Header(t, flags, seq, body_len, stamp)


# ============================================================================ messages


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise ProtocolError(f"{name} contains NaN or inf")
    return a


def _vec(name: str, v: Any, n: int) -> np.ndarray:
    if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
        return v  # the decoder's own array, and the common case from callers
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ProtocolError(f"{name}: expected {n} values, got {a.size}")
    return a


_CONTROL_CHARS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def _check_quaternion(what: str, q: np.ndarray) -> None:
    """A quaternion that normalises: not (near) zero, and not so large that its norm overflows
    to inf (which passed a bare ``norm < 1e-6`` check)."""
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and 1e-6 <= n <= 1e6):
        raise ProtocolError(f"{what}: quaternion norm {n:g} (must be near 1)")


def _text(b: bytes, what: str) -> str:
    """UTF-8 text with control characters (newlines included) shown as ``\\xNN`` escapes:
    reasons end up in log lines, and a reason must not be able to start a forged one. They are
    escaped, not refused: an emergency stop goes through whatever its reason says."""
    if len(b) > MAX_REASON_BYTES:
        raise ProtocolError(f"{what}: {len(b)} bytes, at most {MAX_REASON_BYTES}")
    try:
        text = b.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"{what}: not UTF-8 ({e})") from None
    return _CONTROL_CHARS.sub(lambda c: f"\\x{ord(c.group()):02x}" if ord(c.group()) < 0x100
                              else f"\\u{ord(c.group()):04x}", text)


def _clip_text(s: str) -> bytes:
    b = s.encode("utf-8")
    if len(b) <= MAX_REASON_BYTES:
        return b
    return b[:MAX_REASON_BYTES].decode("utf-8", "ignore").encode("utf-8")


class Message:
    """Base of every message. Subclasses define ``TYPE``, ``_body()`` and ``_from_body()``.

    ``stamp_s`` and ``seq`` travel in the header; ``flags`` too.
    """

    TYPE: MsgType
    stamp_s: float
    seq: int
    flags: int

    def _body(self) -> bytes:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> Message:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode(self) -> bytes:
        body = self._body()
        return encode_header(self.TYPE, len(body), self.seq, self.stamp_s, self.flags) + body

    def __eq__(self, other: object) -> bool:
        """``==`` of messages with array fields (their dataclasses say ``eq=False`` and use this;
        the others keep the generated ``==`` and ``hash``): the same
        class and every field equal, arrays by shape, dtype kind and values (NaN is unequal to
        itself, as for floats). The generated ``==`` compared field tuples, and numpy's
        element-wise ``==`` inside raised ValueError. Such messages stay unhashable (mutable
        arrays: defining ``__eq__`` here sets ``__hash__`` to None)."""
        if other.__class__ is not self.__class__:
            return NotImplemented  # type: ignore[return-value]
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                        and a.dtype.kind == b.dtype.kind and bool(np.all(a == b))):
                    return False
            elif a != b:
                return False
        return True


def _exact(body: memoryview, size: int, what: str) -> None:
    if len(body) != size:
        raise ProtocolError(f"{what}: body is {len(body)} bytes, expected {size}")


# ---------------------------------------------------------------------------- state

_ARM_STATE = struct.Struct("<19dQbbBB")


@dataclass(frozen=True, eq=False)
class ArmStateMsg(Message):
    """``state/arm``. Body ``<19d Q b b B B`` (164 B): q_rad[6], dq_rad_s[6], tcp_pose_b[7] =
    ``T_base_tool0`` as [x y z qx qy qz qw] (m, unit quaternion), tick (u64, control ticks
    since the daemon started), robot_mode (i8, UR RobotMode), safety_mode (i8, UR SafetyMode),
    controller_mode (u8, :class:`ControllerMode`), status bits (u8, STATUS_*)."""

    TYPE = MsgType.ARM_STATE
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tcp_pose_b: np.ndarray
    tick: int = 0
    robot_mode: int = 7
    safety_mode: int = 1
    controller_mode: int = ControllerMode.POSITION
    status: int = 0
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    @property
    def protective_stop(self) -> bool:
        return bool(self.status & STATUS_PROTECTIVE_STOP)

    @property
    def emergency_stop(self) -> bool:
        return bool(self.status & STATUS_EMERGENCY_STOP)

    @property
    def device_fault(self) -> bool:
        return bool(self.status & STATUS_DEVICE_FAULT)

    def _body(self) -> bytes:
        return _ARM_STATE.pack(*self.q_rad, *self.dq_rad_s, *self.tcp_pose_b, self.tick,
                               self.robot_mode, self.safety_mode, self.controller_mode, self.status)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> ArmStateMsg:
        _exact(body, _ARM_STATE.size, "arm state")
        v = _ARM_STATE.unpack(body)
        a = _finite("arm state", np.array(v[:19]))
        return cls(a[0:6], a[6:12], a[12:19], v[19], v[20], v[21], v[22], v[23], h.stamp_s, h.seq, h.flags)


_WRENCH = struct.Struct("<12dBB")


@dataclass(frozen=True, eq=False)
class WrenchMsg(Message):
    """``state/wrench``. Body ``<12d B B`` (98 B): wrench_ft[6] = [fx fy fz tx ty tz] (N, N*m)
    in the sensor frame with bias removed; wrench_ctrl[6] the compensated (gravity/bias)
    wrench in the control frame; ft_frame code and ctrl_frame code (u8, :data:`FRAMES`)."""

    TYPE = MsgType.WRENCH
    wrench_ft: np.ndarray
    wrench_ctrl: np.ndarray
    ft_frame: str = "ft_sensor"
    ctrl_frame: str = "ft_sensor"
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _WRENCH.pack(*self.wrench_ft, *self.wrench_ctrl, frame_code(self.ft_frame), frame_code(self.ctrl_frame))

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> WrenchMsg:
        _exact(body, _WRENCH.size, "wrench")
        v = _WRENCH.unpack(body)
        a = _finite("wrench", np.array(v[:12]))
        return cls(a[:6], a[6:], frame_name(v[12]), frame_name(v[13]), h.stamp_s, h.seq, h.flags)


_IMAGE = struct.Struct("<BBBB3III")


@dataclass(frozen=True, eq=False)
class ImageMsg(Message):
    """``camera/color`` and ``camera/depth``. Body ``<B B B B 3I I I`` (24 B) then the pixels:
    kind (u8, :class:`ImageKind`), dtype (u8: 1 uint8, 2 uint16, 3 float32, little-endian),
    ndim (2 or 3), frame code, shape[3] (u32; unused dims 1), frame sequence (u32),
    dropped_before (u32); then ``prod(shape) * itemsize`` bytes, C order. Colour: uint8
    HxWx3 RGB. Depth: float32 HxW metres, 0 where there is no depth. Colour and depth of one
    capture share ``sequence`` and the header stamp."""

    TYPE = MsgType.IMAGE
    kind: int
    data: np.ndarray
    sequence: int = 0
    dropped_before: int = 0
    frame: str = "camera_color_optical"
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        a = self.data
        code = _DTYPE_CODE.get(a.dtype.newbyteorder("<"))
        if code is None:
            raise ProtocolError(f"image dtype {a.dtype} has no wire code")
        if a.ndim not in (2, 3):
            raise ProtocolError(f"image must have 2 or 3 dimensions, got {a.ndim}")
        _check_image_layout(self.kind, a.dtype, a.shape)
        shape = list(a.shape) + [1] * (3 - a.ndim)
        head = _IMAGE.pack(self.kind, code, a.ndim, frame_code(self.frame), *shape,
                           self.sequence & 0xFFFFFFFF, self.dropped_before & 0xFFFFFFFF)
        return head + np.ascontiguousarray(a, dtype=_DTYPES[code]).tobytes()

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> ImageMsg:
        if len(body) < _IMAGE.size:
            raise ProtocolError(f"image: body is {len(body)} bytes, its header alone is {_IMAGE.size}")
        kind, code, ndim, fcode, s0, s1, s2, sequence, dropped = _IMAGE.unpack_from(body)
        if kind not in (0, 1):
            raise ProtocolError(f"image: unknown kind {kind}")
        if code not in _DTYPES:
            raise ProtocolError(f"image: unknown dtype code {code}")
        if ndim not in (2, 3) or (ndim == 2 and s2 != 1):
            raise ProtocolError(f"image: bad ndim {ndim} for shape {(s0, s1, s2)}")
        dt = _DTYPES[code]
        shape = (s0, s1, s2)[:ndim]
        _check_image_layout(kind, dt, shape)
        need = s0 * s1 * s2 * dt.itemsize
        if len(body) - _IMAGE.size != need:
            raise ProtocolError(f"image: {len(body) - _IMAGE.size} pixel bytes, shape {shape} {dt} needs {need}")
        data = np.frombuffer(body, dtype=dt, count=s0 * s1 * s2, offset=_IMAGE.size).reshape(shape)
        if dt.kind == "f":
            _finite("depth image", data)
        return cls(kind, data, sequence, dropped, frame_name(fcode), h.stamp_s, h.seq, h.flags)


def _check_image_layout(kind: int, dtype: np.dtype, shape: tuple[int, ...]) -> None:
    """Colour is uint8 H x W x 3, depth float32 H x W (metres): what every reader expects."""
    if kind == ImageKind.COLOR and not (dtype == np.uint8 and len(shape) == 3 and shape[2] == 3):
        raise ProtocolError(f"image: colour must be uint8 HxWx3, got {np.dtype(dtype)} {tuple(shape)}")
    if kind == ImageKind.DEPTH and not (dtype == np.float32 and len(shape) == 2):
        raise ProtocolError(f"image: depth must be float32 HxW metres, got {np.dtype(dtype)} {tuple(shape)}")


_INTR = struct.Struct("<II9dB")


@dataclass(frozen=True, eq=False)
class CameraIntrinsicsMsg(Message):
    """``camera/intrinsics``. Body ``<I I 9d B`` (81 B): width, height (px), fx, fy, cx, cy
    (px), Brown-Conrady k1 k2 p1 p2 k3, frame code. Depth is aligned to colour, so one set."""

    TYPE = MsgType.CAMERA_INTRINSICS
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    frame: str = "camera_color_optical"
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _INTR.pack(self.width, self.height, self.fx, self.fy, self.cx, self.cy, *self.coeffs,
                          frame_code(self.frame))

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> CameraIntrinsicsMsg:
        _exact(body, _INTR.size, "camera intrinsics")
        v = _INTR.unpack(body)
        _finite("camera intrinsics", np.array(v[2:11]))
        return cls(v[0], v[1], v[2], v[3], v[4], v[5], tuple(v[6:11]), frame_name(v[11]), h.stamp_s, h.seq, h.flags)


# ---------------------------------------------------------------------------- commands


def _vector_command(name: str, mtype: MsgType, n: int, doc: str):
    s = struct.Struct(f"<{n}d")

    @dataclass(frozen=True, eq=False)
    class _Cmd(Message):
        TYPE = mtype
        values: np.ndarray
        stamp_s: float = 0.0
        seq: int = 0
        flags: int = 0

        def __post_init__(self) -> None:
            object.__setattr__(self, "values", _vec(name, self.values, n))

        def _body(self) -> bytes:
            return s.pack(*self.values)

        @classmethod
        def _from_body(cls, body: memoryview, h: Header):
            _exact(body, s.size, name)
            vals = s.unpack(body)
            if not all(map(math.isfinite, vals)):  # scalar check: a 500 Hz stream decodes this
                raise ProtocolError(f"{name} contains NaN or inf")
            return cls(np.array(vals), h.stamp_s, h.seq, h.flags)

    _Cmd.__name__ = _Cmd.__qualname__ = name
    _Cmd.__doc__ = doc
    return _Cmd


ServoJoint = _vector_command(
    "ServoJoint", MsgType.SERVO_JOINT, 6,
    "``cmd/servo_joint``. Body ``<6d`` (48 B): joint target q_rad[6], to be tracked from the next "
    "control tick. Also feeds the command watchdog: send it at the control rate (or at least "
    "faster than the watchdog timeout) while streaming.")
Stiffness = _vector_command(
    "Stiffness", MsgType.STIFFNESS, 6,
    "``cmd/stiffness``. Body ``<6d`` (48 B): the policy's stiffness action a[6], each in [0, 1] "
    "(mapped to [k_min, k_max] per axis by the admittance controller). Out of range: rejected.")
PoseOffset = _vector_command(
    "PoseOffset", MsgType.POSE_OFFSET, 6,
    "``cmd/pose_offset``. Body ``<6d`` (48 B): offset [dx dy dz (m), rx ry rz (rotation vector, "
    "rad)] added to the target pose by the admittance controller, in the base frame.")
TargetPose = _vector_command(
    "TargetPose", MsgType.TARGET_POSE, 7,
    "``cmd/target_pose``. Body ``<7d`` (56 B): the controller's target ``T_base_tool0`` as "
    "[x y z qx qy qz qw] (m, unit quaternion, normalised by the daemon).")

_MOVE_JOINT = struct.Struct("<8d")
_MOVE_POSE = struct.Struct("<9d")
_STOP = struct.Struct("<d")
_SELECT = struct.Struct("<B")


@dataclass(frozen=True, eq=False)
class MoveJoint(Message):
    """``cmd/move_joint``. Body ``<6d d d`` (64 B): q_rad[6], speed_rad_s (> 0), accel_rad_s2 (> 0).
    A time-optimal, jerk-limited move to q in position mode; progress shows in the arm state."""

    TYPE = MsgType.MOVE_JOINT
    q_rad: np.ndarray
    speed_rad_s: float = 1.05
    accel_rad_s2: float = 1.4
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_rad", _vec("q_rad", self.q_rad, 6))

    def _body(self) -> bytes:
        return _MOVE_JOINT.pack(*self.q_rad, self.speed_rad_s, self.accel_rad_s2)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> MoveJoint:
        _exact(body, _MOVE_JOINT.size, "move_joint")
        a = _finite("move_joint", np.array(_MOVE_JOINT.unpack(body)))
        if a[6] <= 0 or a[7] <= 0:
            raise ProtocolError(f"move_joint: speed and acceleration must be > 0, got {a[6]}, {a[7]}")
        return cls(a[:6], float(a[6]), float(a[7]), h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True, eq=False)
class MovePose(Message):
    """``cmd/move_pose``. Body ``<7d d d`` (72 B): ``T_base_tool0`` target [x y z qx qy qz qw],
    speed_m_s (> 0), accel_m_s2 (> 0). Solved by IK from the current joints; unreachable:
    rejected (see ``ack``)."""

    TYPE = MsgType.MOVE_POSE
    pose_b: np.ndarray
    speed_m_s: float = 0.25
    accel_m_s2: float = 1.2
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose_b", _vec("pose_b", self.pose_b, 7))

    def _body(self) -> bytes:
        return _MOVE_POSE.pack(*self.pose_b, self.speed_m_s, self.accel_m_s2)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> MovePose:
        _exact(body, _MOVE_POSE.size, "move_pose")
        a = _finite("move_pose", np.array(_MOVE_POSE.unpack(body)))
        if a[7] <= 0 or a[8] <= 0:
            raise ProtocolError(f"move_pose: speed and acceleration must be > 0, got {a[7]}, {a[8]}")
        _check_quaternion("move_pose", a[3:7])
        return cls(a[:7], float(a[7]), float(a[8]), h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True)
class Stop(Message):
    """``cmd/stop``. Body ``<d`` (8 B): decel_rad_s2 (> 0). Decelerate to standstill and hold."""

    TYPE = MsgType.STOP
    decel_rad_s2: float = 2.0
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _STOP.pack(self.decel_rad_s2)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> Stop:
        _exact(body, _STOP.size, "stop")
        (d,) = _STOP.unpack(body)
        if not np.isfinite(d) or d <= 0:
            raise ProtocolError(f"stop: deceleration must be finite and > 0, got {d}")
        return cls(d, h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True)
class SelectController(Message):
    """``cmd/controller``. Body ``<B`` (1 B): :class:`ControllerMode` code."""

    TYPE = MsgType.SELECT_CONTROLLER
    mode: int = ControllerMode.POSITION
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _SELECT.pack(int(self.mode))

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> SelectController:
        _exact(body, 1, "controller")
        (m,) = _SELECT.unpack(body)
        try:
            mode = ControllerMode(m)
        except ValueError:
            raise ProtocolError(f"controller: unknown mode code {m}") from None
        return cls(mode, h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True)
class ResetProtectiveStop(Message):
    """``cmd/reset_protective_stop``. Empty body. Clears a latched protective stop if its cause
    is gone (the new state shows on ``safety/status``); an emergency stop is reset the same way
    only once the operator releases it (in simulation: immediately)."""

    TYPE = MsgType.RESET_PROTECTIVE_STOP
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return b""

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> ResetProtectiveStop:
        _exact(body, 0, "reset_protective_stop")
        return cls(h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True)
class EmergencyStop(Message):
    """``cmd/emergency_stop``. Body: UTF-8 reason (at most 512 B, may be empty). Stops the arm
    at once and latches."""

    TYPE = MsgType.EMERGENCY_STOP
    reason: str = ""
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _clip_text(self.reason)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> EmergencyStop:
        return cls(_text(bytes(body), "emergency_stop reason"), h.stamp_s, h.seq, h.flags)


# ---------------------------------------------------------------------------- safety, acks

_SAFETY = struct.Struct("<BBbBQ")


@dataclass(frozen=True)
class SafetyStatusMsg(Message):
    """``safety/status`` (type SAFETY_STATUS) and ``safety/event`` (type SAFETY_EVENT).
    Body ``<B B b B Q`` (12 B) then a UTF-8 reason (<= 512 B): rule (u8, :class:`SafetyRule`:
    what tripped, or NONE), state bits (u8, STATUS_* as in the arm state), safety_mode (i8,
    UR SafetyMode), latched (u8 0/1), trips (u64, protective stops since start)."""

    TYPE = MsgType.SAFETY_STATUS
    rule: int = SafetyRule.NONE
    status: int = 0
    safety_mode: int = 1
    latched: bool = False
    trips: int = 0
    reason: str = ""
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0
    event: bool = False
    """True: this is a SAFETY_EVENT (something happened), else a SAFETY_STATUS snapshot."""

    def encode(self) -> bytes:
        body = _SAFETY.pack(int(self.rule), self.status, self.safety_mode, int(self.latched), self.trips) + _clip_text(self.reason)
        t = MsgType.SAFETY_EVENT if self.event else MsgType.SAFETY_STATUS
        return encode_header(t, len(body), self.seq, self.stamp_s, self.flags) + body

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> SafetyStatusMsg:
        if len(body) < _SAFETY.size:
            raise ProtocolError(f"safety: body is {len(body)} bytes, at least {_SAFETY.size}")
        rule, status, mode, latched, trips = _SAFETY.unpack_from(body)
        if latched > 1:
            raise ProtocolError(f"safety: latched must be 0 or 1, got {latched}")
        try:
            rule = SafetyRule(rule)
        except ValueError:
            raise ProtocolError(f"safety: unknown rule code {rule}") from None
        reason = _text(bytes(body[_SAFETY.size:]), "safety reason")
        return cls(rule, status, mode, bool(latched), trips, reason, h.stamp_s, h.seq, h.flags,
                   h.msg_type == MsgType.SAFETY_EVENT)


_ACK = struct.Struct("<BBI")


@dataclass(frozen=True)
class CommandAck(Message):
    """``ack``. Body ``<B B I`` (6 B) then a UTF-8 reason: command type (u8; 0 if the
    payload was too broken to tell), accepted (u8 0/1), the command's seq (u32)."""

    TYPE = MsgType.COMMAND_ACK
    command_type: int = 0
    accepted: bool = True
    command_seq: int = 0
    reason: str = ""
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _ACK.pack(int(self.command_type), int(self.accepted), self.command_seq & 0xFFFFFFFF) + _clip_text(self.reason)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> CommandAck:
        if len(body) < _ACK.size:
            raise ProtocolError(f"ack: body is {len(body)} bytes, at least {_ACK.size}")
        t, ok, cseq = _ACK.unpack_from(body)
        if ok > 1:
            raise ProtocolError(f"ack: accepted must be 0 or 1, got {ok}")
        return cls(t, bool(ok), cseq, _text(bytes(body[_ACK.size:]), "ack reason"), h.stamp_s, h.seq, h.flags)


# ---------------------------------------------------------------------------- queries

_STEP_REQ = struct.Struct("<IdQ")
MAX_STEP_TIMEOUT_S = 86400.0
"""A step request's deadline is at most a day (0: none)."""


@dataclass(frozen=True)
class StepRequest(Message):
    """``step`` query payload (lockstep only). Body ``<I d Q`` (20 B): n_ticks (1..1e6),
    timeout_s and client_id, then optionally one complete command message (header and body)
    applied before the first tick. ``timeout_s`` is how long the client waits for the reply
    (0 < t <= 1 day; 0: no deadline): the daemon cuts the step short once it has served the
    request that long, since nobody is waiting for the reply any more. ``client_id``: the
    asking client's id (its ``clients/<id>`` liveliness token), 0 for none; the daemon lets one
    client at a time step its world. Header flag FLAG_RENDER: render and publish a camera frame
    after the step."""

    TYPE = MsgType.STEP_REQUEST
    n_ticks: int = 1
    command: Message | None = None
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0
    timeout_s: float = 0.0
    client_id: int = 0

    def _body(self) -> bytes:
        if self.command is not None and self.command.TYPE not in COMMAND_KEY_TYPES.values():
            raise ProtocolError(f"step: {self.command.TYPE.name} is not a command")
        _check_step_timeout(self.timeout_s)
        return _STEP_REQ.pack(self.n_ticks, self.timeout_s, self.client_id) \
            + (self.command.encode() if self.command is not None else b"")

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> StepRequest:
        if len(body) < _STEP_REQ.size:
            raise ProtocolError(f"step: body is {len(body)} bytes, at least {_STEP_REQ.size}")
        n, timeout_s, client_id = _STEP_REQ.unpack_from(body)
        if not 1 <= n <= MAX_STEP_TICKS:
            raise ProtocolError(f"step: n_ticks {n} outside 1..{MAX_STEP_TICKS}")
        _check_step_timeout(timeout_s)
        cmd = None
        if len(body) > _STEP_REQ.size:
            # The embedded type is checked before its body is decoded: a step nested in a step
            # (in a step...) is refused at the first level, not followed down to a RecursionError.
            inner = decode_header(body, _STEP_REQ.size).msg_type
            if inner not in COMMAND_KEY_TYPES.values():
                raise ProtocolError(f"step: embedded {inner.name} is not a command")
            cmd, used = decode_from(body, _STEP_REQ.size)
            if _STEP_REQ.size + used != len(body):
                raise ProtocolError("step: bytes after the embedded command")
            if cmd.TYPE not in COMMAND_KEY_TYPES.values():
                raise ProtocolError(f"step: embedded {cmd.TYPE.name} is not a command")
        return cls(n, cmd, h.stamp_s, h.seq, h.flags, timeout_s, client_id)


def _check_step_timeout(t: float) -> None:
    if not (t == 0.0 or 0.0 < t <= MAX_STEP_TIMEOUT_S):  # NaN fails both
        raise ProtocolError(f"step: timeout_s {t!r} is neither 0 (no deadline) nor in (0, {MAX_STEP_TIMEOUT_S:g}] s")


@dataclass(frozen=True)
class StepReply(Message):
    """``step`` reply. Body: a complete ARM_STATE message, then a complete WRENCH message, then
    a complete SAFETY_STATUS message (each with its own header), the state after the step."""

    TYPE = MsgType.STEP_REPLY
    arm: ArmStateMsg
    wrench: WrenchMsg
    safety: SafetyStatusMsg
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return self.arm.encode() + self.wrench.encode() + self.safety.encode()

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> StepReply:
        parts: list[Message] = []
        used = 0
        for want in (MsgType.ARM_STATE, MsgType.WRENCH, MsgType.SAFETY_STATUS):
            got = decode_header(body, used).msg_type  # checked before decoding (no nesting)
            if got is not want:
                raise ProtocolError(f"step reply: expected arm state, wrench, safety status; got {got.name} "
                                    f"where {want.name} belongs")
            msg, n = decode_from(body, used)
            parts.append(msg)
            used += n
        arm, wrench, safety = parts
        if not (isinstance(arm, ArmStateMsg) and isinstance(wrench, WrenchMsg) and isinstance(safety, SafetyStatusMsg)):
            raise ProtocolError("step reply: expected arm state, wrench, safety status")
        if used != len(body):
            raise ProtocolError("step reply: trailing bytes")
        return cls(arm, wrench, safety, h.stamp_s, h.seq, h.flags)


_RESET = struct.Struct("<B6d7dQ")


@dataclass(frozen=True, eq=False)
class ResetRequest(Message):
    """``reset`` query payload (simulated hardware only): put the world back to its initial
    state (tools on the rack, arm at rest, stops cleared when their cause is gone) with the arm
    at: ``mode`` 0 the configured home, 1 ``q_rad``, 2 tool0 at ``pose_b`` (T_base_tool0, IK
    from home), by the client ``client_id`` (0: none; a lockstep daemon lets one client at a
    time reset and step its world). Body ``<B 6d 7d Q`` (113 B). Reply: STEP_REPLY (the state
    after the reset)."""

    TYPE = MsgType.RESET_REQUEST
    mode: int = 0
    q_rad: np.ndarray = field(default_factory=lambda: np.zeros(6))
    pose_b: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0
    client_id: int = 0

    def _body(self) -> bytes:
        return _RESET.pack(int(self.mode), *_vec("q_rad", self.q_rad, 6), *_vec("pose_b", self.pose_b, 7),
                           self.client_id)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> ResetRequest:
        _exact(body, _RESET.size, "reset")
        v = _RESET.unpack(body)
        if v[0] not in (0, 1, 2):
            raise ProtocolError(f"reset: unknown mode {v[0]}")
        a = _finite("reset", np.array(v[1:14]))
        if v[0] == 2:
            _check_quaternion("reset", a[9:13])
        return cls(v[0], a[:6], a[6:], h.stamp_s, h.seq, h.flags, v[14])


_ERR = struct.Struct("<B")


@dataclass(frozen=True)
class ErrorReply(Message):
    """Reply to a query that could not be served. Body ``<B`` (:class:`ErrorCode`) + UTF-8 reason."""

    TYPE = MsgType.ERROR_REPLY
    code: int = ErrorCode.INTERNAL
    reason: str = ""
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return _ERR.pack(int(self.code)) + _clip_text(self.reason)

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> ErrorReply:
        if len(body) < 1:
            raise ProtocolError("error reply: empty body")
        return cls(body[0], _text(bytes(body[1:]), "error reason"), h.stamp_s, h.seq, h.flags)


@dataclass(frozen=True)
class InfoReply(Message):
    """``info`` reply. Body: UTF-8 JSON object (robot id and model, versions, schema version,
    rates, clock mode, key space, counters)."""

    TYPE = MsgType.INFO
    info: dict[str, Any] = field(default_factory=dict)
    stamp_s: float = 0.0
    seq: int = 0
    flags: int = 0

    def _body(self) -> bytes:
        return json.dumps(self.info, separators=(",", ":"), allow_nan=False).encode("utf-8")

    @classmethod
    def _from_body(cls, body: memoryview, h: Header) -> InfoReply:
        try:
            info = json.loads(bytes(body).decode("utf-8"), parse_constant=_no_json_constant,
                              parse_float=_finite_json_float)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ProtocolError(f"info: body is not UTF-8 JSON ({e})") from None
        except RecursionError:
            raise ProtocolError("info: JSON nested too deeply") from None
        if not isinstance(info, dict):
            raise ProtocolError("info: body is not a JSON object")
        return cls(info, h.stamp_s, h.seq, h.flags)


def _no_json_constant(name: str) -> Any:
    """NaN and Infinity are not JSON (the encoder refuses them): refused on decode too, so a
    decoded reply always encodes again."""
    raise ProtocolError(f"info: {name} is not valid JSON")


def _finite_json_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ProtocolError(f"info: number {text[:40]} overflows a double")
    return v


_CLASSES: dict[MsgType, type[Message]] = {
    MsgType.ARM_STATE: ArmStateMsg,
    MsgType.WRENCH: WrenchMsg,
    MsgType.IMAGE: ImageMsg,
    MsgType.CAMERA_INTRINSICS: CameraIntrinsicsMsg,
    MsgType.SERVO_JOINT: ServoJoint,
    MsgType.MOVE_JOINT: MoveJoint,
    MsgType.MOVE_POSE: MovePose,
    MsgType.STOP: Stop,
    MsgType.STIFFNESS: Stiffness,
    MsgType.TARGET_POSE: TargetPose,
    MsgType.POSE_OFFSET: PoseOffset,
    MsgType.SELECT_CONTROLLER: SelectController,
    MsgType.RESET_PROTECTIVE_STOP: ResetProtectiveStop,
    MsgType.EMERGENCY_STOP: EmergencyStop,
    MsgType.SAFETY_EVENT: SafetyStatusMsg,
    MsgType.SAFETY_STATUS: SafetyStatusMsg,
    MsgType.COMMAND_ACK: CommandAck,
    MsgType.STEP_REQUEST: StepRequest,
    MsgType.STEP_REPLY: StepReply,
    MsgType.ERROR_REPLY: ErrorReply,
    MsgType.RESET_REQUEST: ResetRequest,
    MsgType.INFO: InfoReply,
}


def decode_from(buf: bytes | memoryview, offset: int = 0) -> tuple[Message, int]:
    """Decode one message starting at ``offset``; returns it and the bytes it used."""
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(buf).__name__}")
    mv = memoryview(buf)
    h = decode_header(mv, offset)
    body = mv[offset + HEADER_SIZE: offset + HEADER_SIZE + h.body_len]
    try:
        msg = _CLASSES[h.msg_type]._from_body(body, h)
    except ProtocolError:
        raise
    except (struct.error, ValueError, TypeError, IndexError, KeyError, OverflowError, RecursionError) as e:  # defensive
        raise ProtocolError(f"{h.msg_type.name}: {type(e).__name__}: {e}") from None
    return msg, HEADER_SIZE + h.body_len


def decode(buf: bytes | memoryview, expect: MsgType | tuple[MsgType, ...] | None = None) -> Message:
    """Decode one whole payload. ``expect``: the type(s) allowed here (else ProtocolError).
    Trailing bytes after the announced body are an error."""
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(buf).__name__}")
    if expect is not None:
        allowed = (expect,) if isinstance(expect, MsgType) else expect
        h = decode_header(buf)
        if h.msg_type not in allowed:
            names = "/".join(t.name for t in allowed)
            raise ProtocolError(f"got a {h.msg_type.name} message where {names} is expected")
    msg, used = decode_from(buf)
    if used != len(buf):
        raise ProtocolError(f"{len(buf) - used} trailing bytes after a {msg.TYPE.name} message")
    return msg


def peek_type(buf: bytes | memoryview) -> MsgType | None:
    """The message type byte if the header is readable, else None (for counting rejections)."""
    try:
        return decode_header(buf).msg_type
    except (ProtocolError, TypeError):
        return None
