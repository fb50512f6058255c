"""RTDE server (port 30004) of the simulated UR controller, protocol version 2.

Per connection: one reader thread answers every request with exactly one reply (clients block
on it), keeps that connection's output recipe and its input recipes (ids 1, 2, 3 ... in the
order they were accepted, per connection), and applies ``U`` packages to the controller's
inputs. After ``S`` the reply goes out first; from then on the controller's cycle pushes one
``U`` package per due cycle (``control_hz / frequency`` cycles apart, so 500 Hz sends every
2 ms cycle) through :meth:`RtdeServer.on_cycle`, without blocking: a client that does not read
loses packages (as on the real controller) rather than stalling the cycle. If the controller
cycle stalls, a resend thread keeps sending the last state every ``stale_resend_s`` so that no
client ever sees a 2.5 s gap (SDU's ur_rtde disconnects then).

Input ownership is server-wide: a field that one connection has in an accepted input recipe is
``IN_USE`` for every other connection until the owner disconnects. Fields may overlap between
recipes of the same connection.

Malformed input never closes a connection when the framing survives it: a ``U`` package of the
wrong length or for an unknown recipe is dropped and counted (:attr:`RtdeServer.stats`);
requests with a malformed payload are answered with a refusal. Only a size field below 3 (the
stream cannot be framed any more) closes the connection.

The server depends only on :class:`RtdeBackend`, which the simulated controller implements.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from pdlor.drivers import rtde_codec as rc
from pdlor.errors import ProtocolError
from pdlor.sim_hardware.tcp_server import ThreadedTcpServer

log = logging.getLogger(__name__)

Snapshot = dict
"""One controller cycle's readable state: field name -> value, plus the register arrays under
``_out_int``, ``_out_double``, ``_out_bits``, ``_in_int``, ``_in_double``, ``_in_bits`` and the
cycle counter under ``_cycle``."""

_ARRAY_FIELDS = {
    ("output", "int"): "_out_int",
    ("output", "double"): "_out_double",
    ("output", "bit"): "_out_bits",
    ("input", "int"): "_in_int",
    ("input", "double"): "_in_double",
    ("input", "bit"): "_in_bits",
}


class RtdeBackend(Protocol):
    """What the RTDE server needs from a controller."""

    version: rc.ControllerVersion
    control_hz: float

    def wait_cycle(self, cycle: int, timeout_s: float) -> tuple[Snapshot, bool]:
        """Snapshot of cycle ``>= cycle``; on timeout the latest one. Returns (snapshot, fresh)."""

    def apply_inputs(self, setters: Sequence[tuple[str, int]], values: Sequence[object]) -> None:
        """Write one decoded input recipe (``setters`` from :func:`compile_input_setters`)."""


def compile_output_getters(names: Sequence[str], types: Sequence[str]) -> list[tuple[str, int, int]]:
    """Per field ``(snapshot key, array index or -1, width)`` for fast flattening."""
    out = []
    for n, t in zip(names, types, strict=True):
        width = rc.TYPE_FORMATS[t][1]
        m = rc._REGISTER.match(n)
        if m is not None:
            idx = int(m.group(3)) - (64 if m.group(2) == "bit" else 0)
            out.append((_ARRAY_FIELDS[(m.group(1), m.group(2))], idx, width))
        else:
            out.append((n, -1, width))
    return out


def compile_input_setters(names: Sequence[str]) -> list[tuple[str, int]]:
    """Per input field ``(kind, index)``: kind ``int``/``double``/``bit`` (register arrays) or
    ``other`` with index -1 (named input)."""
    out = []
    for n in names:
        m = rc._REGISTER.match(n)
        if m is not None and m.group(1) == "input":
            idx = int(m.group(3)) - (64 if m.group(2) == "bit" else 0)
            out.append((m.group(2), idx))
        else:
            out.append(("other:" + n, -1))
    return out


def flatten_snapshot(snap: Snapshot, getters: Sequence[tuple[str, int, int]]) -> list:
    flat: list = []
    append, extend = flat.append, flat.extend
    for key, idx, width in getters:
        v = snap[key] if idx < 0 else snap[key][idx]
        if width == 1:
            append(v)
        else:
            extend(v)
    return flat


@dataclass
class ServerStats:
    """Counters for tests and diagnostics."""

    connections: int = 0
    dropped_data_packages: int = 0
    unknown_packages: int = 0
    refused_requests: int = 0
    in_use_refusals: int = 0
    handler_errors: int = 0
    """Requests that failed inside the server (a bug, logged with its traceback): the
    connection is closed, the server keeps serving the others."""
    last_drop_reason: str = ""


@dataclass
class _InputRecipe:
    recipe: rc.Recipe
    setters: list[tuple[str, int]]


@dataclass
class _Connection:
    sock: socket.socket
    peer: str
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    protocol_version: int = 0
    output: rc.Recipe | None = None
    output_getters: list[tuple[str, int, int]] = field(default_factory=list)
    frequency_hz: float = 0.0
    inputs: dict[int, _InputRecipe] = field(default_factory=dict)
    next_input_id: int = 1
    owned: set[str] = field(default_factory=set)
    streaming: bool = False
    step_cycles: float = 1.0
    next_cycle: float = 0.0
    last_send_s: float = 0.0
    pending: bytes = b""
    skipped: int = 0
    closed: bool = False

    def send(self, data: bytes) -> None:
        """Blocking send of a reply (after any partly sent data package)."""
        with self.send_lock:
            if self.pending:
                self.sock.sendall(self.pending)
                self.pending = b""
            self.sock.sendall(data)

    def push(self, make: Callable[[], bytes]) -> bool:
        """Non-blocking send of one data package; False if it had to be skipped."""
        if not self.send_lock.acquire(blocking=False):
            self.skipped += 1
            return False
        try:
            sock = self.sock
            if self.pending:
                n = sock.send(self.pending, socket.MSG_DONTWAIT)
                self.pending = self.pending[n:]
                if self.pending:
                    self.skipped += 1
                    return False
            pkg = make()
            n = sock.send(pkg, socket.MSG_DONTWAIT)
            if n < len(pkg):
                self.pending = pkg[n:]
            self.last_send_s = time.monotonic()
            return True
        except BlockingIOError:
            self.skipped += 1
            return False
        finally:
            self.send_lock.release()


class RtdeServer(ThreadedTcpServer):
    """TCP RTDE server. ``start()`` binds and serves in background threads; ``stop()`` closes
    every connection and joins the threads."""

    backlog = 16
    thread_name = "rtde"

    def __init__(self, backend: RtdeBackend, host: str = "127.0.0.1", port: int = 30004, *,
                 max_frequency_hz: float | None = None, stale_resend_s: float = 0.1) -> None:
        super().__init__(host, port)
        self.backend = backend
        self.max_frequency_hz = float(max_frequency_hz or (500.0 if backend.version.major > 3 else 125.0))
        self.stale_resend_s = float(stale_resend_s)
        self.stats = ServerStats()
        self._lock = threading.Lock()
        self._owners: dict[str, _Connection] = {}
        self._claimed_at: dict[str, float] = {}
        self._conns: list[_Connection] = []
        self._resend_thread: threading.Thread | None = None
        self._streaming: tuple[_Connection, ...] = ()
        self._running = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        super().start()
        self._resend_thread = threading.Thread(target=self._resend_loop, name=f"rtde-resend:{self.port}", daemon=True)
        self._resend_thread.start()

    def stop(self) -> None:
        self._running = False
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            self._close(c)
        super().stop()
        if self._resend_thread is not None:
            self._resend_thread.join(2.0)

    @property
    def owners(self) -> dict[str, str]:
        """Input field -> peer address of the connection that owns it (a copy)."""
        with self._lock:
            return {k: c.peer for k, c in self._owners.items()}

    def claimed_at(self, name: str) -> float | None:
        """When the current owner of input ``name`` claimed it (monotonic s); None if free."""
        with self._lock:
            return self._claimed_at.get(name) if name in self._owners else None

    @property
    def connection_count(self) -> int:
        with self._lock:
            return len(self._conns)

    # ------------------------------------------------------------------ connections

    def _serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = _Connection(sock, f"{addr[0]}:{addr[1]}")
        with self._lock:
            self._conns.append(conn)
            self.stats.connections += 1
        self._serve_connection(conn)

    def _close(self, conn: _Connection) -> None:
        with self._lock:
            if conn.closed:
                return
            conn.closed = True
            for name in conn.owned:
                if self._owners.get(name) is conn:
                    del self._owners[name]
            conn.owned.clear()
            if conn in self._conns:
                self._conns.remove(conn)
            conn.streaming = False
            self._streaming = tuple(c for c in self._streaming if c is not conn)
        try:
            conn.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        conn.sock.close()

    def _serve_connection(self, conn: _Connection) -> None:
        reader = rc.PackageReader()
        try:
            while self._running and not conn.closed:
                data = conn.sock.recv(65536)
                if not data:
                    break
                for ptype, payload in reader.feed(data):
                    try:
                        self._handle(conn, ptype, payload)
                    except (ProtocolError, OSError):
                        raise
                    except Exception:  # noqa: BLE001 - one bad request must not kill the thread unseen
                        self.stats.handler_errors += 1
                        log.exception("rtde %s: package type %d (%d bytes) failed in the server; closing "
                                      "this connection", conn.peer, ptype, len(payload))
                        return
        except ProtocolError as e:
            log.warning("rtde %s: unframeable stream, closing: %s", conn.peer, e)
        except OSError:
            pass
        finally:
            self._close(conn)

    # ------------------------------------------------------------------ requests

    def _handle(self, conn: _Connection, ptype: int, payload: bytes) -> None:
        P = rc.PackageType
        if ptype == P.DATA_PACKAGE:
            self._on_data(conn, payload)
        elif ptype == P.REQUEST_PROTOCOL_VERSION:
            try:
                v = rc.decode_request_protocol_version(payload)
            except ProtocolError:
                v = -1
            ok = v == rc.PROTOCOL_VERSION
            if ok:
                conn.protocol_version = v
            else:
                self.stats.refused_requests += 1
            conn.send(rc.encode_accepted(P.REQUEST_PROTOCOL_VERSION, ok))
        elif ptype == P.GET_URCONTROL_VERSION:
            conn.send(rc.encode_urcontrol_version(self.backend.version))
        elif ptype == P.CONTROL_PACKAGE_SETUP_OUTPUTS:
            self._on_setup_outputs(conn, payload)
        elif ptype == P.CONTROL_PACKAGE_SETUP_INPUTS:
            self._on_setup_inputs(conn, payload)
        elif ptype == P.CONTROL_PACKAGE_START:
            ok = conn.output is not None
            # the reply must reach the client before the first data package
            conn.send(rc.encode_accepted(P.CONTROL_PACKAGE_START, ok))
            if ok:
                self._start_stream(conn)
        elif ptype == P.CONTROL_PACKAGE_PAUSE:
            self._stop_stream(conn)
            conn.send(rc.encode_accepted(P.CONTROL_PACKAGE_PAUSE, True))
        elif ptype == P.TEXT_MESSAGE:
            try:
                m = rc.decode_text_message(payload)
                log.info("rtde %s says [%s] %s: %s", conn.peer, m.level.name, m.source, m.message)
            except ProtocolError:
                self.stats.unknown_packages += 1
        else:
            self.stats.unknown_packages += 1
            log.debug("rtde %s: ignored package type %d (%d bytes)", conn.peer, ptype, len(payload))

    def _on_setup_outputs(self, conn: _Connection, payload: bytes) -> None:
        P = rc.PackageType.CONTROL_PACKAGE_SETUP_OUTPUTS
        try:
            freq, names = rc.decode_setup_outputs(payload)
        except ProtocolError as e:
            self.stats.refused_requests += 1
            log.warning("rtde %s: bad output setup: %s", conn.peer, e)
            conn.send(rc.encode_setup_reply(P, 0, []))
            return
        version = self.backend.version
        types = [rc.output_field_type(n, version) or rc.NOT_FOUND for n in names]
        if not names or rc.NOT_FOUND in types:
            self.stats.refused_requests += 1
            self._send_setup_reply(conn, P, 0, types)
            return
        try:
            recipe = rc.Recipe(1, tuple(names), tuple(types))
        except ProtocolError as e:
            self.stats.refused_requests += 1
            log.warning("rtde %s: output setup refused: %s", conn.peer, e)
            self._send_setup_reply(conn, P, 0, types)
            return
        if not (math.isfinite(freq) and 0.0 < freq <= self.max_frequency_hz):
            freq = self.max_frequency_hz
        was_streaming = conn.streaming
        if was_streaming:
            self._stop_stream(conn)
        conn.output = recipe
        conn.output_getters = compile_output_getters(names, types)
        conn.frequency_hz = freq
        self._send_setup_reply(conn, P, 1, types)
        if was_streaming:
            self._start_stream(conn)

    def _on_setup_inputs(self, conn: _Connection, payload: bytes) -> None:
        P = rc.PackageType.CONTROL_PACKAGE_SETUP_INPUTS
        try:
            names = rc.decode_setup_inputs(payload)
        except ProtocolError:
            names = []
        with self._lock:
            types = []
            for n in names:
                t = rc.input_field_type(n)
                if t is None:
                    types.append(rc.NOT_FOUND)
                elif self._owners.get(n, conn) is not conn:
                    types.append(rc.IN_USE)
                else:
                    types.append(t)
            ok = bool(names) and rc.NOT_FOUND not in types and rc.IN_USE not in types
            recipe = None
            why = ""
            rid = conn.next_input_id
            if ok and rid > 255:
                ok, why = False, "all 255 input recipe ids of this connection are used"
            if ok:
                try:
                    recipe = rc.Recipe(rid, tuple(names), tuple(types))
                except ProtocolError as e:
                    ok, why = False, str(e)
            if ok:  # claim the fields only for a recipe that is granted
                now = time.monotonic()
                for n in names:
                    self._owners[n] = conn
                    self._claimed_at[n] = now
                    conn.owned.add(n)
        if not ok or recipe is None:
            self.stats.refused_requests += 1
            if rc.IN_USE in types:
                self.stats.in_use_refusals += 1
            if why:
                log.warning("rtde %s: input setup refused: %s", conn.peer, why)
            self._send_setup_reply(conn, P, 0, types)
            return
        conn.next_input_id += 1
        conn.inputs[rid] = _InputRecipe(recipe, compile_input_setters(names))
        self._send_setup_reply(conn, P, rid, types)

    def _send_setup_reply(self, conn: _Connection, ptype: int, rid: int, types: list[str]) -> None:
        """The reply, or (when the types of a huge request do not fit one package) a refusal
        without types."""
        try:
            reply = rc.encode_setup_reply(ptype, rid, types)
        except ProtocolError:
            reply = rc.encode_setup_reply(ptype, 0, [])
        conn.send(reply)

    def _drop(self, conn: _Connection, reason: str) -> None:
        self.stats.dropped_data_packages += 1
        self.stats.last_drop_reason = reason
        if self.stats.dropped_data_packages <= 20 or self.stats.dropped_data_packages % 1000 == 0:
            log.warning("rtde %s: dropped data package (%s)", conn.peer, reason)

    def _on_data(self, conn: _Connection, payload: bytes) -> None:
        if not payload:
            self._drop(conn, "empty data package")
            return
        rid = payload[0]
        entry = conn.inputs.get(rid)
        if entry is None:
            self._drop(conn, f"unknown input recipe {rid}")
            return
        r = entry.recipe
        if len(payload) != r.payload_size:
            self._drop(conn, f"recipe {rid}: expected {r.payload_size} bytes, got {len(payload)}")
            return
        flat = r.struct.unpack(payload)
        values: list[object] = []
        i = 1
        for w in r.widths:
            values.append(flat[i] if w == 1 else flat[i: i + w])
            i += w
        self.backend.apply_inputs(entry.setters, values)

    # ------------------------------------------------------------------ streaming

    def _start_stream(self, conn: _Connection) -> bool:
        if conn.output is None:
            return False
        if conn.streaming:
            return True
        snap, _ = self.backend.wait_cycle(0, 0.0)
        conn.step_cycles = self.backend.control_hz / conn.frequency_hz
        conn.next_cycle = float(snap["_cycle"]) + conn.step_cycles
        conn.last_send_s = time.monotonic()
        with self._lock:
            if conn.closed:
                return False
            conn.streaming = True
            self._streaming = (*self._streaming, conn)
        return True

    def _stop_stream(self, conn: _Connection) -> None:
        with self._lock:
            conn.streaming = False
            self._streaming = tuple(c for c in self._streaming if c is not conn)

    def _push(self, conn: _Connection, snap: Snapshot) -> None:
        recipe, getters = conn.output, conn.output_getters
        if recipe is None:
            return
        try:
            conn.push(lambda: recipe.pack_flat(flatten_snapshot(snap, getters)))
        except OSError:
            threading.Thread(target=self._close, args=(conn,), daemon=True).start()
        except Exception:  # noqa: BLE001 - a bad value must not pass silently
            log.exception("rtde %s: cannot pack the output recipe; closing", conn.peer)
            threading.Thread(target=self._close, args=(conn,), daemon=True).start()

    def on_cycle(self, snap: Snapshot) -> None:
        """Called by the controller after each cycle: send to every stream that is due."""
        c = snap["_cycle"]
        for conn in self._streaming:
            if c + 1e-9 >= conn.next_cycle:
                conn.next_cycle += conn.step_cycles
                if conn.next_cycle <= c:  # fell behind: skip to the newest
                    conn.next_cycle = c + conn.step_cycles
                self._push(conn, snap)

    def _resend_loop(self) -> None:
        """Keep every stream alive while the controller cycle stalls (stale state). A stream
        counts as stale after ``stale_resend_s`` or one and a half of its own periods without a
        package, whichever is longer: a 2 Hz stream is not filled up to 10 Hz."""
        period = self.stale_resend_s
        while self._running:
            time.sleep(period / 2.0)
            now = time.monotonic()
            stale = [c for c in self._streaming
                     if now - c.last_send_s > max(period, 1.5 / c.frequency_hz)]
            if stale:
                snap, _ = self.backend.wait_cycle(0, 0.0)
                for conn in stale:
                    self._push(conn, snap)
