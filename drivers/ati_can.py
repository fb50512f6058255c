"""ATI six-axis F/T sensor (NETCANOEM board) over CAN, on any python-can bus.

The board is polled: one Read SG request, two answer frames with the status word and six raw
strain-gauge counts. This driver runs ATI's start-up sequence in :meth:`configure`, then converts
every sample with ``wrench = S M (sg - bias)``, ``M`` the board's 6x6 calibration matrix and
``S`` the diagonal of ``unit_to_SI / counts_per_unit`` (folded into the matrix once). It checks
the status word and gauge saturation on every sample and raises instead of returning bad data.

Frames it does not expect (other ids, wrong lengths, late answers) are counted and ignored. It
never uses its own frames (the Set Active Calibration request and echo are identical): frames
that python-can marks ``is_rx=False`` are skipped.

Limit of the protocol: answers carry no sequence number, so a late answer to a poll that timed
out cannot be told from the fresh answer to the next poll by its content. The driver keeps count
of the polls that timed out instead: before the next request goes out it drains the answers
already queued and then waits, up to ``read_timeout_s``, for the rest of the late answers
(discarded and counted in :attr:`AtiCanForceTorque.late_answers`); polls whose answers still have
not come are taken as lost. A sample is therefore never the answer to an earlier poll unless
that answer came more than twice ``read_timeout_s`` late, and a sensor that answers late every
time gives a timeout every time, not samples that fall further and further behind. The price:
the first read after a timeout can take up to twice ``read_timeout_s``.

Units: the returned :class:`~pdlor.drivers.base.Wrench` is in N and N*m in frame ``ft_sensor``,
whatever units the calibration uses (converted here, at the driver edge).
"""

from __future__ import annotations

import logging
import math
import numbers
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pdlor.clock import Clock, WallClock
from pdlor.drivers import ati_can_codec as codec
from pdlor.drivers.ati_can_codec import Opcode
from pdlor.drivers.base import ForceTorqueSensor, Wrench
from pdlor.errors import (
    ConfigError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    NotConnectedError,
    ProtocolError,
)

AXES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")

log = logging.getLogger(__name__)

try:
    from can import CanError as _CanError
except ImportError:  # pragma: no cover - python-can is a hard dependency; configure says so
    class _CanError(Exception):  # type: ignore[no-redef]
        pass


class AtiSensorFault(ProtocolError):
    """The sensor reported a critical status bit; its gauge data must not be used."""

    def __init__(self, message: str, status: int = 0) -> None:
        super().__init__(message)
        self.status = status


class AtiGaugeSaturated(AtiSensorFault):
    """A gauge read exactly +32767 or -32768 (saturated or broken cable): data unusable."""

    def __init__(self, message: str, status: int, gauges: tuple[int, ...]) -> None:
        super().__init__(message, status)
        self.gauges = gauges
        """Indices (0..5) of the saturated gauges."""


