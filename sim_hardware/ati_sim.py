"""Simulated ATI NETCANOEM F/T board answering the real CAN protocol on any python-can bus.

It turns a physics wrench (N, N*m, frame ``ft_sensor``) into what the board would send: the
wrench in calibration units times counts-per-unit gives "counts", the inverse of the (float32,
cross-talky) calibration matrix gives the six strain-gauge readings, plus a no-load gauge offset
and optional noise, rounded and clipped to the 16-bit range (a clipped gauge reads exactly
+32767 / -32768, which is how the real board shows saturation; ATI defines no status bit for
it). The frame layouts come from :mod:`pdlor.drivers.ati_can_codec`, the same codec the driver
uses.

Behaviour copied from ATI's manual: boots on calibration slot 0 with base id 0x20 and 250 kbit/s;
echoes Set Active Calibration; an empty slot sets status bit 6; no answer to Reset (which
reselects slot 0); Set Base ID and Set Baud answer with an empty frame and take effect only at
the next :meth:`SimAtiNetCanOem.power_cycle`; counts-per-unit and unit codes are answered from
firmware 3.7, diagnostic ADC from 3.8 (older firmware stays silent, as an old board would not
know the opcode). Unknown opcodes and requests of the wrong length are ignored (counted).

Fault injection: :attr:`status_bits` (OR-ed into every status word; bit 15 is added
automatically), :meth:`force_gauge` (e.g. a saturated gauge), :meth:`drop_answers`,
:attr:`silent` (stop answering), :attr:`answer_delay_s`, :meth:`inject_before_answer` (junk
frames on the bus in the middle of a transaction), :attr:`answers_reversed` (multi-frame answers
sent last frame first).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import numbers
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pdlor.drivers import ati_can_codec as codec
from pdlor.drivers.ati_can_codec import Opcode
from pdlor.errors import LimitViolation, ProtocolError

log = logging.getLogger(__name__)

WrenchSource = Callable[[], np.ndarray]
"""Returns the wrench on the sensor ``[fx, fy, fz, tx, ty, tz]`` in N and N*m, frame
``ft_sensor``."""


def zero_wrench() -> np.ndarray:
    return np.zeros(6)


def constant_wrench(w: Sequence[float]) -> WrenchSource:
    """A source that always returns ``w`` (N, N*m, ``ft_sensor``)."""
    arr = np.asarray(w, dtype=np.float64).reshape(6)
    return lambda: arr.copy()


def gauge_sensitivity_mini45(seed: int = 0, crosstalk: float = 0.04) -> np.ndarray:
    """A plausible 6x6 map from wrench (N, N*m) to gauge counts for a Mini45-sized transducer:
    three radial beams at 0/120/240 degrees, one shear and one bending gauge pair each (gauges
    sg0..sg5 = shear0, bend0, shear1, bend1, shear2, bend2), full scale (290 N, 580 N, 10 N*m)
    around 15 000 counts, plus ``crosstalk`` (relative, seeded) coupling between all axes."""
    rng = np.random.default_rng(seed)
    g = np.zeros((6, 6))
    shear_n, shear_tz, bend_fz, bend_t = 52.0, 900.0, 26.0, 1400.0  # counts per N or N*m
    for k, th in enumerate((0.0, 2 * math.pi / 3, 4 * math.pi / 3)):
        g[2 * k] = [-math.sin(th) * shear_n, math.cos(th) * shear_n, 0, 0, 0, shear_tz]
        g[2 * k + 1] = [0, 0, bend_fz, math.sin(th) * bend_t, -math.cos(th) * bend_t, 0]
    col_scale = np.abs(g).max(axis=0)
    g += crosstalk * rng.standard_normal((6, 6)) * col_scale[None, :]
    return g


@dataclass
class SimCalibration:
    """One calibration slot: ``counts = matrix @ sg``; force = counts[:3] / counts_per_force in
    unit ``force_unit_code``, torque likewise."""

    matrix: np.ndarray
    counts_per_force: int = 1_000_000
    counts_per_torque: int = 1_000_000
    force_unit_code: int = 2
    torque_unit_code: int = 3

    def __post_init__(self) -> None:
        self.matrix = np.asarray(self.matrix, dtype=np.float32).reshape(6, 6)
        fu, tu = codec.force_unit(self.force_unit_code), codec.torque_unit(self.torque_unit_code)
        scale = np.array([fu.to_si / self.counts_per_force] * 3 + [tu.to_si / self.counts_per_torque] * 3)
        m_si = scale[:, None] * self.matrix.astype(np.float64)  # SI per gauge count
        self.gauges_per_si = np.linalg.inv(m_si)
        """Inverse of the float32 matrix as transmitted (so a host recovers the wrench exactly
        up to gauge rounding)."""

    @classmethod
    def mini45_like(cls, seed: int = 0, force_unit_code: int = 2, torque_unit_code: int = 3,
                    counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                    crosstalk: float = 0.04) -> SimCalibration:
        """A realistic calibration built from :func:`gauge_sensitivity_mini45`, expressed in
        the given units and counts-per-unit."""
        m_si = np.linalg.inv(gauge_sensitivity_mini45(seed, crosstalk))  # SI per gauge count
        fu, tu = codec.force_unit(force_unit_code), codec.torque_unit(torque_unit_code)
        to_cal = np.array([counts_per_force / fu.to_si] * 3 + [counts_per_torque / tu.to_si] * 3)
        return cls(to_cal[:, None] * m_si, counts_per_force, counts_per_torque, force_unit_code,
                   torque_unit_code)


DIAG_ADC_DEFAULTS = {0: 32768, 1: 0, 2: 25000, 3: 40000, 4: 32768, 5: 0}
"""Raw diagnostic ADC values answered by index (arbitrary but plausible, fw >= 3.8)."""


@dataclass
class _Pending:
    base_id: int | None = None
    baud_code: int | None = None


class SimAtiNetCanOem:
    """The simulated board. ``bus``: a python-can bus the board sits on (it must not receive
    its own frames). Call :meth:`start` to answer in a background thread, or :meth:`handle`
    per received frame to drive it yourself."""

    def __init__(self, bus: Any, wrench_source: WrenchSource | None = None,
                 calibrations: dict[int, SimCalibration] | None = None, serial: str = "FT45123",
                 firmware: tuple[int, int, int] = (3, 8, 1), base_id: int = codec.DEFAULT_BASE_ID,
                 bitrate: int = codec.DEFAULT_BITRATE, gauge_offset_counts: Sequence[float] | None = None,
                 noise_counts_std: float = 0.0, seed: int = 0) -> None:
        import can

        self._can = can
        self.bus = bus
        self.wrench_source: WrenchSource = wrench_source or zero_wrench
        self.calibrations = calibrations if calibrations is not None else {0: SimCalibration.mini45_like(seed)}
        self.serial = serial
        self.firmware = firmware
        self.base_id = base_id
        self.bitrate = bitrate
        self._rng = np.random.default_rng(seed)
        self.gauge_offset_counts = (np.asarray(gauge_offset_counts, dtype=np.float64)
                                    if gauge_offset_counts is not None
                                    else np.round(self._rng.normal(0.0, 250.0, 6)))
        self.noise_counts_std = float(noise_counts_std)
        self.slot = 0
        self.status_bits = 0
        """Injected status bits, OR-ed into every Read SG answer."""
        self.silent = False
        """True: the board stops answering (but still receives)."""
        self.answers_reversed = False
        """True: multi-frame answers go out last frame first (a board or gateway that reorders)."""
        self.answer_delay_s = 0.0
        self._forced: dict[int, int] = {}
        self._drop = 0
        self._junk: list[tuple[int, bytes]] = []
        self._pending = _Pending()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.requests = 0
        self.bad_requests = 0
        self.handler_errors = 0
        """Requests that failed inside the board (e.g. a non-finite wrench from the source):
        logged, not answered; the board keeps serving."""
        self.polls = 0
        self.resets = 0

    # ------------------------------------------------------------------ fault hooks

    def force_gauge(self, index: int, counts: int | None) -> None:
        """Pin gauge ``index`` to ``counts`` (e.g. 32767 = saturated); None releases it."""
        if isinstance(index, bool) or not isinstance(index, numbers.Integral) or not 0 <= index < codec.N_GAUGES:
            raise LimitViolation(f"force_gauge: index must be 0..5, got {index!r}")
        if counts is not None and (isinstance(counts, bool) or not isinstance(counts, numbers.Integral)
                                   or not codec.GAUGE_MIN <= counts <= codec.GAUGE_MAX):
            raise LimitViolation(f"force_gauge: counts must be an integer in {codec.GAUGE_MIN}..{codec.GAUGE_MAX} "
                                 f"(what a 16-bit gauge can read), got {counts!r}")
        with self._lock:
            if counts is None:
                self._forced.pop(index, None)
            else:
                self._forced[index] = int(counts)

    def drop_answers(self, n: int = 1) -> None:
        """Swallow the answers to the next ``n`` requests."""
        with self._lock:
            self._drop += int(n)

    def inject_before_answer(self, frames: Sequence[tuple[int, bytes]]) -> None:
        """Send these ``(arbitration_id, data)`` frames just before the next answer."""
        with self._lock:
            self._junk.extend((int(i), bytes(d)) for i, d in frames)

    def power_cycle(self) -> None:
        """Reboot: pending base id / baud rate take effect, slot 0 is selected."""
        with self._lock:
            if self._pending.base_id is not None:
                self.base_id = self._pending.base_id
            if self._pending.baud_code is not None:
                self.bitrate = codec.bitrate_of_code(self._pending.baud_code)
            self._pending = _Pending()
            self.slot = 0

    @property
    def pending_base_id(self) -> int | None:
        return self._pending.base_id

    @property
    def pending_bitrate(self) -> int | None:
        c = self._pending.baud_code
        return None if c is None else codec.bitrate_of_code(c)

    # ------------------------------------------------------------------ physics -> gauges

    def gauges(self) -> tuple[int, np.ndarray]:
        """The status word and gauges sg0..sg5 the board would send now."""
        status = self.status_bits
        cal = self.calibrations.get(self.slot)
        w = np.asarray(self.wrench_source(), dtype=np.float64).reshape(6)
        if not math.isfinite(float(w @ w)):  # (also refuses |w| > 1e154: far past any gauge)
            raise ProtocolError(f"wrench source returned a non-finite wrench {w.tolist()}")
        if cal is None:
            status |= codec.Status.BAD_ACTIVE_CALIBRATION
            sg = self.gauge_offset_counts.copy()
        else:
            sg = cal.gauges_per_si @ w + self.gauge_offset_counts
        if self.noise_counts_std > 0:
            sg = sg + self._rng.normal(0.0, self.noise_counts_std, 6)
        sg = np.clip(np.rint(sg), codec.GAUGE_MIN, codec.GAUGE_MAX).astype(np.int64)
        for i, c in self._forced.items():
            sg[i] = c
        if status & 0x7FFF:
            status |= codec.Status.ANY_ERROR
        return int(status), sg

    # ------------------------------------------------------------------ protocol

    def _answer(self, frames: list[tuple[int, bytes]]) -> None:
        with self._lock:
            if self._drop > 0:
                self._drop -= 1
                return
            junk, self._junk = self._junk, []
        if self.answer_delay_s > 0:
            time.sleep(self.answer_delay_s)
        Msg = self._can.Message
        if self.answers_reversed:
            frames = frames[::-1]
        msgs = [Msg(arbitration_id=aid, data=data, is_extended_id=False) for aid, data in junk + frames]
        burst = getattr(self.bus, "send_burst", None)
        if burst is not None and len(msgs) > 1:
            burst(msgs)  # pdlor_zenoh: the answer's frames in one sample (same frames, in order)
        else:
            for msg in msgs:
                self.bus.send(msg)

    def handle(self, msg: Any) -> None:
        """React to one received frame. Never raises: a request that fails inside the board is
        logged and counted (:attr:`handler_errors`), and left unanswered."""
        try:
            self._handle(msg)
        except Exception as e:  # noqa: BLE001 - the board's receive thread must survive anything
            self.handler_errors += 1
            log.warning("simulated ATI board: request id %#x left unanswered: %s: %s",
                        getattr(msg, "arbitration_id", -1), type(e).__name__, e)

    def _handle(self, msg: Any) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or getattr(msg, "is_fd", False):
            return  # the board speaks classic CAN data frames only
        base, op = msg.arbitration_id >> 4, msg.arbitration_id & 0xF
        if base != self.base_id:
            return
        try:
            op = Opcode(op)
        except ValueError:
            self.bad_requests += 1
            return
        want = codec.REQUEST_DLC.get(op)
        if want is None or len(msg.data) != want or msg.dlc != want:
            self.bad_requests += 1  # an answer-only id, or a malformed request
            return
        self.requests += 1
        if self.silent:
            return
        data = bytes(msg.data)
        ident = lambda o: codec.can_id(self.base_id, o)  # noqa: E731
        if op is Opcode.READ_SG:
            self.polls += 1
            status, sg = self.gauges()
            a, b = codec.encode_sg_answer(status, sg)
            self._answer([(ident(Opcode.READ_SG), a), (ident(Opcode.READ_SG_2), b)])
        elif op is Opcode.READ_MATRIX:
            axis = data[0]
            if axis > 5:
                return  # undefined in the manual: stay silent
            cal = self.calibrations.get(self.slot)
            row = cal.matrix[axis] if cal is not None else np.zeros(6)
            p = codec.encode_matrix_row(row)
            self._answer([(ident(Opcode.READ_MATRIX), p[0]), (ident(Opcode.READ_MATRIX_2), p[1]),
                          (ident(Opcode.READ_MATRIX_3), p[2])])
        elif op is Opcode.READ_SERIAL:
            self._answer([(ident(op), codec.encode_serial(self.serial))])
        elif op is Opcode.SET_ACTIVE_CALIBRATION:
            if data[0] >= codec.N_CAL_SLOTS:
                return
            self.slot = data[0]
            self._answer([(ident(op), codec.encode_calibration_echo(self.slot))])
        elif op is Opcode.READ_COUNTS_PER_UNIT:
            if self.firmware[:2] < codec.FIRMWARE_COUNTS_PER_UNIT:
                return
            cal = self.calibrations.get(self.slot)
            cpf, cpt = (cal.counts_per_force, cal.counts_per_torque) if cal else (0, 0)
            self._answer([(ident(op), codec.encode_counts_per_unit(cpf, cpt))])
        elif op is Opcode.READ_UNIT_CODES:
            if self.firmware[:2] < codec.FIRMWARE_COUNTS_PER_UNIT:
                return
            cal = self.calibrations.get(self.slot)
            fc, tc = (cal.force_unit_code, cal.torque_unit_code) if cal else (0, 0)
            self._answer([(ident(op), codec.encode_unit_codes(fc, tc))])
        elif op is Opcode.READ_DIAG_ADC:
            if self.firmware[:2] < codec.FIRMWARE_DIAG_ADC:
                return
            self._answer([(ident(op), codec.encode_diag_adc(DIAG_ADC_DEFAULTS.get(data[0], 0)))])
        elif op is Opcode.RESET:
            self.resets += 1
            self.slot = 0  # no answer
        elif op is Opcode.SET_BASE_ID:
            self._pending.base_id = data[0] & codec.MAX_BASE_ID
            self._answer([(ident(op), codec.encode_empty_ack())])
        elif op is Opcode.SET_BAUD:
            self._pending.baud_code = data[0]
            self._answer([(ident(op), codec.encode_empty_ack())])
        elif op is Opcode.READ_FIRMWARE:
            self._answer([(ident(op), codec.encode_firmware(*self.firmware))])

    # ------------------------------------------------------------------ thread

    def _run(self) -> None:
        bus = self.bus
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except self._can.CanError as e:
                if not self._stop.is_set():
                    log.error("simulated ATI board: the bus failed, the board stops answering: %s", e)
                return
            if msg is not None and msg.is_rx:
                self.handle(msg)

    def start(self) -> SimAtiNetCanOem:
        """Answer frames: directly on the bus's receive thread when the bus offers a receive
        handler (pdlor_zenoh: one thread hand-off less per frame), else in a background thread
        reading ``bus.recv``."""
        set_handler = getattr(self.bus, "set_receive_handler", None)
        if set_handler is not None:
            self._stop.clear()
            set_handler(self._on_frame)
            self._direct = True
            return self
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-ati-netcanoem", daemon=True)
            self._thread.start()
        return self

    def _on_frame(self, msg: object) -> None:
        if not self._stop.is_set() and getattr(msg, "is_rx", True):
            self.handle(msg)  # type: ignore[arg-type]

    def stop(self) -> None:
        self._stop.set()
        if getattr(self, "_direct", False):
            self.bus.set_receive_handler(None)
            self._direct = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> SimAtiNetCanOem:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ----------------------------------------------------------------------------- CLI


@dataclass
class _SineSource:
    """``base`` plus ``amp * sin(2 pi f t)`` on every axis (N, N*m)."""

    base: np.ndarray
    amp: np.ndarray
    freq_hz: float
    t0: float = field(default_factory=time.monotonic)

    def __call__(self) -> np.ndarray:
        return self.base + self.amp * math.sin(2 * math.pi * self.freq_hz * (time.monotonic() - self.t0))


def _firmware_arg(text: str) -> tuple[int, int, int]:
    try:
        major, minor, build = (int(x) for x in text.split("."))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MAJOR.MINOR.BUILD, got {text!r}") from None
    if not (0 <= major < 256 and 0 <= minor < 256 and 0 <= build < 65536):
        raise argparse.ArgumentTypeError(f"firmware {text!r} out of range (u8.u8.u16)")
    return major, minor, build


def main(argv: list[str]) -> int:
    """``pdlor sim ati``: a simulated board on a CAN bus until SIGINT/SIGTERM."""
    p = argparse.ArgumentParser(prog="pdlor sim ati", description=__doc__.split("\n\n")[0])
    p.add_argument("--interface", default="pdlor_zenoh", help="python-can interface (default pdlor_zenoh)")
    p.add_argument("--channel", default="ati0", help="python-can channel (default ati0)")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on (pdlor_zenoh)")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to (pdlor_zenoh)")
    p.add_argument("--base-id", type=lambda s: int(s, 0), default=codec.DEFAULT_BASE_ID,
                   help="7-bit base id, e.g. 0x20 (default)")
    p.add_argument("--firmware", type=_firmware_arg, default=(3, 8, 1), help="MAJOR.MINOR.BUILD (default 3.8.1)")
    p.add_argument("--serial", default="FT45123")
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration matrix and offsets")
    p.add_argument("--gauge-offset", type=float, nargs=6, default=None, metavar="C",
                   help="no-load gauge offsets in counts (default: seeded random, ~250 counts)")
    p.add_argument("--noise-counts", type=float, default=0.0, help="gauge noise std (counts)")
    p.add_argument("--wrench", type=float, nargs=6, default=[0.0] * 6, metavar=("FX", "FY", "FZ", "TX", "TY", "TZ"),
                   help="constant wrench in N, N*m (frame ft_sensor)")
    p.add_argument("--sine-amp", type=float, nargs=6, default=None, metavar="A",
                   help="add A*sin(2 pi f t) per axis (simple time model)")
    p.add_argument("--sine-hz", type=float, default=0.5)
    p.add_argument("--duration-s", type=float, default=0.0, help="exit after this long (0: run until signalled)")
    a = p.parse_args(argv)
    if not 0 <= a.base_id <= codec.MAX_BASE_ID:
        p.error(f"--base-id must be 0..0x7F, got {a.base_id:#x}")
    if not (math.isfinite(a.duration_s) and 0.0 <= a.duration_s <= 1e7):
        p.error(f"--duration-s must be in [0, 1e7] s (0: until signalled), got {a.duration_s!r}")
    if a.seed < 0:
        p.error(f"--seed must be >= 0, got {a.seed}")
    if not a.channel:
        p.error("--channel must not be empty")
    for name in ("wrench", "sine_amp", "gauge_offset"):
        v = getattr(a, name)
        if v is not None and not all(math.isfinite(x) for x in v):
            p.error(f"--{name.replace('_', '-')} must be finite numbers, got {v}")
    if not (math.isfinite(a.noise_counts) and a.noise_counts >= 0.0) or not math.isfinite(a.sine_hz):
        p.error("--noise-counts must be finite and >= 0, --sine-hz finite")

    import can

    kwargs: dict[str, Any] = {}
    if a.interface == "pdlor_zenoh":
        kwargs = {"listen": a.listen, "connect": a.connect}
    base = np.array(a.wrench, dtype=np.float64)
    source: WrenchSource = (_SineSource(base, np.array(a.sine_amp), a.sine_hz) if a.sine_amp
                            else constant_wrench(base))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bus = can.Bus(interface=a.interface, channel=a.channel, ignore_config=True, **kwargs)
    except Exception as e:  # noqa: BLE001 - python-can raises what the interface raises
        print(f"pdlor sim ati: cannot open CAN interface {a.interface!r} channel {a.channel!r}: "
              f"{type(e).__name__}: {e}", file=sys.stderr)
        return 1
    try:
        sim = SimAtiNetCanOem(bus, source, calibrations={0: SimCalibration.mini45_like(a.seed)},
                              serial=a.serial, firmware=a.firmware, base_id=a.base_id,
                              gauge_offset_counts=a.gauge_offset, noise_counts_std=a.noise_counts,
                              seed=a.seed)
        with sim:
            print(json.dumps({"ready": True, "interface": a.interface, "channel": a.channel,
                              "base_id": a.base_id}), flush=True)
            stop.wait(a.duration_s if a.duration_s > 0 else None)
        print(json.dumps({"requests": sim.requests, "polls": sim.polls, "bad_requests": sim.bad_requests}),
              flush=True)
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
