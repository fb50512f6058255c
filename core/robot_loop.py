"""The daemon's control loop, without any transport: one :meth:`ControlLoop.tick` per control
period, fed with decoded commands and publishing through a :class:`Sink`.

One tick::

    apply queued commands -> read arm + F/T -> ControlPipeline.tick (wrench processing,
    safety, controller, IK, ruckig) -> send the joint command -> advance the world (simulation)
    -> publish arm state and wrench (every tick) and safety status (on change, 10 Hz)

The loop is the only owner of the :class:`~pdlor.control.pipeline.ControlPipeline` (not
thread-safe): commands from transport threads are queued by :meth:`ControlLoop.submit` and
applied at the start of the next tick, in order. The pipeline owns the safety rules, the
limits and the watchdog; the loop only forwards its verdicts to the arm (``protective_stop``
on a simulated UR) and to the wire.

Hardware is built by :func:`build_hardware`: ``sim`` (the PyBullet world) or ``fake`` (the
kinematic fakes of :mod:`pdlor.drivers.fake`, no physics); ``real`` and ``hil`` (the vendor
drivers) are built by :func:`pdlor.hardware.build_device_hardware`, which the daemon calls.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from pdlor import messages as m
from pdlor.clock import Clock, SteppedClock, WallClock
from pdlor.config import check_finite_fields
from pdlor.control._fast import all_finite
from pdlor.control.pipeline import ControlMode, ControlPipeline, PipelineConfig, PipelineOutput
from pdlor.drivers.base import ArmState, DeviceSet, RobotMode, SafetyMode
from pdlor.errors import (
    ConfigError,
    DeviceNotAvailableError,
    LifecycleError,
    LimitViolation,
    PdlorError,
    SafetyStop,
)
from pdlor.geometry import Pose

log = logging.getLogger("pdlor.daemon")

_MODE_TO_WIRE = {
    ControlMode.POSITION: m.ControllerMode.POSITION,
    ControlMode.ADMITTANCE: m.ControllerMode.ADMITTANCE,
    ControlMode.PD_FORCE: m.ControllerMode.PD_FORCE,
}
_WIRE_TO_MODE = {v: k for k, v in _MODE_TO_WIRE.items()}
_MOTION = (m.MsgType.SERVO_JOINT, m.MsgType.MOVE_JOINT, m.MsgType.MOVE_POSE, m.MsgType.TARGET_POSE,
           m.MsgType.POSE_OFFSET)
_STREAMING = (m.MsgType.SERVO_JOINT, m.MsgType.STIFFNESS, m.MsgType.POSE_OFFSET)
"""Commands that may come every tick: acknowledged only when rejected."""


def rule_of(reason: str | None) -> m.SafetyRule:
    """Map a safety supervisor reason to its wire rule code."""
    if not reason:
        return m.SafetyRule.NONE
    r = reason.lower()
    # The loop's own prefixes first: a driver's text inside ("servo_joint: link lost") must
    # not make a device fault a joint limit.
    if r.startswith("device fault"):
        return m.SafetyRule.DEVICE_FAULT
    if r.startswith("emergency stop"):
        return m.SafetyRule.EMERGENCY_STOP
    for word, rule in (
        ("emergency", m.SafetyRule.EMERGENCY_STOP),
        ("watchdog", m.SafetyRule.WATCHDOG),
        ("force", m.SafetyRule.FORCE_LIMIT),
        ("torque", m.SafetyRule.TORQUE_LIMIT),
        ("workspace", m.SafetyRule.WORKSPACE),
        ("speed", m.SafetyRule.SPEED_LIMIT),
        ("joint", m.SafetyRule.JOINT_LIMIT),
        ("device", m.SafetyRule.DEVICE_FAULT),
        ("link lost", m.SafetyRule.DEVICE_FAULT),
    ):
        if word in r:
            return rule
    return m.SafetyRule.OTHER


# ============================================================================ hardware


@dataclass
class Hardware:
    """What the loop drives: devices, their kinematics, the control clock and, in simulation,
    how to advance the world by one control period."""

    kind: str
    devices: DeviceSet
    kinematics: Any
    clock: Clock
    advance: Callable[[], None] | None
    """Advance the world (or the stepped clock) by one control period; None on real hardware."""
    close: Callable[[], None]
    info: dict[str, Any] = field(default_factory=dict)
    world: Any = None


def build_hardware(kind: str, rate_hz: float, lockstep: bool, sim_config: Any = None) -> Hardware:
    """Devices for ``kind`` = ``sim`` | ``fake`` | ``real`` | ``hil``.

    ``sim``: a :class:`~pdlor.sim_hardware.world.SimWorld`; each control period advances it by
    ``period / physics_dt_s`` physics steps (must be a whole number). ``fake``: the kinematic
    fakes (stamps from a stepped clock in lockstep, else the wall clock)."""
    period = 1.0 / rate_hz
    if kind == "sim":
        try:
            from pdlor.sim_hardware.world import SimWorld, SimWorldConfig
        except ImportError as e:
            raise DeviceNotAvailableError(f"simulated hardware is not available: {e}") from e
        world = SimWorld(sim_config or SimWorldConfig())
        n = period / world.physics_dt_s
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            world.close()
            raise ConfigError(f"control period {period * 1e3:.3f} ms is not a whole number of physics steps "
                              f"of {world.physics_dt_s * 1e3:.3f} ms")
        n_steps = int(round(n))
        cfg = world.config
        info = {
            "physics_dt_s": world.physics_dt_s,
            "physics_steps_per_tick": n_steps,
            "rack_pose_b": [list(cfg.rack_pose_b[0]), list(cfg.rack_pose_b[1])],
            "rack_T_base": np.asarray(world.T_base_rack).round(9).tolist(),
            "q_home_rad": list(cfg.q_home_rad),
        }
        try:
            poses = world.object_poses_b()
            info["tool_poses_b"] = {k: v.round(9).tolist() for k, v in poses.items() if k.startswith("tool")}
        except Exception as e:  # noqa: BLE001 - informational only
            log.debug("no object poses: %s", e)
        return Hardware("sim", world.devices(), world.kinematics, world.clock, lambda: world.step(n_steps),
                        world.close, info, world)
    if kind == "fake":
        from pdlor.drivers.fake import FakeArm, FakeCamera, FakeForceTorque
        from pdlor.kinematics import UR10Kinematics

        kin = UR10Kinematics()
        clock: Clock = SteppedClock() if lockstep else WallClock()
        devs = DeviceSet(FakeArm(clock=clock, fk=kin.fk, ik=kin.ik), FakeForceTorque(clock=clock),
                         FakeCamera(clock=clock))

        def close() -> None:
            for d in devs.all():
                d.shutdown()

        adv = (lambda: clock.advance(period)) if isinstance(clock, SteppedClock) else None  # type: ignore[union-attr]
        return Hardware("fake", devs, kin, clock, adv, close, {"note": "kinematic fakes, no physics"})
    if kind in ("real", "hil"):
        raise ConfigError(
            f"hardware {kind!r} needs the vendor drivers: build it with "
            "pdlor.hardware.build_device_hardware (the daemon does)")
    raise ConfigError(f"unknown hardware {kind!r}; choose sim, fake, real or hil")


# ============================================================================ sink


class Sink(Protocol):
    """Where the loop's outputs go (Zenoh publishers in the daemon, lists in unit tests)."""

    def arm_state(self, msg: m.ArmStateMsg) -> None: ...

    def wrench(self, msg: m.WrenchMsg) -> None: ...

    def safety(self, msg: m.SafetyStatusMsg) -> None: ...

    def ack(self, msg: m.CommandAck) -> None: ...