@dataclass(frozen=True)
class AtiCanConfig:
    """Configuration of :class:`AtiCanForceTorque`."""

    interface: str = "socketcan"
    """python-can interface name used when no bus is passed in (``socketcan``, ``pcan``,
    ``pdlor_zenoh``, ``virtual``...)."""
    channel: str = "can0"
    """python-can channel (``can0``; for ``pdlor_zenoh`` the Zenoh channel name)."""
    bitrate: int | None = None
    """Bit rate in bit/s handed to the interface (None: leave the interface's setting). The
    sensor's own rate is changed with opcode 0xE only."""
    bus_options: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for ``can.Bus`` (e.g. ``connect = ["tcp/127.0.0.1:7447"]``)."""
    base_id: int = codec.DEFAULT_BASE_ID
    """Sensor base id (7 bits); ids are ``(base_id << 4) | opcode``."""
    calibration_slot: int = 0
    """Calibration slot (0..15) selected at start-up (the board always boots on slot 0)."""
    read_timeout_s: float = 0.010
    """Deadline for one Read SG transaction (request -> both answers)."""
    startup_step_timeout_s: float = 0.100
    """Deadline for each start-up step (one request and its answers)."""
    bias_samples: int = 16
    """Samples averaged by :meth:`AtiCanForceTorque.zero`."""
    zero_on_configure: bool = False
    """Take the bias at the end of configure (the sensor must be unloaded then)."""
    critical_status_mask: int = int(codec.CRITICAL_STATUS)
    """Status bits that make a sample an error (default: ATI's critical bits plus CAN error)."""
    legacy_force_unit_code: int | None = None
    """Force unit code to assume on firmware < 3.7 (no unit-code opcode there); required then."""
    legacy_torque_unit_code: int | None = None
    """Torque unit code to assume on firmware < 3.7; required then."""

    def __post_init__(self) -> None:
        for name in ("base_id", "calibration_slot", "bias_samples", "critical_status_mask"):
            v = getattr(self, name)
            if not _is_int(v):
                raise ConfigError(f"{name} must be an integer, got {v!r}")
        for name in ("legacy_force_unit_code", "legacy_torque_unit_code", "bitrate"):
            v = getattr(self, name)
            if v is not None and not _is_int(v):
                raise ConfigError(f"{name} must be an integer or None, got {v!r}")
        if not 0 <= self.base_id <= codec.MAX_BASE_ID:
            raise ConfigError(f"base_id must be 0..0x7F, got {self.base_id:#x}")
        if not 0 <= self.calibration_slot < codec.N_CAL_SLOTS:
            raise ConfigError(f"calibration_slot must be 0..15, got {self.calibration_slot}")
        for name in ("read_timeout_s", "startup_step_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if self.bias_samples < 1:
            raise ConfigError(f"bias_samples must be >= 1, got {self.bias_samples}")


def _is_int(v: object) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


@dataclass(frozen=True)
class AtiCalibrationInfo:
    """What the start-up sequence read from the board."""

    serial: str
    firmware: tuple[int, int, int]
    slot: int
    matrix: np.ndarray
    """6x6 float32 matrix as stored (row = axis Fx..Tz, column = gauge sg0..sg5)."""
    counts_per_force: int
    counts_per_torque: int
    force_unit: codec.UnitCode
    torque_unit: codec.UnitCode
    counts_per_unit_from_sensor: bool
    """False when firmware < 3.7 forced the 1e6 default and the configured legacy units."""


class AtiCanForceTorque(ForceTorqueSensor):
    """ATI F/T sensor on a NETCANOEM board, polled over python-can.

    ``bus``: an open ``can.BusABC`` (not closed by this driver), or None to open
    ``can.Bus(config.interface, config.channel, ...)`` in :meth:`configure` (closed on
    shutdown). Counters of ignored frames: :attr:`frames_unknown_id` (ids outside this
    sensor's block), :attr:`frames_wrong_length`, :attr:`frames_unexpected` (right id and
    length but not the answer awaited, e.g. late answers of a timed-out poll),
    :attr:`frames_other` (bus error frames, remote frames, CAN FD frames: the board speaks
    classic CAN only); :attr:`late_answers` counts the Read SG answers discarded because their
    poll had already timed out. The first frame of each ignored kind is logged as a warning,
    later ones at debug level.
    """

    def __init__(self, config: AtiCanConfig | None = None, bus: Any = None, name: str = "ati_ft",
                 clock: Clock | None = None) -> None:
        super().__init__(name)
        self.config = config or AtiCanConfig()
        self._bus = bus
        self._own_bus = bus is None
        self._clock = clock or WallClock()
        self._lock = threading.Lock()
        base = self.config.base_id
        self._ids = {op: codec.can_id(base, op) for op in range(16)}
        self._id_lo, self._id_hi = self._ids[0], self._ids[15]
        self._msg_cls: Any = None
        self._read_sg_msg: Any = None
        self._m_si = np.zeros((6, 6))
        self._bias = np.zeros(6)
        self.calibration: AtiCalibrationInfo | None = None
        self.last_status = 0
        """Status word of the latest sample (warning bits included)."""
        self.last_gauges = np.zeros(6, dtype=np.int64)
        self.polls = 0
        self.timeouts = 0
        self.faults = 0
        self.status_warnings = 0
        """Samples that carried non-critical status bits (watchdog reset, config invalid...)."""
        self.frames_unknown_id = 0
        self.frames_wrong_length = 0
        self.frames_unexpected = 0
        self.frames_other = 0
        self.late_answers = 0
        self._unanswered_polls = 0
        """Read SG polls that timed out and whose answers may still arrive."""
        self._reselect = False
        """A poll timed out: the board may have rebooted (power glitch), which puts it back on
        calibration slot 0 (the slot is not stored, spec section 4). The next poll selects the
        configured slot again first (same matrix: only the slot is lost)."""
        self.slot_reselections = 0
        self._logged: set[str] = set()

    # ------------------------------------------------------------------ lifecycle

    def _on_configure(self) -> None:
        try:
            import can
        except ImportError as e:  # pragma: no cover - python-can is a hard dependency
            raise DeviceNotAvailableError("python-can is not installed") from e
        self._msg_cls = can.Message
        if self._bus is None:
            cfg = self.config
            kwargs = dict(cfg.bus_options)
            if cfg.bitrate is not None:
                kwargs["bitrate"] = cfg.bitrate
            try:
                self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
            except (can.CanError, OSError, ValueError) as e:
                raise NotConnectedError(
                    f"{self.name}: cannot open CAN interface {cfg.interface!r} channel {cfg.channel!r}: {e}"
                ) from e
        self._read_sg_msg = self._message(Opcode.READ_SG, codec.encode_read_sg_request())
        try:
            self._startup()
            if self.config.zero_on_configure:
                self._take_bias()
        except BaseException:
            self._close_bus()
            raise

    def _on_shutdown(self) -> None:
        self._close_bus()

    def _close_bus(self) -> None:
        if self._own_bus and self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    # ------------------------------------------------------------------ start-up

    def _startup(self) -> None:
        """ATI section 10: select calibration (verify echo), read matrix, counts per unit,
        unit codes; plus firmware and serial. Every step is time-bounded and named in errors."""
        cfg = self.config
        slot = cfg.calibration_slot
        with self._lock:
            self._select_slot("start-up")
        fw = codec.decode_firmware(
            self._transact("read firmware version", Opcode.READ_FIRMWARE, b"", [Opcode.READ_FIRMWARE])[0])
        serial = codec.decode_serial(
            self._transact("read serial number", Opcode.READ_SERIAL, b"", [Opcode.READ_SERIAL])[0])
        matrix = np.zeros((6, 6), dtype=np.float32)
        for axis in range(6):
            parts = self._transact(
                f"read calibration matrix row {AXES[axis]}", Opcode.READ_MATRIX,
                codec.encode_read_matrix_request(axis),
                [Opcode.READ_MATRIX, Opcode.READ_MATRIX_2, Opcode.READ_MATRIX_3])
            for k, p in enumerate(parts):
                matrix[axis, 2 * k:2 * k + 2] = codec.decode_matrix_part(p)
        if not np.all(np.isfinite(matrix)) or np.any(np.all(matrix == 0, axis=1)):
            raise ProtocolError(f"{self.name}: calibration matrix of slot {slot} is invalid "
                                f"(NaN/inf or an all-zero row):\n{matrix}")
        if np.linalg.matrix_rank(matrix.astype(np.float64)) < 6:
            raise ProtocolError(f"{self.name}: calibration matrix of slot {slot} is singular (rank "
                                f"{np.linalg.matrix_rank(matrix.astype(np.float64))}): six axes need six "
                                f"independent rows:\n{matrix}")
        if fw[:2] >= codec.FIRMWARE_COUNTS_PER_UNIT:
            cpf, cpt = codec.decode_counts_per_unit(
                self._transact("read counts per unit", Opcode.READ_COUNTS_PER_UNIT, b"",
                               [Opcode.READ_COUNTS_PER_UNIT])[0])
            fcode, tcode = codec.decode_unit_codes(
                self._transact("read unit codes", Opcode.READ_UNIT_CODES, b"", [Opcode.READ_UNIT_CODES])[0])
            from_sensor = True
        else:
            cpf = cpt = codec.LEGACY_COUNTS_PER_UNIT
            if cfg.legacy_force_unit_code is None or cfg.legacy_torque_unit_code is None:
                raise ConfigError(
                    f"{self.name}: firmware {fw[0]}.{fw[1]} cannot report its units; set "
                    "legacy_force_unit_code and legacy_torque_unit_code from the calibration sheet")
            fcode, tcode = cfg.legacy_force_unit_code, cfg.legacy_torque_unit_code
            from_sensor = False
        fu, tu = codec.force_unit(fcode), codec.torque_unit(tcode)
        scale = np.array([fu.to_si / cpf] * 3 + [tu.to_si / cpt] * 3)
        self._m_si = scale[:, None] * matrix.astype(np.float64)
        self.calibration = AtiCalibrationInfo(serial, fw, slot, matrix, cpf, cpt, fu, tu, from_sensor)
        # ATI: check status (bit 6, bad calibration) on the first sample after selecting a slot.
        self._poll_gauges(cfg.startup_step_timeout_s, "first sample after start-up")

    # ------------------------------------------------------------------ frames

    def _message(self, op: int, data: bytes) -> Any:
        return self._msg_cls(arbitration_id=self._ids[op], data=data, is_extended_id=False)

    def _recv(self, timeout_s: float, step: str) -> Any:
        try:
            return self._bus.recv(timeout_s)
        except (_CanError, OSError) as e:
            raise NotConnectedError(f"{self.name}: {step}: CAN receive failed: {e}") from e

    def _drop(self, kind: str, msg: Any, why: str) -> None:
        """Log an ignored frame: the first of each kind as a warning, the rest at debug level."""
        level = logging.DEBUG if kind in self._logged else logging.WARNING
        self._logged.add(kind)
        if log.isEnabledFor(level):
            log.log(level, "%s: ignored %s frame id %#05x data %s: %s%s", self.name, kind, msg.arbitration_id,
                    bytes(msg.data).hex(), why, "" if level == logging.DEBUG else " (later ones at debug level)")

    def _drain(self, step: str) -> None:
        """Take what is queued (late answers, junk) before a new request, for at most
        ``read_timeout_s`` (a flood does not hold the request back for ever)."""
        deadline = time.perf_counter() + self.config.read_timeout_s
        while True:
            msg = self._recv(0.0, step)
            if msg is None:
                return
            op = self._classify(msg)
            if op is not None:
                self._unawaited(op, msg)
            if time.perf_counter() > deadline:
                return

    def _unawaited(self, op: int, msg: Any) -> None:
        """A frame on this sensor's ids that no request waits for: counted, logged, and the end
        of a late Read SG answer settles one timed-out poll."""
        self.frames_unexpected += 1
        if op == Opcode.READ_SG_2 and self._unanswered_polls > 0:
            self._unanswered_polls -= 1
            self.late_answers += 1
            self._drop("late answer", msg, "answer to a poll that had timed out, discarded")
        else:
            self._drop("unexpected", msg, "no request waits for it")

    def _await_late_answers(self, step: str) -> None:
        """Polls timed out earlier: wait up to ``read_timeout_s`` for their late answers and
        discard them; polls still unanswered then are taken as lost."""
        deadline = time.perf_counter() + self.config.read_timeout_s
        while self._unanswered_polls > 0:
            remaining = deadline - time.perf_counter()
            msg = self._recv(remaining, step) if remaining > 0 else None
            if msg is None:
                log.debug("%s: %d timed-out poll(s) never answered: taken as lost", self.name,
                          self._unanswered_polls)
                self._unanswered_polls = 0
                return
            op = self._classify(msg)
            if op is not None:
                self._unawaited(op, msg)

    def _classify(self, msg: Any) -> int | None:
        """The opcode of a frame that belongs to this sensor and has a valid answer length;
        None (and a counter bump) otherwise."""
        if not msg.is_rx:
            return None  # own frame echoed by the interface
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            self.frames_other += 1
            kind = "error" if msg.is_error_frame else ("remote" if msg.is_remote_frame else "CAN FD")
            self._drop(kind, msg, "not a classic CAN data frame")
            return None
        aid = msg.arbitration_id
        if msg.is_extended_id or not self._id_lo <= aid <= self._id_hi:
            self.frames_unknown_id += 1
            self._drop("foreign", msg, f"not on this sensor's ids {self._id_lo:#05x}..{self._id_hi:#05x}")
            return None
        op = aid & 0xF
        want = codec.RESPONSE_DLC.get(op)  # type: ignore[call-overload]
        if want is None:
            self.frames_unknown_id += 1
            self._drop("foreign", msg, f"opcode {op:#x} has no answer")
            return None
        if msg.dlc != want or len(msg.data) != want:
            self.frames_wrong_length += 1
            self._drop("wrong length", msg, f"dlc {msg.dlc}, {len(msg.data)} bytes; the answer has {want}")
            return None
        return op

    def _send(self, msg: Any, step: str) -> None:
        import can

        try:
            self._bus.send(msg, timeout=self.config.startup_step_timeout_s)
        except can.CanError as e:
            raise NotConnectedError(f"{self.name}: {step}: CAN send failed: {e}") from e

    def _rejected(self) -> int:
        return self.frames_wrong_length + self.frames_unexpected + self.frames_other

    def _collect(self, expect: list[int], t0: float, timeout_s: float, step: str) -> list[bytes]:
        """Receive the answers on ``expect`` opcodes, in order, within ``timeout_s`` of ``t0``
        (perf_counter seconds)."""
        deadline = t0 + timeout_s
        out: list[bytes] = []
        i = 0
        rejected0 = self._rejected()
        while i < len(expect):
            remaining = deadline - time.perf_counter()
            msg = self._recv(remaining, step) if remaining > 0 else None
            if msg is None:
                self.timeouts += 1
                ms = 1000.0 * timeout_s
                n_bad = self._rejected() - rejected0
                hint = (f"{n_bad} frame(s) on this sensor's ids came but were rejected (wrong length, "
                        "out of order or not classic CAN: see the frames_* counters)" if n_bad else
                        f"sensor powered? base id {self.config.base_id:#x}? bit rate?")
                raise DeviceTimeoutError(
                    f"{self.name}: {step}: no answer on id {self._ids[expect[i]]:#05x} within "
                    f"{ms:.0f} ms ({hint})")
            op = self._classify(msg)
            if op is None:
                continue
            if op != expect[i]:
                self.frames_unexpected += 1
                self._drop("unexpected", msg, f"waiting for opcode {expect[i]:#x}")
                if op == expect[0] and i > 0:
                    out.clear()  # a fresh first frame: restart the multi-frame answer
                    i = 0
                else:
                    continue
            out.append(bytes(msg.data))
            i += 1
        return out

    def _transact(self, step: str, op: int, data: bytes, expect: list[int]) -> list[bytes]:
        with self._lock:
            return self._transact_locked(step, op, data, expect)

    def _transact_locked(self, step: str, op: int, data: bytes, expect: list[int]) -> list[bytes]:
        self._require_bus(step)
        self._drain(step)
        self._send(self._message(op, data), step)
        return self._collect(expect, time.perf_counter(), self.config.startup_step_timeout_s,
                             f"step '{step}'")

    def _select_slot(self, step: str) -> None:
        """Set Active Calibration to the configured slot and check the echo (lock held)."""
        slot = self.config.calibration_slot
        echo = codec.decode_calibration_echo(self._transact_locked(
            f"{step}: set active calibration", Opcode.SET_ACTIVE_CALIBRATION,
            codec.encode_set_active_calibration(slot), [Opcode.SET_ACTIVE_CALIBRATION])[0])
        if echo != slot:
            raise ProtocolError(f"{self.name}: asked for calibration slot {slot}, sensor echoed {echo}")

    def _require_bus(self, op: str) -> None:
        if self._bus is None:
            raise NotConnectedError(f"{self.name}: {op}: no CAN bus open")

    # ------------------------------------------------------------------ samples

    def _poll_gauges(self, timeout_s: float, step: str = "read") -> np.ndarray:
        """One Read SG transaction; checks status and saturation; returns gauges sg0..sg5."""
        with self._lock:
            self._require_bus(step)
            self._drain(step)
            if self._unanswered_polls > 0:
                self._await_late_answers(step)
            if self._reselect:
                self._select_slot(step)
                self._reselect = False
                self.slot_reselections += 1
            t0 = time.perf_counter()
            self._send(self._read_sg_msg, step)
            try:
                a, b = self._collect([Opcode.READ_SG, Opcode.READ_SG_2], t0, timeout_s, step)
            except DeviceTimeoutError:
                self._unanswered_polls += 1
                self._reselect = True
                raise
            self.polls += 1
        status, sg = codec.decode_sg_answer(a, b)
        self.last_status = status
        self.last_gauges = sg
        if status & self.config.critical_status_mask:
            self.faults += 1
            raise AtiSensorFault(
                f"{self.name}: sensor status {status:#06x} {codec.status_names(status)}: data unusable", status)
        if status:
            self.status_warnings += 1
        sat = (sg >= codec.GAUGE_MAX) | (sg <= codec.GAUGE_MIN)
        if sat.any():
            self.faults += 1
            idx = tuple(int(i) for i in np.flatnonzero(sat))
            raise AtiGaugeSaturated(
                f"{self.name}: gauge(s) {list(idx)} saturated at the 16-bit limit ({sg.tolist()}): "
                "overload or broken cable, data unusable", status, idx)
        return sg

    def read_gauges(self) -> np.ndarray:
        """One raw sample: gauge counts sg0..sg5 (status and saturation checked)."""
        self._require_readable()
        return self._poll_gauges(self.config.read_timeout_s)

    def read(self) -> Wrench:
        """Poll one sample: wrench on the sensor in frame ``ft_sensor`` (N, N*m), bias removed.

        Raises DeviceTimeoutError if the answers do not arrive within ``read_timeout_s``,
        AtiSensorFault (a ProtocolError) on a critical status bit or a saturated gauge."""
        self._require_readable()
        sg = self._poll_gauges(self.config.read_timeout_s)
        w = self._m_si @ (sg - self._bias)
        if not math.isfinite(float(w @ w)):
            self.faults += 1
            raise ProtocolError(f"{self.name}: the calibration turns gauges {sg.tolist()} into a non-finite "
                                f"or absurd wrench {w.tolist()}: check the calibration matrix")
        return Wrench(self._clock.now_s(), w[:3], w[3:], "ft_sensor")

    def zero(self) -> None:
        """Average ``bias_samples`` raw samples and use them as the no-load gauge bias."""
        self._require_readable()
        self._take_bias()

    def _take_bias(self) -> None:
        n = self.config.bias_samples
        acc = np.zeros(6)
        for _ in range(n):
            acc += self._poll_gauges(self.config.read_timeout_s, "zero")
        self._bias = acc / n

    @property
    def bias_counts(self) -> np.ndarray:
        """Gauge bias (counts, sg0..sg5) subtracted from every sample."""
        return self._bias.copy()

    @property
    def matrix_si(self) -> np.ndarray:
        """6x6 matrix from gauge counts to [N, N, N, N*m, N*m, N*m] (units folded in)."""
        return self._m_si.copy()

    # ------------------------------------------------------------------ maintenance

    def read_diagnostic_adc(self, index: int) -> int:
        """Raw diagnostic ADC reading ``index`` (firmware >= 3.8)."""
        self._require_readable()
        return codec.decode_diag_adc(self._transact(
            f"read diagnostic ADC {index}", Opcode.READ_DIAG_ADC,
            codec.encode_read_diag_adc_request(index), [Opcode.READ_DIAG_ADC])[0])

    def write_base_id(self, base_id: int) -> None:
        """Store a new base id in the board (acknowledged by an empty frame). It takes effect
        at the next power-up; this driver keeps using the configured one until then."""
        self._require_readable()
        codec.decode_empty_ack("set base id", self._transact(
            "set base id", Opcode.SET_BASE_ID, codec.encode_set_base_id(base_id), [Opcode.SET_BASE_ID])[0])

    def write_bitrate(self, bitrate: int) -> None:
        """Store a new CAN bit rate (2 Mbit/s / integer) in the board; effective at the next
        power-up, when the interface must be switched to it too."""
        self._require_readable()
        code = codec.baud_code(bitrate)
        codec.decode_empty_ack("set baud rate", self._transact(
            "set baud rate", Opcode.SET_BAUD, codec.encode_set_baud(code), [Opcode.SET_BAUD])[0])

    def reset_and_restart(self, settle_s: float = 0.010) -> None:
        """Send Reset (no answer), wait ``settle_s``, then redo the whole start-up sequence
        (the board comes back on slot 0). The bias is kept."""
        self._require_readable()
        with self._lock:
            self._require_bus("reset")
            self._send(self._message(Opcode.RESET, codec.encode_reset_request()), "reset")
        time.sleep(settle_s)
        self._startup()
