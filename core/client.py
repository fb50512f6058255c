"""Policy client: talks to one ``pdlor daemon`` over Zenoh (keys and payloads from
:mod:`pdlor.messages`).

    >>> from pdlor.client import RobotClient
    >>> with RobotClient.connect("ur10", ["tcp/127.0.0.1:7447"]) as robot:   # doctest: +SKIP
    ...     print(robot.info()["robot_model"])
    ...     st = robot.wait_state()
    ...     robot.move_joint(st.q_rad + [0.1, 0, 0, 0, 0, 0], wait=True)

:meth:`RobotClient.connect` fails with :class:`~pdlor.errors.NotConnectedError` within
``timeout_s`` (5 s) when no daemon of that robot answers. Commands are fire-and-forget puts;
``wait=True`` (or :meth:`RobotClient.command`) waits for the daemon's acknowledgement on
``ack`` and raises :class:`~pdlor.errors.LimitViolation` /
:class:`~pdlor.errors.SafetyStop` when it rejected the command. Streaming commands
(servo_joint, stiffness, pose_offset) are acknowledged only when rejected; the latest rejection
is in :attr:`RobotClient.last_rejection`.

Thread-safety: the latest state/wrench/frame are updated from Zenoh threads; reads return
immutable messages. Callbacks given to :meth:`subscribe_state` run on a Zenoh thread: keep
them short.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import secrets
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pdlor import messages as m
from pdlor.drivers.base import CameraIntrinsics, RgbdFrame
from pdlor.errors import (
    ConfigError,
    DeviceTimeoutError,
    LifecycleError,
    LimitViolation,
    NotConnectedError,
    PdlorError,
    ProtocolError,
    SafetyStop,
)
from pdlor.geometry import Pose
from pdlor.transport import DEFAULT_ENDPOINT, open_session

_yield_cpu: Callable[[], None] = getattr(os, "sched_yield", None) or (lambda: time.sleep(0))

_ERROR_TYPES: dict[int, type[PdlorError]] = {
    m.ErrorCode.MALFORMED: ProtocolError,
    m.ErrorCode.WRONG_CLOCK_MODE: LifecycleError,
    m.ErrorCode.REJECTED: LimitViolation,
    m.ErrorCode.INTERNAL: PdlorError,
    m.ErrorCode.TIMEOUT: DeviceTimeoutError,
    m.ErrorCode.HELD: LifecycleError,
}


def _timeout(t: float, name: str = "timeout_s") -> float:
    """A wait's length: finite and in (0, 1 day]. NaN made every ``left <= 0`` check false and
    ``wait(NaN)`` never return: the call hung for ever."""
    try:
        v = float(t)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and 0.0 < v <= 86400.0):
        raise LimitViolation(f"{name} must be a finite number of seconds in (0, 86400], got {t!r}")
    return v


def _pose7(pose: Pose | Sequence[float] | np.ndarray) -> np.ndarray:
    """[x y z qx qy qz qw] from a Pose (``T_base_tool0``), a 7-vector or a 4x4 matrix."""
    if isinstance(pose, Pose):
        if pose.frame != "base":
            raise LimitViolation(f"pose must be in 'base', got {pose.frame!r}")
        return pose.as_array()
    a = np.asarray(pose, dtype=np.float64)
    if a.shape == (4, 4):
        return Pose.from_matrix(a).as_array()
    if a.shape != (7,):
        raise LimitViolation(f"pose: expected a Pose, 7 values or a 4x4 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LimitViolation(f"pose: values must be finite, got {a.tolist()}")
    return a


class RobotClient:
    """A connection to one robot daemon. Use :meth:`connect` (or the constructor + :meth:`open`)."""

    def __init__(self, robot_id: str = m.DEFAULT_ROBOT_ID, endpoints: Sequence[str] = (DEFAULT_ENDPOINT,),
                 timeout_s: float = 5.0, shared_memory: bool = True) -> None:
        self.robot_id = m.check_robot_id(robot_id)
        self.endpoints = tuple(endpoints)
        self.timeout_s = float(timeout_s)
        if not (math.isfinite(self.timeout_s) and 0.0 < self.timeout_s <= 3600.0):
            raise ConfigError(f"timeout_s must be in (0, 3600] s, got {timeout_s!r} (NaN or inf would wait for ever)")
        self.keys = m.keys(robot_id)
        self._step_timeout_s = max(self.timeout_s, 30.0)
        """How long ``step`` waits when not told (a step is ticks of physics, not a message)."""
        self._shm = shared_memory
        self._session: Any = None
        self._decls: list[Any] = []
        self._pubs: dict[m.MsgType, Any] = {}
        self._lock = threading.Lock()
        self._state: m.ArmStateMsg | None = None
        self._wrench: m.WrenchMsg | None = None
        self._next_last: m.ArmStateMsg | None = None
        self._safety: m.SafetyStatusMsg | None = None
        self._events: list[m.SafetyStatusMsg] = []
        self._state_cond = threading.Condition(self._lock)
        self._ack_cond = threading.Condition(self._lock)
        self._acks: dict[tuple[int, int], m.CommandAck] = {}
        self.last_rejection: m.CommandAck | None = None
        self._callbacks: list[Callable[[m.ArmStateMsg], None]] = []
        # Acks go to every client of a daemon and name the command by (type, seq): a random
        # start keeps two clients' sequences apart (both started at 1, and one client's wait
        # took the other's ack: a valid move reported rejected, an invalid one accepted).
        self._seq = secrets.randbits(32)
        self.client_id = secrets.randbits(64) or 1
        """This client's id: its ``clients/<id>`` liveliness token and the id on its step and
        reset requests (a lockstep daemon lets one client at a time hold its world)."""
        self._alive = False
        self._info: dict[str, Any] | None = None
        self._camera_subscribed = False
        self._frames: dict[int, dict[int, m.ImageMsg]] = {}
        self._latest_frame: RgbdFrame | None = None
        self._render_stamp: float | None = None  # stamp of the latest step(render=True)
        self._intr: CameraIntrinsics | None = None
        self._frame_cond = threading.Condition(self._lock)
        self._querier: Any = None
        self.malformed_received = 0

    # ------------------------------------------------------------------ connection
    @classmethod
    def connect(cls, robot_id: str = m.DEFAULT_ROBOT_ID, endpoints: Sequence[str] = (DEFAULT_ENDPOINT,),
                timeout_s: float = 5.0, shared_memory: bool = True) -> RobotClient:
        """Open a session and wait (at most ``timeout_s``) for the daemon; raises
        NotConnectedError with what was tried when it does not answer."""
        c = cls(robot_id, endpoints, timeout_s, shared_memory)
        c.open()
        return c

    def open(self) -> RobotClient:
        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        try:
            self._session = open_session(listen=(), connect=self.endpoints, shared_memory=self._shm)
        except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError
            raise NotConnectedError(f"cannot open a Zenoh session to {list(self.endpoints)}: {e}") from e
        try:
            self._wait_alive(deadline)
            self._declare()
            remaining = max(0.5, deadline - time.monotonic())
            self._info = self._query_info(remaining)
        except BaseException:
            self.close()
            raise
        got = self._info.get("schema_version")
        if got != m.SCHEMA_VERSION:
            self.close()
            raise ProtocolError(f"daemon speaks schema version {got}, this client {m.SCHEMA_VERSION}")
        return self

    def _wait_alive(self, deadline: float) -> None:
        liv = self._session.liveliness()
        while True:
            for r in liv.get(self.keys.alive, timeout=0.25):
                if r.ok is not None:
                    self._alive = True
                    return
            if time.monotonic() >= deadline:
                raise NotConnectedError(
                    f"no pdlor daemon for robot {self.robot_id!r} answered at {list(self.endpoints)} within "
                    f"{self.timeout_s:g} s (no liveliness token {self.keys.alive!r}); is "
                    f"'pdlor daemon --robot-id {self.robot_id} --listen {self.endpoints[0] if self.endpoints else '...'}'"
                    " running?")
            time.sleep(0.05)

    def _declare(self) -> None:
        import zenoh

        s = self._session
        k = self.keys
        self._decls.append(s.declare_subscriber(k.arm_state, self._on_state))
        self._decls.append(s.declare_subscriber(k.wrench, self._on_wrench))
        self._decls.append(s.declare_subscriber(k.safety_status, self._on_safety))
        self._decls.append(s.declare_subscriber(k.safety_event, self._on_safety))
        self._decls.append(s.declare_subscriber(k.cmd_ack, self._on_ack))
        self._decls.append(s.liveliness().declare_subscriber(k.alive, self._on_alive, history=True))
        # Before any step or reset: the daemon sees this token before this client's first request.
        self._decls.append(s.liveliness().declare_token(k.client_token(self.client_id)))
        for suffix, t in m.COMMAND_KEY_TYPES.items():
            self._pubs[t] = s.declare_publisher(
                f"{k.prefix}/{suffix}", express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH)
        self._querier = s.declare_querier(k.step, timeout=self._step_timeout_s,
                                          consolidation=zenoh.ConsolidationMode.NONE)

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent). Does not stop the robot:
        a streaming client that goes away trips the daemon's watchdog."""
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decls.clear()
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._pubs.clear()
        if self._querier is not None:
            try:
                self._querier.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._querier = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass
            self._session = None

    def __enter__(self) -> RobotClient:
        if self._session is None:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def daemon_alive(self) -> bool:
        """False once the daemon's liveliness token went away."""
        return self._alive

    # ------------------------------------------------------------------ callbacks
    def _decode(self, sample: Any, expect: m.MsgType | tuple[m.MsgType, ...]) -> Any:
        try:
            return m.decode(sample.payload.to_bytes(), expect)
        except ProtocolError:
            self.malformed_received += 1
            return None

    def _on_state(self, sample: Any) -> None:
        msg = self._decode(sample, m.MsgType.ARM_STATE)
        if msg is None:
            return
        with self._state_cond:
            self._state = msg
            self._state_cond.notify_all()
            cbs = list(self._callbacks)
        for cb in cbs:
            try:
                cb(msg)
            except Exception:  # noqa: BLE001 - a user callback never breaks the stream
                pass

    def _on_wrench(self, sample: Any) -> None:
        msg = self._decode(sample, m.MsgType.WRENCH)
        if msg is not None:
            self._wrench = msg

    def _on_safety(self, sample: Any) -> None:
        msg = self._decode(sample, (m.MsgType.SAFETY_STATUS, m.MsgType.SAFETY_EVENT))
        if msg is None:
            return
        with self._lock:
            if msg.event:
                self._events.append(msg)
                del self._events[:-1000]
            self._safety = msg

    def _on_ack(self, sample: Any) -> None:
        msg = self._decode(sample, m.MsgType.COMMAND_ACK)
        if msg is None:
            return
        with self._ack_cond:
            self._acks[(msg.command_type, msg.command_seq)] = msg
            if len(self._acks) > 512:
                for key in list(self._acks)[:256]:
                    del self._acks[key]
            if not msg.accepted:
                self.last_rejection = msg
            self._ack_cond.notify_all()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._alive = sample.kind != zenoh.SampleKind.DELETE
        if not self._alive:  # wake every waiter: none of them can be answered any more
            with self._state_cond:
                self._state_cond.notify_all()
            with self._ack_cond:
                self._ack_cond.notify_all()

    def _gone(self) -> NotConnectedError:
        return NotConnectedError(f"daemon {self.robot_id!r} is gone (its liveliness token was withdrawn)")

    # ------------------------------------------------------------------ queries and state
    def _query_info(self, timeout_s: float) -> dict[str, Any]:
        for r in self._session.get(self.keys.info, timeout=timeout_s):
            if r.ok is None:
                continue
            msg = m.decode(r.ok.payload.to_bytes(), (m.MsgType.INFO, m.MsgType.ERROR_REPLY))
            if isinstance(msg, m.ErrorReply):
                raise PdlorError(f"info: {msg.reason}")
            return msg.info  # type: ignore[attr-defined]
        raise NotConnectedError(f"daemon {self.robot_id!r} did not answer the info query within {timeout_s:.1f} s")

    def info(self, timeout_s: float | None = None) -> dict[str, Any]:
        """The daemon's info reply (model, versions, schema, rates, clock mode, key space,
        counters, loop statistics): a fresh query."""
        self._require_open()
        self._info = self._query_info(self.timeout_s if timeout_s is None else _timeout(timeout_s))
        return self._info

    def _require_open(self) -> None:
        if self._session is None:
            raise NotConnectedError("client is not connected (call open() or RobotClient.connect())")

    def state(self) -> m.ArmStateMsg | None:
        """Latest arm state received (None before the first)."""
        return self._state

    def wait_state(self, timeout_s: float = 2.0, newer_than_tick: int | None = None) -> m.ArmStateMsg:
        """Block for an arm state (newer than tick ``newer_than_tick`` if given)."""
        deadline = time.monotonic() + _timeout(timeout_s)
        with self._state_cond:
            while self._state is None or (newer_than_tick is not None and self._state.tick <= newer_than_tick):
                if not self._alive:
                    raise self._gone()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeoutError(f"no arm state from {self.robot_id!r} within {timeout_s:g} s"
                                             f"{'' if self._alive else ' (daemon gone)'}")
                self._state_cond.wait(left)
            if not self._alive:  # a dead daemon's last state is not an answer
                raise self._gone()
            return self._state

    def next_state(self, timeout_s: float = 1.0, busy_wait: bool = False) -> m.ArmStateMsg:
        """The arm state after the one this method returned last (on the first call: after
        the latest received), waiting up to ``timeout_s``: a policy loop calls it once per
        step and never sees a state twice, nor waits when the next one is already here.

        ``busy_wait``: spin (``sched_yield``) instead of sleeping on a condition: the state's
        callback then wakes nobody, which takes the client's thread hand-off off the
        state -> command round trip (``bench_roundtrip.py --client-wait spin``), at the price
        of a core. Raises DeviceTimeoutError when no new state comes in time."""
        last = self._next_last if self._next_last is not None else self._state
        deadline = time.monotonic() + _timeout(timeout_s)
        if busy_wait:
            while True:
                st = self._state
                if st is not None and st is not last:
                    break
                if not self._alive:
                    raise self._gone()
                if time.monotonic() >= deadline:
                    raise self._no_state(timeout_s)
                _yield_cpu()
        else:
            with self._state_cond:
                while self._state is None or self._state is last:
                    if not self._alive:
                        raise self._gone()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise self._no_state(timeout_s)
                    self._state_cond.wait(left)
                st = self._state
        self._next_last = st
        return st

    def _no_state(self, timeout_s: float) -> DeviceTimeoutError:
        return DeviceTimeoutError(f"no new arm state from {self.robot_id!r} within {timeout_s:g} s"
                                  f"{'' if self._alive else ' (daemon gone)'}")

    def subscribe_state(self, callback: Callable[[m.ArmStateMsg], None]) -> Callable[[], None]:
        """Call ``callback(state)`` on every arm state (Zenoh thread). Returns an unsubscribe."""
        with self._lock:
            self._callbacks.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._callbacks:
                    self._callbacks.remove(callback)

        return unsubscribe

    def wrench(self) -> m.WrenchMsg | None:
        """Latest wrench (sensor frame and compensated control-frame wrench)."""
        return self._wrench

    def safety(self) -> m.SafetyStatusMsg | None:
        """Latest safety status or event."""
        return self._safety

    def safety_events(self) -> list[m.SafetyStatusMsg]:
        """Safety events received so far (oldest first, at most 1000)."""
        with self._lock:
            return list(self._events)

    def wait_until(self, predicate: Callable[[m.ArmStateMsg], bool], timeout_s: float = 10.0) -> m.ArmStateMsg:
        """Block until an arm state satisfies ``predicate``; DeviceTimeoutError otherwise."""
        deadline = time.monotonic() + _timeout(timeout_s)
        judged: m.ArmStateMsg | None = None
        while True:
            with self._state_cond:
                while True:
                    st = self._state
                    if not self._alive:
                        raise self._gone()
                    if st is not None and st is not judged:
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise DeviceTimeoutError(f"condition not reached within {timeout_s:g} s (last state tick "
                                                 f"{st.tick if st else None})")
                    self._state_cond.wait(min(left, 0.1))
            # Outside the lock: a predicate may call the client (safety_events(), command());
            # under it, that deadlocked and stopped the state callbacks.
            if predicate(st):
                return st
            judged = st
            if time.monotonic() >= deadline:
                raise DeviceTimeoutError(f"condition not reached within {timeout_s:g} s (last state tick {st.tick})")

    # ------------------------------------------------------------------ camera
    def subscribe_camera(self) -> None:
        """Start receiving camera frames (colour, depth, intrinsics). :meth:`camera_frame` does
        it on first use; call it first in lockstep, before asking for a frame with a step."""
        self._require_open()
        if self._camera_subscribed:
            return
        s = self._session
        k = self.keys
        self._decls.append(s.declare_subscriber(k.camera_color, self._on_image))
        self._decls.append(s.declare_subscriber(k.camera_depth, self._on_image))
        self._decls.append(s.declare_subscriber(k.camera_intrinsics, self._on_intrinsics))
        self._camera_subscribed = True
        cam = (self._info or {}).get("camera", {}).get("intrinsics")
        if cam and self._intr is None:
            self._intr = CameraIntrinsics(cam["width"], cam["height"], cam["fx"], cam["fy"], cam["cx"], cam["cy"])

    def _on_intrinsics(self, sample: Any) -> None:
        msg = self._decode(sample, m.MsgType.CAMERA_INTRINSICS)
        if msg is not None:
            self._intr = CameraIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy, tuple(msg.coeffs))

    def _on_image(self, sample: Any) -> None:
        msg = self._decode(sample, m.MsgType.IMAGE)
        if msg is None:
            return
        with self._frame_cond:
            parts = self._frames.setdefault(msg.sequence, {})
            parts[msg.kind] = msg
            if len(parts) == 2 and self._intr is not None:
                c, d = parts[m.ImageKind.COLOR], parts[m.ImageKind.DEPTH]
                self._latest_frame = RgbdFrame(c.stamp_s, c.sequence, c.data, d.data, self._intr, c.frame,
                                               c.dropped_before)
                self._frame_cond.notify_all()
                for s in [s for s in self._frames if s <= msg.sequence]:
                    del self._frames[s]
            elif len(self._frames) > 8:
                for s in sorted(self._frames)[:-4]:
                    del self._frames[s]

    def camera_frame(self, timeout_s: float = 5.0, newer_than: int | None = None) -> RgbdFrame:
        """The latest colour + depth pair (same capture), waiting up to ``timeout_s`` for one
        (newer than sequence ``newer_than`` if given). The first call subscribes to the camera
        keys; in lockstep ask for frames with ``step(..., render=True)``: after one, this
        returns no frame older than that step (the frame comes after the step's reply; it used
        to return the previous step's)."""
        self.subscribe_camera()
        deadline = time.monotonic() + _timeout(timeout_s)
        want = self._render_stamp
        with self._frame_cond:
            while (f := self._latest_frame) is None or (newer_than is not None and f.sequence <= newer_than) \
                    or (want is not None and f.stamp_s < want):
                left = deadline - time.monotonic()
                if left <= 0:
                    why = "" if want is None else (
                        f" of the step at {want:g} s (a frame asked for right after the camera was first "
                        "subscribed may be lost: call subscribe_camera() first)")
                    raise DeviceTimeoutError(f"no camera frame{why} from {self.robot_id!r} within {timeout_s:g} s")
                self._frame_cond.wait(left)
            return f

    # ------------------------------------------------------------------ commands
    def _next_seq(self) -> int:
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            return self._seq

    def command(self, msg: m.Message, wait: bool = False, timeout_s: float = 2.0,
                stamp_s: float | None = None) -> m.CommandAck | None:
        """Send one command message; with ``wait`` block for its acknowledgement and raise
        when it was rejected (SafetyStop for a latched stop, LimitViolation otherwise).

        ``stamp_s``: the command's stamp; default: now on this host's CLOCK_MONOTONIC
        (``time.monotonic()``), from which the daemon's ``command_latency`` statistic measures
        until its loop takes the command. A policy may instead pass the ``stamp_s`` of the
        state its command answers: the daemon then measures from when it published that
        state (``state_to_command_latency``: the observation -> action time)."""
        self._require_open()
        if not isinstance(msg, m.Message):
            raise LimitViolation(f"command: expected a pdlor message, got {type(msg).__name__}")
        if wait:
            timeout_s = _timeout(timeout_s)  # before anything is sent
        seq = self._next_seq()
        stamp = time.monotonic() if stamp_s is None else float(stamp_s)
        if not math.isfinite(stamp):
            raise LimitViolation(f"command stamp must be finite, got {stamp_s!r}")
        msg = dataclasses.replace(msg, seq=seq, stamp_s=stamp)
        pub = self._pubs.get(msg.TYPE)
        if pub is None:
            raise LimitViolation(f"{msg.TYPE.name} is not a command")
        try:  # the daemon's own checks, here: a payload it would drop unanswered is refused now
            payload = msg.encode()
            m.decode(payload)  # (its type is the one just encoded)
        except (ProtocolError, struct.error, TypeError, ValueError, AttributeError, OverflowError) as e:
            raise LimitViolation(f"{msg.TYPE.name.lower()} not sent: {e}") from None
        key = (int(msg.TYPE), seq)
        if wait:
            with self._ack_cond:
                self._acks.pop(key, None)  # only an ack that comes after the put answers it
        pub.put(payload)
        if not wait:
            return None
        deadline = time.monotonic() + _timeout(timeout_s)
        with self._ack_cond:
            while key not in self._acks:
                if not self._alive:
                    raise self._gone()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeoutError(f"no acknowledgement of {msg.TYPE.name.lower()} within {timeout_s:g} s")
                self._ack_cond.wait(left)
            ack = self._acks.pop(key)
        if not ack.accepted:
            err = SafetyStop if ("protective stop" in ack.reason or "device fault" in ack.reason
                                 or "cause persists" in ack.reason) else LimitViolation
            raise err(f"{msg.TYPE.name.lower()} rejected: {ack.reason}")
        return ack

    def servo_joint(self, q_rad: Sequence[float] | np.ndarray) -> None:
        """Stream a joint target (rad); send at the control rate (it feeds the watchdog)."""
        self.command(m.ServoJoint(np.asarray(q_rad, dtype=np.float64)))

    def move_joint(self, q_rad: Sequence[float] | np.ndarray, speed_rad_s: float = 1.05, accel_rad_s2: float = 1.4,
                   wait: bool = False, timeout_s: float = 30.0, tol_rad: float = 2e-3) -> m.CommandAck | None:
        """Jerk-limited joint move to ``q_rad`` (position controller). ``wait``: block until
        the daemon accepted it and the arm arrived within ``tol_rad`` at rest."""
        if wait:
            _timeout(timeout_s)  # before the move is sent
        q = np.asarray(q_rad, dtype=np.float64)
        ack = self.command(m.MoveJoint(q, speed_rad_s, accel_rad_s2), wait=wait)
        if wait:
            self.wait_until(lambda s: float(np.max(np.abs(s.q_rad - q))) < tol_rad
                            and float(np.max(np.abs(s.dq_rad_s))) < 5e-3, timeout_s)
        return ack

    def move_pose(self, pose_b: Pose | Sequence[float] | np.ndarray, speed_m_s: float = 0.25,
                  accel_m_s2: float = 1.2, wait: bool = False, timeout_s: float = 30.0,
                  tol_m: float = 1e-3) -> m.CommandAck | None:
        """Move tool0 to ``pose_b`` (``T_base_tool0``: a Pose, [x y z qx qy qz qw] or 4x4);
        solved by the daemon's IK (rejected if unreachable). ``wait``: until arrived."""
        if wait:
            _timeout(timeout_s)  # before the move is sent
        p = _pose7(pose_b)
        ack = self.command(m.MovePose(p, speed_m_s, accel_m_s2), wait=wait)
        if wait:
            self.wait_until(lambda s: float(np.linalg.norm(s.tcp_pose_b[:3] - p[:3])) < tol_m
                            and float(np.max(np.abs(s.dq_rad_s))) < 5e-3, timeout_s)
        return ack

    def stop(self, decel_rad_s2: float = 2.0, wait: bool = False) -> m.CommandAck | None:
        return self.command(m.Stop(decel_rad_s2), wait=wait)

    def set_stiffness(self, action: Sequence[float] | np.ndarray) -> None:
        """Stiffness action, 6 values in [0, 1] (admittance / PD controllers)."""
        self.command(m.Stiffness(np.asarray(action, dtype=np.float64)))

    def set_target_pose(self, pose_b: Pose | Sequence[float] | np.ndarray, wait: bool = False) -> m.CommandAck | None:
        """Target ``T_base_tool0`` of the admittance / PD reference."""
        return self.command(m.TargetPose(_pose7(pose_b)), wait=wait)

    def set_pose_offset(self, offset6: Sequence[float] | np.ndarray) -> None:
        """Offset [dx dy dz (m), rx ry rz (rad)] of the reference target, base axes."""
        self.command(m.PoseOffset(np.asarray(offset6, dtype=np.float64)))

    def select_controller(self, mode: str | int | m.ControllerMode, wait: bool = True) -> m.CommandAck | None:
        """``position``, ``admittance`` or ``pd_force``."""
        if isinstance(mode, str):
            try:
                mode = m.ControllerMode[mode.upper()]
            except KeyError:
                raise LimitViolation(f"unknown controller {mode!r}; choose position, admittance, pd_force") from None
        return self.command(m.SelectController(int(mode)), wait=wait)

    def reset_protective_stop(self, wait: bool = True, timeout_s: float = 10.0) -> m.CommandAck | None:
        """Clear a latched protective (or emergency) stop; with ``wait`` raises SafetyStop if
        the cause persists or the arm refuses. On a UR the daemon also unlocks the controller's
        own protective stop (dashboard, new control script: seconds, hence ``timeout_s``; the
        controller refuses within 5 s of the stop)."""
        return self.command(m.ResetProtectiveStop(), wait=wait, timeout_s=timeout_s)

    def emergency_stop(self, reason: str = "", wait: bool = False) -> m.CommandAck | None:
        return self.command(m.EmergencyStop(reason), wait=wait)

    # ------------------------------------------------------------------ simulation
    def reset_world(self, q_rad: Sequence[float] | np.ndarray | None = None,
                    pose_b: Pose | Sequence[float] | np.ndarray | None = None,
                    timeout_s: float = 10.0) -> m.StepReply:
        """Simulated hardware only: world back to its initial state with the arm at home,
        at ``q_rad``, or with tool0 at ``pose_b`` (T_base_tool0); latched stops are cleared
        when their cause is gone; the controllers' stiffness and force set point go back to
        their configured values (the selected mode stays). Returns the state after the reset
        (works in both clock modes; on a lockstep daemon LifecycleError while another
        connected client holds the world, as for :meth:`step`)."""
        self._require_open()
        if q_rad is not None and pose_b is not None:
            raise LimitViolation("give q_rad or pose_b, not both")
        if q_rad is not None:
            req = m.ResetRequest(1, np.asarray(q_rad, dtype=np.float64), client_id=self.client_id)
        elif pose_b is not None:
            req = m.ResetRequest(2, pose_b=_pose7(pose_b), client_id=self.client_id)
        else:
            req = m.ResetRequest(0, client_id=self.client_id)
        import zenoh

        for r in self._session.get(self.keys.reset, payload=req.encode(), timeout=_timeout(timeout_s),
                                   consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is None:
                continue
            msg = m.decode(r.ok.payload.to_bytes(), (m.MsgType.STEP_REPLY, m.MsgType.ERROR_REPLY))
            if isinstance(msg, m.ErrorReply):
                raise _ERROR_TYPES.get(msg.code, PdlorError)(f"reset: {msg.reason}")
            assert isinstance(msg, m.StepReply)
            return msg
        raise DeviceTimeoutError(f"reset: no reply from {self.robot_id!r}")

    # ------------------------------------------------------------------ lockstep
    def step(self, n_ticks: int = 1, command: m.Message | None = None, render: bool = False,
             timeout_s: float | None = None) -> m.StepReply:
        """Lockstep: advance ``n_ticks`` control ticks (after applying ``command``) and return
        the state after them. Raises LifecycleError on a realtime daemon or while another
        connected client holds the lockstep world (the first client to step or reset it holds
        it until it closes; nothing stepped then), LimitViolation when the command was rejected
        (nothing stepped then), DeviceTimeoutError when no reply came
        within ``timeout_s`` (default: the client's ``timeout_s``, at least 30 s). The request
        carries that timeout: the daemon stops a step it has served that long (the ticks run
        so far stay run; the next step goes on from there), so a step nobody waits for does not
        hold the world for minutes."""
        self._require_open()
        if isinstance(n_ticks, bool) or not isinstance(n_ticks, numbers.Integral) \
                or not 1 <= n_ticks <= m.MAX_STEP_TICKS:
            raise LimitViolation(f"step: n_ticks must be an integer in 1..{m.MAX_STEP_TICKS}, got {n_ticks!r}")
        if command is not None and not isinstance(command, m.Message):
            raise LimitViolation(f"step: command must be a pdlor message, got {type(command).__name__}")
        if timeout_s is not None:
            timeout_s = _timeout(timeout_s)
        if render:
            self.subscribe_camera()  # before the request: the frame is published with the reply
        if command is not None:
            command = dataclasses.replace(command, seq=self._next_seq())
        # The request carries how long this call waits, so the daemon stops a step nobody waits
        # for any more instead of running it to its end (minutes for 1e6 ticks).
        req = m.StepRequest(int(n_ticks), command, time.monotonic(), self._next_seq(),
                            m.FLAG_RENDER if render else 0,
                            self._step_timeout_s if timeout_s is None else timeout_s, self.client_id).encode()
        if timeout_s is None:
            replies = self._querier.get(payload=req)
        else:
            import zenoh

            replies = self._session.get(self.keys.step, payload=req, timeout=timeout_s,
                                        consolidation=zenoh.ConsolidationMode.NONE)
        for r in replies:
            if r.ok is None:
                continue
            msg = m.decode(r.ok.payload.to_bytes(), (m.MsgType.STEP_REPLY, m.MsgType.ERROR_REPLY))
            if isinstance(msg, m.ErrorReply):
                raise _ERROR_TYPES.get(msg.code, PdlorError)(f"step: {msg.reason}")
            assert isinstance(msg, m.StepReply)
            with self._lock:
                self._safety = msg.safety
            if render:
                self._render_stamp = msg.arm.stamp_s
            return msg
        raise DeviceTimeoutError(f"step: no reply from {self.robot_id!r}"
                                 f"{'' if self._alive else ' (daemon gone)'}")