class ListSink:
    """A :class:`Sink` that keeps everything (tests)."""

    def __init__(self) -> None:
        self.states: list[m.ArmStateMsg] = []
        self.wrenches: list[m.WrenchMsg] = []
        self.safeties: list[m.SafetyStatusMsg] = []
        self.acks: list[m.CommandAck] = []

    def arm_state(self, msg: m.ArmStateMsg) -> None:
        self.states.append(msg)

    def wrench(self, msg: m.WrenchMsg) -> None:
        self.wrenches.append(msg)

    def safety(self, msg: m.SafetyStatusMsg) -> None:
        self.safeties.append(msg)

    def ack(self, msg: m.CommandAck) -> None:
        self.acks.append(msg)


# ============================================================================ counters


class Counters:
    """Daemon counters (plain ints; written by one thread each, read by the info query)."""

    def __init__(self) -> None:
        self.ticks = 0
        self.missed_deadlines = 0
        self.commands_accepted = 0
        self.commands_rejected = 0
        self.malformed = 0
        self.queue_overflows = 0
        self.device_faults = 0
        self.protective_stops = 0
        self.publish_errors = 0
        self.malformed_by_key: dict[str, int] = collections.defaultdict(int)
        self.rejected_by_key: dict[str, int] = collections.defaultdict(int)
        self.last_malformed_reason = ""
        self.last_rejected_reason = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "missed_deadlines": self.missed_deadlines,
            "commands_accepted": self.commands_accepted,
            "commands_rejected": self.commands_rejected,
            "malformed": self.malformed,
            "queue_overflows": self.queue_overflows,
            "device_faults": self.device_faults,
            "protective_stops": self.protective_stops,
            "publish_errors": self.publish_errors,
            "malformed_by_key": dict(self.malformed_by_key),
            "rejected_by_key": dict(self.rejected_by_key),
            "last_malformed_reason": self.last_malformed_reason,
            "last_rejected_reason": self.last_rejected_reason,
        }


# ============================================================================ the loop

TICK_SECTIONS = ("commands", "read", "pipeline", "command_arm", "advance", "publish")
"""The phases of :meth:`ControlLoop.tick` whose durations it records (``tick_sections_s``):
taking and applying commands, reading the devices, the control pipeline, commanding the arm
(and the safety events), advancing the world (simulation), publishing."""


