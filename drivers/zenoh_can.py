"""python-can interface ``pdlor_zenoh``: CAN frames carried over Eclipse Zenoh pub/sub.

Lets a CAN driver and a simulated CAN device run in different processes (or hosts) without
vcan/SocketCAN: every bus on the same ``channel`` publishes its frames on the Zenoh key
``<key_prefix>/<channel>`` (default ``pdlor/can/<channel>``) and receives everybody else's.
Registered through the ``can.interface`` entry point, so::

    bus = can.Bus(interface="pdlor_zenoh", channel="ati0", connect=["tcp/127.0.0.1:7447"])

Sessions are real Zenoh peers from :func:`pdlor.transport.zenoh_config` (multicast scouting
off, only the given ``listen`` / ``connect`` endpoints). Delivery is reliable and ordered per
publisher (congestion control BLOCK, express); there is no arbitration or bit-time model.

Wire format of one frame (one Zenoh sample, little-endian, 23 bytes + data, no pickle)::

    u8  version (1)
    u8  flags: bit0 extended id, bit1 remote, bit2 error frame, bit3 FD, bit4 BRS, bit5 ESI
    u8  dlc (the DLC field; len(data) may differ for remote frames)
    8s  sender id (random per bus; a bus drops its own frames)
    u32 arbitration id
    f64 timestamp (sender's time.time(), seconds)
    ... data (0..64 bytes)

A burst (:meth:`ZenohCanBus.send_burst`, a pdlor extension: frames a device sends back to
back, such as the two frames of an ATI gauge answer) travels as one sample::

    u8  version (2)
    u8  n (1..255)
    n x (u8 length L, L bytes: one version-1 frame as above)

Receivers deliver the frames one by one, in order; a malformed burst is dropped whole.
"""

from __future__ import annotations

import logging
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import can
from can import BusABC, CanInitializationError, CanOperationError, Message

log = logging.getLogger(__name__)

WIRE_VERSION = 1
BURST_VERSION = 2
HEADER = struct.Struct("<BBB8sId")
FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20
DEFAULT_KEY_PREFIX = "pdlor/can"
_yield = getattr(os, "sched_yield", None) or (lambda: time.sleep(0))