@dataclass(frozen=True)
class LoopConfig:
    """Settings of the control loop itself."""

    rate_hz: float = 500.0
    """Control rate (Hz)."""
    safety_status_rate_hz: float = 10.0
    """How often the safety status is republished when nothing changes (Hz)."""
    zero_ft_on_start: bool = True
    """Take the F/T bias at start-up (the tool must be free of contact)."""
    command_queue_size: int = 256
    """Commands queued between two ticks at most; more are dropped and counted."""
    lockstep: bool = False
    """Lockstep clock: the client's step requests keep the watchdog fed."""
    move_pose_frame: str = "tool0"
    """Frame a move_pose target is for (``T_base_<frame>``)."""
    settle_s: float = 0.05
    """Simulation only: time the world runs before the F/T bias is taken (s)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)  # NaN or inf in any number: refused here, not found later
        if not (np.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 2000.0):
            raise ConfigError(f"rate_hz must be in [1, 2000], got {self.rate_hz}")
        if not self.safety_status_rate_hz > 0:
            raise ConfigError("safety_status_rate_hz must be > 0")
        if self.command_queue_size < 1:
            raise ConfigError("command_queue_size must be >= 1")


class ControlLoop:
    """The control loop over one :class:`Hardware`; see the module docstring."""

    def __init__(self, hw: Hardware, sink: Sink, cfg: LoopConfig | None = None,
                 pipeline_cfg: PipelineConfig | None = None) -> None:
        self.cfg = cfg or LoopConfig()
        self.hw = hw
        self.sink = sink
        self.period_s = 1.0 / self.cfg.rate_hz
        pcfg = dataclasses.replace(pipeline_cfg or PipelineConfig(), control_dt_s=self.period_s)
        self.pipe = ControlPipeline(pcfg, hw.kinematics)
        self.counters = Counters()
        self._queue: collections.deque[tuple[str, m.Message]] = collections.deque()
        self._qlock = threading.Lock()
        self._arm = hw.devices.arm
        self._ft = hw.devices.ft
        self._has_pstop = hasattr(self._arm, "protective_stop") and hasattr(self._arm, "reset_protective_stop")
        self._estop = False
        self._device_fault = ""
        self._reset_requested: tuple[str, int] | None = None
        # A real controller's reset (UR: dashboard unlock + a new control script) takes
        # seconds: on wall-clock hardware it runs in a worker while the loop keeps ticking.
        self._async_reset = hw.advance is None
        self._reset_job: _ArmReset | None = None
        self._last_state: ArmState | None = None
        self._last_wrench = np.zeros(6)
        self._last_out: PipelineOutput | None = None
        self._fresh = False
        self._watchdog_expired = False
        self._seq = {"arm": 0, "wrench": 0, "safety": 0, "ack": 0}
        self._safety_key: tuple = ()
        self._safety_every = max(1, int(round(self.cfg.rate_hz / self.cfg.safety_status_rate_hz)))
        self._trips = 0
        self._was_latched = False
        self._was_recovery = False
        self._ctrl_frame = pcfg.controlled_frame if pcfg.controlled_frame in m.FRAMES else "tcp"
        self._ctrl_flags = 0x0002 if pcfg.wrench.output_axes == "base" else 0
        self.started = False
        self.stopped = False
        self.inbox: Callable[[], None] | None = None
        """Called on the loop's thread at the start of every tick, before the queue is drained:
        a transport that buffers commands itself hands them over here (:meth:`submit`)."""
        self.tick_sections_s = [0.0] * len(TICK_SECTIONS)
        """Durations of the last tick's :data:`TICK_SECTIONS` (s)."""

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Activate the devices, take the F/T bias, initialise the pipeline from the arm."""
        for d in self.hw.devices.all():
            d.activate()
        if self.hw.advance is not None:
            # Let the simulated arm settle (before the first physics step the sensor reads the
            # modelled payload weight, not PyBullet's reaction) so the F/T bias is a real reading.
            for _ in range(max(1, int(round(self.cfg.settle_s * self.cfg.rate_hz)))):
                self.hw.advance()
        st = self._arm.read()
        w = self._ft.read()
        if self.cfg.zero_ft_on_start:
            self.pipe.zero_wrench(w, st.q_rad)
        self.pipe.reset_reference(st)
        self._last_state = st
        self._last_wrench = w.as_array()
        self._fresh = True
        self.started = True

    def shutdown(self, settle_ticks: int = 250) -> None:
        """Stop the arm (in realtime simulation: brake for up to ``settle_ticks`` ticks), then
        shut every device down. Idempotent; never raises."""
        if self.stopped:
            return
        self.stopped = True
        try:
            if self.started and self.hw.advance is not None and not self.cfg.lockstep:
                self._brake(settle_ticks)  # realtime simulation: let the arm come to rest
            # (in lockstep time stands still when the client stops stepping: nothing moves)
            else:
                self._arm.stop(2.0)
        except Exception as e:  # noqa: BLE001 - shutting down regardless
            log.warning("stopping the arm at shutdown: %s", e)
        for d in self.hw.devices.all():
            try:
                d.shutdown()
            except Exception as e:  # noqa: BLE001
                log.warning("shutting down %s: %s", d.name, e)

    def _brake(self, max_ticks: int) -> None:
        try:
            self._arm.stop(4.0)
        except (PdlorError, ValueError) as e:
            log.info("arm.stop at shutdown: %s", e)
        for _ in range(max_ticks):
            self.hw.advance()  # type: ignore[misc]
            st = self._arm.read()
            if float(np.max(np.abs(st.dq_rad_s))) < 1e-3:
                break

    # ------------------------------------------------------------------ commands
    def submit(self, key: str, msg: m.Message) -> bool:
        """Queue a decoded command (any thread). False (and counted) if the queue is full; an
        emergency stop is always queued."""
        with self._qlock:
            if len(self._queue) >= self.cfg.command_queue_size and msg.TYPE != m.MsgType.EMERGENCY_STOP:
                self.counters.queue_overflows += 1
                return False
            self._queue.append((key, msg))
            return True

    def queue_room(self) -> int:
        """How many more commands the queue takes before the next tick drains it."""
        with self._qlock:
            return self.cfg.command_queue_size - len(self._queue)

    def count_malformed(self, key: str, reason: str) -> None:
        c = self.counters
        c.malformed += 1
        c.malformed_by_key[key] += 1
        c.last_malformed_reason = f"{key}: {reason}"
        self._publish_ack(m.CommandAck(0, False, 0, f"malformed on {key}: {reason}"))

    def _drain(self, now_s: float) -> None:
        while True:
            with self._qlock:
                if not self._queue:
                    return
                key, msg = self._queue.popleft()
            self.apply(key, msg, now_s)

    def apply(self, key: str, msg: m.Message, now_s: float) -> tuple[bool, str]:
        """Apply one command now (loop thread only). Returns (accepted, reason)."""
        deferred = False
        try:
            reason = self._apply(msg, now_s)
            ok = True
            if reason is None:  # acknowledged later (a reset is decided on the next check)
                deferred, reason = True, ""
        except (LimitViolation, LifecycleError, SafetyStop, ConfigError) as e:
            ok, reason = False, str(e)
        except PdlorError as e:
            ok, reason = False, f"{type(e).__name__}: {e}"
        except Exception as e:  # noqa: BLE001 - a command never takes the daemon down
            log.exception("applying %s", msg.TYPE.name)
            ok, reason = False, f"internal error: {type(e).__name__}: {e}"
        c = self.counters
        if ok:
            c.commands_accepted += 1
        else:
            c.commands_rejected += 1
            c.rejected_by_key[key] += 1
            c.last_rejected_reason = f"{key}: {reason}"
            log.info("rejected %s on %s: %s", msg.TYPE.name, key, reason)
        if not deferred and (not ok or msg.TYPE not in _STREAMING):
            self._publish_ack(m.CommandAck(int(msg.TYPE), ok, msg.seq, reason, stamp_s=now_s))
        return ok, reason

    def _require_motion_allowed(self, what: str) -> None:
        if self.pipe.safety.latched:
            raise SafetyStop(f"{what} refused: protective stop latched ({self.pipe.safety.reason}); "
                             "send reset_protective_stop first")
        if self._device_fault:
            raise SafetyStop(f"{what} refused: device fault ({self._device_fault})")

    def _require_mode(self, what: str, *modes: ControlMode) -> None:
        if self.pipe.mode not in modes:
            want = " or ".join(x.value for x in modes)
            raise LifecycleError(f"{what} needs controller {want} (now {self.pipe.mode.value})")

    def _apply(self, msg: m.Message, now_s: float) -> str | None:
        p = self.pipe
        t = msg.TYPE
        if t in _MOTION:
            self._require_motion_allowed(t.name.lower())
        if t == m.MsgType.SERVO_JOINT:
            self._require_mode("servo_joint", ControlMode.POSITION)
            p.set_joint_target(msg.values, now_s)  # type: ignore[attr-defined]
            return ""
        if t == m.MsgType.MOVE_JOINT:
            self._require_mode("move_joint", ControlMode.POSITION)
            p.set_joint_target(msg.q_rad, speed_rad_s=msg.speed_rad_s,  # type: ignore[attr-defined]
                               accel_rad_s2=msg.accel_rad_s2)  # type: ignore[attr-defined]
            p.safety.disarm_watchdog()  # a one-shot move is not a command stream
            return ""
        if t == m.MsgType.MOVE_POSE:
            self._require_mode("move_pose", ControlMode.POSITION)
            if not p.initialized:
                raise LimitViolation("move_pose: no arm state yet")
            pose = Pose(msg.pose_b[:3], msg.pose_b[3:7])  # type: ignore[attr-defined]
            try:
                p.move_linear(pose.matrix(), self.cfg.move_pose_frame, msg.speed_m_s,  # type: ignore[attr-defined]
                              msg.accel_m_s2)  # type: ignore[attr-defined]
            except LimitViolation as e:
                raise LimitViolation(f"move_pose: {e}") from None
            p.safety.disarm_watchdog()
            return ""
        if t == m.MsgType.STOP:
            if p.mode is ControlMode.POSITION and self._last_state is None:
                raise LimitViolation("stop: no arm state yet")
            p.hold(self._last_state, msg.decel_rad_s2)  # type: ignore[attr-defined]
            p.safety.disarm_watchdog()  # a hold is not a command stream
            return ""
        if t == m.MsgType.STIFFNESS:
            p.set_stiffness_action(msg.values, now_s)  # type: ignore[attr-defined]
            return ""
        if t == m.MsgType.TARGET_POSE:
            self._require_mode("target_pose", ControlMode.ADMITTANCE, ControlMode.PD_FORCE)
            pose = Pose(msg.values[:3], msg.values[3:7])  # type: ignore[attr-defined]
            p.set_target_pose(pose.matrix(), now_s, frame="tool0")
            return ""
        if t == m.MsgType.POSE_OFFSET:
            self._require_mode("pose_offset", ControlMode.ADMITTANCE, ControlMode.PD_FORCE)
            p.set_pose_offset(msg.values, now_s)  # type: ignore[attr-defined]
            return ""
        if t == m.MsgType.SELECT_CONTROLLER:
            mode = _WIRE_TO_MODE[m.ControllerMode(msg.mode)]  # type: ignore[attr-defined]
            if mode is not p.mode and p.mode is ControlMode.POSITION:
                p.safety.disarm_watchdog()
            p.select(mode)
            return ""
        if t == m.MsgType.RESET_PROTECTIVE_STOP:
            if not p.safety.latched and not self._estop:
                return "nothing to reset"
            if self._reset_requested is not None:
                raise LifecycleError("a reset is already in progress")
            self._reset_requested = ("cmd/reset_protective_stop", msg.seq)
            return None  # acknowledged by _finish_reset on this tick
        if t == m.MsgType.EMERGENCY_STOP:
            reason = "emergency stop" + (f": {msg.reason}" if msg.reason else "")  # type: ignore[attr-defined]
            self._estop = True
            newly = not p.safety.latched
            p.safety.emergency_stop(reason)
            if newly:
                self._count_latch()
            self._arm_protective_stop(reason)
            self._publish_event(m.SafetyRule.EMERGENCY_STOP, reason, now_s)
            return ""
        raise LimitViolation(f"{t.name} is not a command")

    # ------------------------------------------------------------------ helpers
    def _count_latch(self) -> None:
        """A stop latched outside the tick's own check (an e-stop, a device fault) is counted
        here, once, and announced by the caller: the tick then finds it latched already (it
        used to announce it a second time)."""
        self._trips += 1
        self.counters.protective_stops += 1
        self._was_latched = True

    def _arm_protective_stop(self, reason: str) -> None:
        if self._has_pstop:
            try:
                self._arm.protective_stop(reason)  # type: ignore[attr-defined]
            except PdlorError as e:
                log.warning("arm.protective_stop: %s", e)

    def _status_bits(self) -> int:
        s = 0
        if self.pipe.safety.latched:
            s |= m.STATUS_PROTECTIVE_STOP
        if self._estop:
            s |= m.STATUS_EMERGENCY_STOP
        if self._device_fault:
            s |= m.STATUS_DEVICE_FAULT
        if self.cfg.lockstep:
            s |= m.STATUS_LOCKSTEP
        return s

    def _wire_safety_mode(self, st: ArmState | None) -> int:
        mode = int(st.safety_mode) if st is not None else int(SafetyMode.FAULT)
        if self._estop:
            return int(SafetyMode.ROBOT_EMERGENCY_STOP)
        if mode == SafetyMode.NORMAL:
            if self.pipe.safety.latched:
                return int(SafetyMode.PROTECTIVE_STOP)
            if self.pipe.safety.recovery:
                return int(SafetyMode.RECOVERY)
        return mode

    def _next(self, name: str) -> int:
        self._seq[name] = s = (self._seq[name] + 1) & 0xFFFFFFFF
        return s

    def _publish_ack(self, ack: m.CommandAck) -> None:
        try:
            self.sink.ack(dataclasses.replace(ack, seq=self._next("ack")))
        except Exception as e:  # noqa: BLE001
            self.counters.publish_errors += 1
            log.debug("ack publish: %s", e)

    def safety_status(self, now_s: float, event: bool = False, rule: m.SafetyRule | None = None,
                      reason: str | None = None) -> m.SafetyStatusMsg:
        sup = self.pipe.safety
        r = reason if reason is not None else (self._device_fault or sup.reason or "")
        if rule is None:
            rule = m.SafetyRule.DEVICE_FAULT if reason is None and self._device_fault else rule_of(r)
        return m.SafetyStatusMsg(
            rule, self._status_bits(),
            self._wire_safety_mode(self._last_state), sup.latched, self._trips, r, now_s, 0, 0, event)

    def _publish_event(self, rule: m.SafetyRule, reason: str, now_s: float) -> None:
        msg = self.safety_status(now_s, True, rule, reason)
        try:
            self.sink.safety(dataclasses.replace(msg, seq=self._next("safety")))
        except Exception as e:  # noqa: BLE001
            self.counters.publish_errors += 1
            log.debug("safety publish: %s", e)
        log.warning("safety event %s: %s", rule.name, reason)

    def _device_failed(self, what: str, e: Exception, now_s: float) -> None:
        if not self._device_fault:
            self._device_fault = f"{what}: {e}"
            self.counters.device_faults += 1
            newly = not self.pipe.safety.latched
            self.pipe.safety.emergency_stop(f"device fault: {what}: {e}")
            if newly:  # as an emergency stop
                self._count_latch()
            try:
                self._arm.stop(4.0)
            except Exception as e2:  # noqa: BLE001 - the arm may be the device that failed
                log.warning("arm.stop after device fault: %s", e2)
            self._arm_protective_stop(self._device_fault)
            self._publish_event(m.SafetyRule.DEVICE_FAULT, self._device_fault, now_s)

    def reset_world(self, q_rad: np.ndarray | None) -> None:
        """Simulation only: world back to its initial state with the arm at ``q_rad`` (None:
        home), pipeline restarted from there with its configured stiffness and force set point
        (the selected mode stays), stops cleared if their cause is gone (a stop whose cause
        persists stays latched). Raises LifecycleError on real hardware."""
        world = self.hw.world
        if world is None:
            raise LifecycleError("reset needs simulated hardware (--hardware sim)")
        with self._qlock:
            self._queue.clear()
        world.reset(q_rad)
        now = self.hw.clock.now_s()
        self._estop = False
        self._device_fault = ""
        self._reset_requested = None
        self._watchdog_expired = False  # the reset disarms it: no "cleared" event to come
        self._last_out = None  # its wrench_ctrl was the last episode's (the reply carried it)
        self._read_devices(now)
        st = self._last_state
        if st is None:
            raise LifecycleError("reset: the arm does not answer")
        self.pipe.safety.check(st, None, now)  # refresh the supervisor's view of the new state
        self.pipe.reset_safety(allow_recovery=False)
        self.pipe.safety.disarm_watchdog()
        self.pipe.reset_reference(st)
        self.pipe.restore_initial_parameters()
        self._was_latched = self.pipe.safety.latched
        self._was_recovery = self.pipe.safety.recovery
        if not self._was_latched:
            self._publish_event(m.SafetyRule.NONE, "world reset", now)
        self._publish_tick(True)

    # ------------------------------------------------------------------ the tick
    def _read_devices(self, now_s: float) -> None:
        """Read arm and F/T into ``_last_state`` / ``_last_wrench`` (None / NaN on failure)."""
        try:
            self._last_state = self._arm.read()
            arm_ok = True
        except Exception as e:  # noqa: BLE001 - NotConnectedError, timeouts, anything
            self._last_state = None
            arm_ok = False
            self._device_failed("arm", e, now_s)
        try:
            self._last_wrench = self._ft.read_array()
            ft_ok = True
        except Exception as e:  # noqa: BLE001
            self._last_wrench = np.full(6, np.nan)
            ft_ok = False
            self._device_failed("ft sensor", e, now_s)
        if arm_ok and ft_ok and self._device_fault:
            log.warning("devices answer again after: %s (the stop stays latched until reset)", self._device_fault)
            self._device_fault = ""
        self._fresh = True

    def tick(self, feed_watchdog: bool = False, publish: bool = True) -> None:
        """One control period. ``feed_watchdog``: this tick was asked for by a lockstep step.
        ``publish``: publish arm state and wrench for this tick (safety changes always are).

        In simulation the devices are read once per tick, right after the world advanced (that
        state is published and is the next tick's input: nothing else moves the world); on
        real hardware they are read at the start of the tick."""
        clock = time.perf_counter
        t0 = clock()
        now = self.hw.clock.now_s()
        if self.inbox is not None:
            self.inbox()
        self._drain(now)
        if feed_watchdog and self.pipe.safety.watchdog_age_s(now) is not None:
            self.pipe.feed_watchdog(now)
        reset = self._reset_requested
        if reset is not None and self._has_pstop:
            reset = self._reset_arm(reset)
        t1 = clock()
        # 1. read the devices
        if self.hw.advance is None or not self._fresh:
            self._read_devices(now)
        self._fresh = False
        st = self._last_state
        t2 = clock()
        # 2. pipeline: wrench processing, safety, controller, IK, ruckig
        out = self.pipe.tick(st if st is not None else _nan_state(now), self._last_wrench, now)
        t3 = clock()
        self._last_out = out
        verdict = out.verdict
        latched = self.pipe.safety.latched
        if latched and not self._was_latched:
            self._trips += 1
            self.counters.protective_stops += 1
            self._arm_protective_stop(verdict.reason or "protective stop")
            self._publish_event(rule_of(verdict.reason), verdict.reason or "protective stop", now)
        # While latched the watchdog's state is unknown to the verdict: it stays as it was (a
        # stop during watchdog braking is not "commands arrive again").
        wd = self._watchdog_expired if verdict.protective_stop else verdict.decelerate
        if wd != self._watchdog_expired:
            self._watchdog_expired = wd
            tmo = self.pipe.safety.cfg.watchdog_timeout_s
            self._publish_event(m.SafetyRule.WATCHDOG, f"watchdog expired: no command for {tmo:g} s, braking"
                                if wd else "watchdog cleared: commands arrive again", now)
        # 3. finish a reset request (the check above saw the unlocked arm)
        hold = False
        if reset is not None:
            self._reset_requested = None
            latched = self._finish_reset(reset, now)
            # Released (into NORMAL or RECOVERY): this tick's output, computed while latched, is
            # the braking cycle's command, which an arm with its own stop never ran and which
            # may lie in the obstacle; send nothing, the next tick restarts from what the arm
            # holds.
            hold = verdict.protective_stop
        self._was_latched = latched
        recovery = self.pipe.safety.recovery
        if self._was_recovery and not recovery and not latched:
            self._publish_event(m.SafetyRule.NONE, "recovery complete: the violation is gone, back to normal", now)
        self._was_recovery = recovery
        # 4. command the arm (a simulated UR in protective stop brakes on its own)
        arm_stopped = self._has_pstop and st is not None and st.safety_mode != SafetyMode.NORMAL
        if out.q_cmd_rad is not None and st is not None and not arm_stopped and not self._device_fault \
                and not latched and not hold:
            try:
                self._arm.servo_joint(out.q_cmd_rad)
            except SafetyStop:
                pass  # the arm stopped itself this very tick; the next read shows it
            except Exception as e:  # noqa: BLE001
                self._device_failed("arm", e, now)
        elif out.q_cmd_rad is not None and latched and not self._has_pstop and st is not None \
                and not self._device_fault:
            # An arm without its own protective stop brakes along the pipeline's stop cycle.
            try:
                self._arm.servo_joint(out.q_cmd_rad)
            except Exception as e:  # noqa: BLE001
                log.debug("braking servo: %s", e)
        t4 = clock()
        # 5. advance the world, then read it (simulation)
        t5 = t4
        if self.hw.advance is not None:
            try:
                self.hw.advance()
            except Exception as e:  # noqa: BLE001
                self._device_failed("world", e, now)
            t5 = clock()
            self._read_devices(self.hw.clock.now_s())
        t6 = clock()
        self.counters.ticks += 1
        # 6. publish
        self._publish_tick(publish)
        sec = self.tick_sections_s
        sec[0] = t1 - t0
        sec[1] = (t2 - t1) + (t6 - t5)
        sec[2] = t3 - t2
        sec[3] = t4 - t3
        sec[4] = t5 - t4
        sec[5] = clock() - t6

    def _reset_arm(self, reset: tuple[str, int]) -> tuple[str, int] | None:
        """Reset the arm's own protective stop. Returns ``reset`` when this tick may finish the
        reset, None while a worker is still at it (or after the arm refused: rejected here)."""
        if not self._async_reset:
            try:
                self._arm.reset_protective_stop()  # type: ignore[attr-defined]
            except PdlorError as e:
                log.warning("arm.reset_protective_stop: %s", e)
            self._fresh = False
            return reset
        job = self._reset_job
        if job is None:
            self._reset_job = _ArmReset(self._arm)
            return None
        if not job.done.is_set():
            return None
        self._reset_job = None
        if job.error is not None:
            self._reset_requested = None
            why = f"{type(job.error).__name__}: {job.error}"
            log.warning("arm reset failed: %s", why)
            self._reject_reset(reset, f"reset refused by the arm: {why}")
            return None
        self._fresh = False
        return reset

    def _reject_reset(self, reset: tuple[str, int], why: str) -> None:
        self.counters.commands_rejected += 1
        self.counters.rejected_by_key[reset[0]] += 1
        self.counters.last_rejected_reason = f"{reset[0]}: {why}"
        self._publish_ack(m.CommandAck(int(m.MsgType.RESET_PROTECTIVE_STOP), False, reset[1], why,
                                       stamp_s=self.hw.clock.now_s()))

    def _finish_reset(self, reset: tuple[str, int], now_s: float) -> bool:
        """Clear the pipeline's latch if its cause is gone; returns whether still latched."""
        if self.pipe.reset_safety():
            self._estop = False
            sup = self.pipe.safety
            if sup.recovery:
                why = (f"{sup.reason}: the cause persists; RECOVERY: only motions that reduce it are "
                       f"accepted, at {sup.cfg.recovery_speed_scale:g} x speed; rising further stops again")
                self._publish_event(rule_of(sup.reason), why, now_s)
            else:
                why = "protective stop reset"
                self._publish_event(m.SafetyRule.NONE, why, now_s)
            self._publish_ack(m.CommandAck(int(m.MsgType.RESET_PROTECTIVE_STOP), True, reset[1], why,
                                           stamp_s=now_s))
            return False
        why = self.pipe.safety.reset_refusal or self.pipe.safety.reason or "cause persists"
        self._arm_protective_stop(why)
        self._reject_reset(reset, f"reset refused, the cause persists: {why}")
        return True

    def _publish_tick(self, streams: bool = True) -> None:
        stamp = self.hw.clock.now_s()
        st = self._last_state
        out = self._last_out
        try:
            if streams:
                self._publish_streams(st, out, stamp)
            key = (self.pipe.safety.latched, self._estop, self._device_fault, self.pipe.safety.reason)
            if key != self._safety_key or self.counters.ticks % self._safety_every == 0:
                self._safety_key = key
                msg = self.safety_status(stamp)
                self.sink.safety(dataclasses.replace(msg, seq=self._next("safety")))
        except Exception as e:  # noqa: BLE001 - a transport hiccup never stops the loop
            self.counters.publish_errors += 1
            log.debug("publish: %s", e)

    def _publish_streams(self, st: ArmState | None, out: PipelineOutput | None, stamp: float) -> None:
        self.sink.arm_state(self.arm_state_msg(st, stamp))
        w_ctrl = out.wrench_ctrl if out is not None and out.wrench_ctrl is not None else np.zeros(6)
        self.sink.wrench(m.WrenchMsg(_finite_or_zero(self._last_wrench), _finite_or_zero(w_ctrl),
                                     "ft_sensor", self._ctrl_frame, stamp, self._next("wrench"),
                                     self._ctrl_flags))

    def arm_state_msg(self, st: ArmState | None, stamp_s: float, seq: int | None = None) -> m.ArmStateMsg:
        """The arm state message of ``st``; ``seq``: its sequence number (None: the stream's
        next, which this call takes)."""
        status = self._status_bits()
        if st is None:
            q = dq = np.zeros(6)
            tcp = np.array([0, 0, 0, 0, 0, 0, 1.0])
            robot_mode = int(RobotMode.DISCONNECTED)
        else:
            q, dq = st.q_rad, st.dq_rad_s
            tcp = st.tcp_pose_b.as_array()
            robot_mode = int(st.robot_mode) if not self._device_fault else int(RobotMode.DISCONNECTED)
            if max(map(abs, dq.tolist())) > 1e-3:
                status |= m.STATUS_MOVING
        return m.ArmStateMsg(_finite_or_zero(q), _finite_or_zero(dq), tcp, self.counters.ticks, robot_mode,
                             self._wire_safety_mode(st), int(_MODE_TO_WIRE[self.pipe.mode]), status,
                             stamp_s, self._next("arm") if seq is None else seq)

    def step_reply(self) -> m.StepReply:
        """The state now, as a lockstep step reply (no seq advance on the stream counters)."""
        stamp = self.hw.clock.now_s()
        out = self._last_out
        w_ctrl = out.wrench_ctrl if out is not None and out.wrench_ctrl is not None else np.zeros(6)
        arm = self.arm_state_msg(self._last_state, stamp, self._seq["arm"])
        wr = m.WrenchMsg(_finite_or_zero(self._last_wrench), _finite_or_zero(w_ctrl), "ft_sensor",
                         self._ctrl_frame, stamp, self._seq["wrench"], self._ctrl_flags)
        return m.StepReply(arm, wr, self.safety_status(stamp), stamp)


class _ArmReset:
    """``arm.reset_protective_stop()`` in a daemon thread; ``done`` is set when it returned
    (``error``: what it raised)."""

    def __init__(self, arm: Any) -> None:
        self.done = threading.Event()
        self.error: BaseException | None = None
        self._arm = arm
        threading.Thread(target=self._run, name="pdlor-arm-reset", daemon=True).start()

    def _run(self) -> None:
        try:
            self._arm.reset_protective_stop()
        except Exception as e:  # noqa: BLE001 - reported as the reset's rejection
            self.error = e
        finally:
            self.done.set()


def _finite_or_zero(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a if all_finite(a) else np.where(np.isfinite(a), a, 0.0)


def _nan_state(now_s: float) -> ArmState:
    return ArmState(now_s, np.full(6, np.nan), np.full(6, np.nan), Pose.identity(),
                    RobotMode.DISCONNECTED, SafetyMode.FAULT)


__all__ = ["ControlLoop", "Counters", "Hardware", "ListSink", "LoopConfig", "Sink", "build_hardware",
           "rule_of"]