def encode_frame(msg: Message, sender: bytes, timestamp: float | None = None) -> bytes:
    """One frame as bytes (see the module docstring)."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0)
             | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))
    ts = time.time() if timestamp is None else timestamp
    return HEADER.pack(WIRE_VERSION, flags, msg.dlc & 0xFF, sender, msg.arbitration_id, ts) + bytes(msg.data)


def decode_frame(buf: bytes, channel: Any = None) -> tuple[bytes, Message]:
    """``(sender id, message)``; raises ValueError on a malformed buffer."""
    if len(buf) < HEADER.size:
        raise ValueError(f"zenoh CAN frame too short: {len(buf)} bytes")
    version, flags, dlc, sender, aid, ts = HEADER.unpack_from(buf)
    if version != WIRE_VERSION:
        raise ValueError(f"zenoh CAN frame version {version}, expected {WIRE_VERSION}")
    data = buf[HEADER.size:]
    if len(data) > 64:
        raise ValueError(f"zenoh CAN frame with {len(data)} data bytes")
    msg = Message(timestamp=ts, arbitration_id=aid, is_extended_id=bool(flags & FLAG_EXTENDED),
                  is_remote_frame=bool(flags & FLAG_REMOTE), is_error_frame=bool(flags & FLAG_ERROR),
                  is_fd=bool(flags & FLAG_FD), bitrate_switch=bool(flags & FLAG_BRS),
                  error_state_indicator=bool(flags & FLAG_ESI), dlc=dlc, data=data, channel=channel,
                  is_rx=True, check=False)
    return sender, msg


def encode_burst(frames: Sequence[bytes]) -> bytes:
    """Several encoded frames (:func:`encode_frame`) as one burst sample."""
    if not 1 <= len(frames) <= 255:
        raise ValueError(f"a burst carries 1..255 frames, got {len(frames)}")
    out = bytearray((BURST_VERSION, len(frames)))
    for f in frames:
        if len(f) > 255:
            raise ValueError(f"frame of {len(f)} bytes in a burst")
        out.append(len(f))
        out += f
    return bytes(out)


def decode_sample(buf: bytes, channel: Any = None) -> list[tuple[bytes, Message]]:
    """The frames of one sample (a single frame or a burst); ValueError if malformed."""
    if not buf or buf[0] != BURST_VERSION:
        return [decode_frame(buf, channel)]
    if len(buf) < 2 or buf[1] == 0:
        raise ValueError("zenoh CAN burst without frames")
    out = []
    i = 2
    for _ in range(buf[1]):
        if i >= len(buf):
            raise ValueError("zenoh CAN burst truncated")
        n = buf[i]
        frame = buf[i + 1:i + 1 + n]
        if len(frame) != n:
            raise ValueError("zenoh CAN burst truncated")
        out.append(decode_frame(frame, channel))
        i += 1 + n
    if i != len(buf):
        raise ValueError(f"zenoh CAN burst with {len(buf) - i} trailing bytes")
    return out


class ZenohCanBus(BusABC):
    """A CAN bus whose frames travel over Zenoh.

    :param channel: bus name; all buses with the same channel (and key prefix) see each
        other's frames.
    :param listen: Zenoh endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``.
    :param connect: Zenoh endpoints to connect to.
    :param session: an open ``zenoh.Session`` to use instead of opening one (not closed on
        shutdown).
    :param key_prefix: Zenoh key prefix (default ``pdlor/can``).
    :param receive_own_messages: also deliver this bus's own frames (``is_rx=False``).
    :param rx_queue_size: frames buffered for :meth:`recv`; the oldest are dropped beyond it
        (counted in :attr:`rx_dropped`).
    :param wait_for_peer_s: block up to this long in ``__init__`` until another bus on the
        channel is reachable in another session (0: don't wait; with a shared ``session`` a
        bus in the same session counts). Raises CanInitializationError on expiry.
    :param shared_memory: Zenoh shared-memory transport (loopback only).
    :param busy_poll_s: :meth:`recv` polls the receive queue (yielding the CPU and the GIL
        between polls) for up to this long before it blocks, like Linux's ``SO_BUSY_POLL``: a
        thread that sleeps on a virtual machine's halted CPU wakes tens to hundreds of
        microseconds late. Costs CPU while waiting; 0 (default) blocks at once.
    """

    def __init__(self, channel: Any = "can0", can_filters: Any = None, *, listen: Sequence[str] = (),
                 connect: Sequence[str] = (), session: Any = None, key_prefix: str = DEFAULT_KEY_PREFIX,
                 receive_own_messages: bool = False, rx_queue_size: int = 100_000,
                 wait_for_peer_s: float = 0.0, shared_memory: bool = False, busy_poll_s: float = 0.0,
                 **kwargs: Any) -> None:
        try:
            import zenoh
        except ImportError as e:
            raise can.CanInterfaceNotImplementedError("eclipse-zenoh is not installed") from e
        from pdlor.transport import zenoh_config

        if isinstance(listen, str):
            listen = [listen]
        if isinstance(connect, str):
            connect = [connect]
        busy_poll_s = float(busy_poll_s)
        if not 0.0 <= busy_poll_s <= 0.1:
            raise CanInitializationError(f"pdlor_zenoh: busy_poll_s must be in [0, 0.1] s, got {busy_poll_s}")
        self._busy_poll_s = busy_poll_s
        self._zchannel = str(channel)
        self._key = f"{key_prefix}/{self._zchannel}"
        self._sender = os.urandom(8)
        self._receive_own = bool(receive_own_messages)
        self._rx: queue.SimpleQueue[Message | None] = queue.SimpleQueue()  # C-level, fast wake-up
        self._rx_max = max(1, int(rx_queue_size))
        self._handler: Callable[[Message], None] | None = None
        self.handler_errors = 0
        self._closed = False
        self.rx_dropped = 0
        """Frames discarded because the receive queue was full."""
        self.rx_malformed = 0
        """Samples on the key that were not valid frames."""
        self._own_session = session is None
        try:
            self._session = session if session is not None else zenoh.open(
                zenoh_config(list(listen), list(connect), shared_memory=shared_memory))
            # With its own session a bus publishes to remote sessions only, so the publisher's
            # matching status means "a peer is there" (its own subscriber would match otherwise).
            dest = zenoh.Locality.REMOTE if self._own_session else zenoh.Locality.ANY
            self._pub = self._session.declare_publisher(
                self._key, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME, express=True, allowed_destination=dest)
            self._sub = self._session.declare_subscriber(self._key, self._on_sample)
        except Exception as e:  # zenoh raises its own ZError
            self._close_transport()
            raise CanInitializationError(f"pdlor_zenoh: cannot open channel {self._zchannel!r}: {e}") from e
        if wait_for_peer_s > 0:
            deadline = time.monotonic() + wait_for_peer_s
            while not self._pub.matching_status.matching:
                if time.monotonic() > deadline:
                    self._close_transport()
                    raise CanInitializationError(
                        f"pdlor_zenoh: no peer on channel {self._zchannel!r} within {wait_for_peer_s} s "
                        f"(listen={list(listen)}, connect={list(connect)})")
                time.sleep(0.005)
        self.channel_info = f"Zenoh key {self._key} (listen={list(listen)}, connect={list(connect)})"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -------------------------------------------------------------- transport

    def _on_sample(self, sample: Any) -> None:
        try:
            frames = decode_sample(sample.payload.to_bytes(), self._zchannel)
        except ValueError:
            self.rx_malformed += 1
            return
        for sender, msg in frames:
            self._deliver(sender, msg)

    def _deliver(self, sender: bytes, msg: Message) -> None:
        if sender == self._sender:
            if not self._receive_own or self._own_session:
                return  # (with an own session, own frames are looped back in send)
        handler = self._handler
        if handler is not None and sender != self._sender:
            try:
                handler(msg)
            except Exception:  # noqa: BLE001 - a handler fault must not kill Zenoh's thread
                self.handler_errors += 1
                log.exception("pdlor_zenoh: receive handler failed")
            return
        self._enqueue(msg, own=sender == self._sender)

    def set_receive_handler(self, handler: Callable[[Message], None] | None) -> None:
        """Deliver received frames to ``handler`` on Zenoh's own thread instead of queueing them
        for :meth:`recv` (``None`` restores queueing). A pdlor extension for responders such as
        the simulated ATI board: it saves a thread hand-off per frame. Calls are serialised."""
        if handler is None:
            self._handler = None
            return
        lock = threading.Lock()

        def serialised(msg: Message) -> None:
            with lock:
                handler(msg)

        self._handler = serialised

    def _enqueue(self, msg: Message, own: bool) -> None:
        if own:
            msg.is_rx = False
        q = self._rx
        if q.qsize() >= self._rx_max:
            try:
                q.get_nowait()
                self.rx_dropped += 1
            except queue.Empty:
                pass
        q.put(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._closed:
            raise CanOperationError("pdlor_zenoh: bus is shut down")
        try:
            if timeout is not None and timeout <= 0:
                msg = self._rx.get_nowait()
            elif self._busy_poll_s > 0:
                msg = self._busy_get(timeout)
            else:
                msg = self._rx.get(timeout=timeout)
        except queue.Empty:
            return None, False
        if msg is None:  # wake-up sentinel from shutdown
            raise CanOperationError("pdlor_zenoh: bus is shut down")
        return msg, False

    def _busy_get(self, timeout: float | None) -> Message | None:
        q = self._rx
        clock = time.perf_counter
        t0 = clock()
        spin = self._busy_poll_s if timeout is None else min(self._busy_poll_s, timeout)
        end = t0 + spin
        while True:
            try:
                return q.get_nowait()
            except queue.Empty:
                if clock() >= end:
                    break
                _yield()
        rest = None if timeout is None else timeout - (clock() - t0)
        if rest is not None and rest <= 0:
            raise queue.Empty
        return q.get(timeout=rest)

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self.send_burst([msg])  # one frame travels as a plain version-1 sample

    def send_burst(self, msgs: Sequence[Message]) -> None:
        """Send frames that leave back to back as one Zenoh sample (a pdlor extension; the
        receivers see the same frames, in order, as from :meth:`send` one by one, with one
        network message and one wake-up instead of ``len(msgs)``)."""
        if self._closed:
            raise CanOperationError("pdlor_zenoh: bus is shut down")
        frames = [encode_frame(m, self._sender) for m in msgs]
        if not frames:
            return
        try:
            self._pub.put(frames[0] if len(frames) == 1 else encode_burst(frames))
        except Exception as e:
            raise CanOperationError(f"pdlor_zenoh: send failed: {e}") from e
        if self._receive_own and self._own_session:
            for f in frames:
                self._enqueue(decode_frame(f, self._zchannel)[1], own=True)

    @property
    def peer_connected(self) -> bool:
        """True while another bus on this channel is reachable."""
        return (not self._closed) and bool(self._pub.matching_status.matching)

    def _close_transport(self) -> None:
        for name in ("_sub", "_pub"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:  # noqa: BLE001 - best effort during teardown
                    pass
                setattr(self, name, None)
        sess = getattr(self, "_session", None)
        if sess is not None and self._own_session:
            try:
                sess.close()
            except Exception:  # noqa: BLE001
                pass
        self._session = None

    def shutdown(self) -> None:
        """Close the Zenoh publisher, subscriber and (own) session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._rx.put(None)  # wake a blocked recv
        try:
            self._close_transport()
        finally:
            super().shutdown()
