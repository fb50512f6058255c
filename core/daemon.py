"""``pdlor daemon``: the robot daemon. One process per arm; a Zenoh peer that owns the one
fixed-rate control loop (:mod:`pdlor.robot_loop`) and the key space ``pdlor/<robot_id>/...``
(:mod:`pdlor.messages`).

Clock modes
-----------
* ``realtime``: the loop runs at ``rate_hz`` against the wall clock with absolute deadlines
  (sleep to ``spin_s`` before the deadline, then spin, taking commands from Zenoh's FIFO as
  they arrive; the next tick applies them); a tick that ends after the next
  deadline counts as missed, and after more than a whole period late the schedule is
  re-anchored (no burst of catch-up ticks). In simulation every tick advances the world by one
  control period, so simulated time follows the wall clock as long as no deadline is missed.
  Camera frames are rendered in their own thread at ``camera_rate_hz``.
* ``lockstep``: nothing moves until a client asks: a ``step`` query carries a tick count and
  optionally one command, and is answered with the state after the ticks. Commands put on the
  command keys in between are applied at the next tick. Camera frames are rendered when a step
  asks for one (``request``), every 1/``camera_rate_hz`` of simulated time (``cadence``) or
  never (``off``). The ticks of a step request keep the command watchdog fed: time only moves
  when the client is alive. Step and reset queries wait in Zenoh's FIFOs; the main thread
  serves them in turn and busy-waits ``lockstep_spin_s`` after each reply for the next one.

Stopping: SIGINT or SIGTERM stops the loop, brakes the arm, shuts the devices down, withdraws
the liveliness token, closes the session and exits 0.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import gc
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pdlor import __version__, _native
from pdlor import messages as m
from pdlor.config import from_mapping, read_toml
from pdlor.control.pipeline import PipelineConfig
from pdlor.errors import ConfigError, DeviceNotAvailableError, PdlorError, ProtocolError
from pdlor.robot_loop import TICK_SECTIONS, ControlLoop, Hardware, LoopConfig, build_hardware
from pdlor.thread_sched import CpuWakeLatency, ThreadSchedClock
from pdlor.transport import DEFAULT_ENDPOINT, check_endpoint, open_session
from pdlor.world_lease import WorldLease

_yield_cpu: Callable[[], None] = getattr(os, "sched_yield", None) or (lambda: None)

log = logging.getLogger("pdlor.daemon")

ROBOT_MODEL = "UR10"


@dataclass(frozen=True)
class DaemonConfig:
    """The ``[daemon]`` table of a daemon config file (command-line options override it)."""

    robot_id: str = m.DEFAULT_ROBOT_ID
    """Robot name in the key space ``pdlor/<robot_id>/...`` (A-Z a-z 0-9 _ -)."""
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    """Zenoh endpoints to listen on."""
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to (e.g. a router)."""
    rate_hz: float = 500.0
    """Control rate (Hz); in simulation the period must be a whole number of physics steps."""
    clock: Literal["realtime", "lockstep"] = "realtime"
    """Clock mode (see the module docstring)."""
    hardware: Literal["sim", "fake", "real", "hil"] = "sim"
    """Devices: sim (PyBullet world), fake (kinematic fakes), real (the RTDE / CAN / RealSense
    drivers on the ``[hardware]`` devices) or hil (the same drivers against ``pdlor sim robot``)."""
    camera: bool = True
    """Publish camera frames."""
    camera_rate_hz: float = 30.0
    """Camera frame rate: wall clock in realtime, simulated time with lockstep_camera=cadence."""
    lockstep_camera: Literal["request", "cadence", "off"] = "request"
    """Lockstep rendering: on a step with FLAG_RENDER, at camera_rate_hz of sim time, or never."""
    lockstep_publish: Literal["step", "tick"] = "step"
    """Lockstep: publish arm state and wrench after the last tick of each step (``step``) or
    after every tick (``tick``, slower). Realtime always publishes every tick."""
    spin_s: float = 0.0002
    """Realtime: busy-wait this long before each deadline instead of sleeping (s). Commands
    that arrive while the loop spins are decoded (and their latency stamped) at once; those
    that arrive while it sleeps wait in Zenoh's FIFO until it wakes. With spin_s >= the period
    the loop never sleeps (one CPU stays busy) and every command is taken when it arrives."""
    rt_priority: int = 0
    """Realtime: run the control loop thread under SCHED_FIFO at this priority (1-99; Linux,
    needs CAP_SYS_NICE or root). 0 = normal scheduling. On a loaded machine this is what keeps
    the 500 Hz period; a failure to set it is logged and the loop runs normally."""
    loop_cpu: int = -1
    """Run the control loop (realtime or lockstep) on this CPU alone and keep the daemon's
    other threads and child processes (Zenoh's, the camera's, a spawned simulator) on the
    others (Linux ``sched_setaffinity``; the CPU must be one this process may use). The usual
    companion of an isolated CPU (``isolcpus``) on a real cell. -1: no pinning."""
    lockstep_spin_s: float = 0.002
    """Lockstep: after each reply, busy-wait this long for the next step request (s) instead
    of sleeping: a client that asks again within it (a policy that computes its action in
    less) is served at once by a thread and caches still warm. Then the daemon polls with
    sleeps that grow with the idle time (0.2 ms, at most 5 ms). 0: never busy-wait."""
    cpu_wake_latency_us: int = 0
    """While the loop runs (realtime or lockstep), ask the kernel (PM QoS,
    ``/dev/cpu_dma_latency``) to wake every CPU from idle within this many microseconds.
    0: idle CPUs poll instead of halting, so Zenoh's receivers and local clients run the
    moment they are woken (the idle CPUs stay busy). -1: leave the system's setting alone.
    Needs root or write access to the device; a refusal is logged and the loop runs without it
    (info ``cpu_wake_latency``)."""
    shared_memory: bool = True
    """Zenoh shared memory between local processes (camera frames)."""
    safety_status_rate_hz: float = 10.0
    """Safety status republish rate when nothing changes (Hz)."""
    zero_ft_on_start: bool = True
    """Take the F/T bias at start-up (no contact!)."""
    intrinsics_period_s: float = 1.0
    """Republish the camera intrinsics this often (s)."""
    stats_window: int = 30000
    """Tick periods kept for the loop statistics in the info reply."""

    def __post_init__(self) -> None:
        m.check_robot_id(self.robot_id, "robot_id")
        for name, lo, hi in (("rate_hz", 1.0, 2000.0), ("camera_rate_hz", 1e-3, 1000.0),
                             ("safety_status_rate_hz", 1e-3, 1000.0), ("intrinsics_period_s", 1e-3, 3600.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{name} must be in [{lo:g}, {hi:g}], got {v!r}")
        if type(self.stats_window) is not int or not 16 <= self.stats_window <= 10_000_000:
            raise ConfigError(f"stats_window must be an integer in [16, 10000000] tick periods, got {self.stats_window!r}")
        if not 0.0 <= self.spin_s <= 0.01:
            raise ConfigError("spin_s must be in [0, 0.01]")
        if not 0.0 <= self.lockstep_spin_s <= 1.0:
            raise ConfigError("lockstep_spin_s must be in [0, 1]")
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError("rt_priority must be in [0, 99] (0: normal scheduling)")
        if type(self.loop_cpu) is not int or not -1 <= self.loop_cpu <= 4095:
            raise ConfigError("loop_cpu must be an integer CPU number, or -1 (no pinning)")
        if type(self.cpu_wake_latency_us) is not int or not -1 <= self.cpu_wake_latency_us <= 1_000_000:
            raise ConfigError("cpu_wake_latency_us must be an integer in [-1, 1000000] (-1: leave it alone)")
        if not self.listen and not self.connect:
            raise ConfigError("give at least one listen or connect endpoint")
        for ep in self.listen:
            check_endpoint(ep, "listen endpoint")
        for ep in self.connect:
            check_endpoint(ep, "connect endpoint")
        if self.clock == "lockstep" and self.hardware in ("real", "hil"):
            raise ConfigError(f"hardware {self.hardware!r} runs on the wall clock; lockstep needs sim or fake")


@dataclass(frozen=True)
class DaemonFile:
    """A whole daemon config file: ``[daemon]``, ``[pipeline]`` (with its nested tables such as
    ``[pipeline.safety]``), ``[sim]`` (:class:`~pdlor.sim_hardware.world.SimWorldConfig`) and
    ``[hardware]`` (:class:`~pdlor.hardware.HardwareConfig`: ``[hardware.arm]``,
    ``[hardware.ft]``, ``[hardware.camera]``, ``[hardware.hil]``; real and hil only)."""

    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    sim: Any = None
    hardware: Any = None


def load_config(path: str | Path | None) -> DaemonFile:
    """Read a daemon TOML file; unknown tables or keys raise ConfigError."""
    if path is None:
        return DaemonFile()
    data = read_toml(path)
    unknown = sorted(set(data) - {"daemon", "pipeline", "sim", "hardware"})
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {unknown}; known: ['daemon', 'pipeline', 'sim', 'hardware']")
    d = from_mapping(DaemonConfig, data.get("daemon", {}), "daemon")
    p = from_mapping(PipelineConfig, data.get("pipeline", {}), "pipeline")
    sim = None
    if "sim" in data:
        from pdlor.sim_hardware.world import SimWorldConfig

        sim = from_mapping(SimWorldConfig, data["sim"], "sim")
    hw = None
    if "hardware" in data:
        from pdlor.hardware import HardwareConfig

        hw = from_mapping(HardwareConfig, data["hardware"], "hardware")
    return DaemonFile(d, p, sim, hw)


# ============================================================================ zenoh side


INFO_MAX_WAIT_S = 0.25
"""Realtime: an info query waits at most this long for idle time in the loop (s)."""
INFO_MARGIN_S = 0.0002
"""Realtime: an info reply is built only when the loop has its recent cost + this left (s)."""
INFO_PENDING_MAX = 16
"""Realtime: info queries taken from Zenoh's FIFO and not yet answered, at most."""

STEP_QUEUE_SIZE = 64
"""Lockstep: step and reset queries Zenoh holds for the main thread, per queryable."""
IDLE_POLL_MIN_S = 0.0002
IDLE_POLL_MAX_S = 0.005
"""Lockstep, after ``lockstep_spin_s`` without a request: the sleep between polls, 5 % of the
idle time so far within these bounds (s)."""

PUBLISHED_STATES_KEPT = 256
"""Arm states whose publication time the sink remembers (0.5 s at 500 Hz): a command stamped
with the stamp of one of them is measured from that publication."""


class ZenohSink:
    """The loop's :class:`~pdlor.robot_loop.Sink` on Zenoh publishers."""

    def __init__(self, session: Any, k: m.KeySpace, internal_camera: bool = False) -> None:
        """``internal_camera``: publish frames on ``internal/camera/*`` (the camera node)."""
        import zenoh

        rt = dict(express=True, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME)
        self._arm = session.declare_publisher(k.arm_state, **rt)
        self._wrench = session.declare_publisher(k.wrench, **rt)
        self._status = session.declare_publisher(k.safety_status, express=True,
                                                 congestion_control=zenoh.CongestionControl.DROP)
        self._event = session.declare_publisher(k.safety_event, express=True,
                                                congestion_control=zenoh.CongestionControl.BLOCK,
                                                priority=zenoh.Priority.INTERACTIVE_HIGH)
        self._ack = session.declare_publisher(k.cmd_ack, express=True,
                                              congestion_control=zenoh.CongestionControl.DROP)
        img = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)
        if internal_camera:
            ck = (k.internal_camera_key("color"), k.internal_camera_key("depth"), k.internal_camera_key("intrinsics"))
        else:
            ck = (k.camera_color, k.camera_depth, k.camera_intrinsics)
        self._color = session.declare_publisher(ck[0], **img)
        self._depth = session.declare_publisher(ck[1], **img)
        self._intr = session.declare_publisher(ck[2], **img)
        self._forward = {"color": self._color, "depth": self._depth, "intrinsics": self._intr}
        self._all = [self._arm, self._wrench, self._status, self._event, self._ack, self._color,
                     self._depth, self._intr]
        self._img_seq = 0
        # When each recent arm state went out (its stamp -> time.monotonic() after the put),
        # for the state -> command latency of commands stamped with the state they answer.
        self._published: dict[float, float] = {}
        self._published_order: collections.deque[float] = collections.deque()

    def arm_state(self, msg: m.ArmStateMsg) -> None:
        self._arm.put(msg.encode())
        stamp = msg.stamp_s
        if stamp not in self._published:
            order = self._published_order
            if len(order) >= PUBLISHED_STATES_KEPT:
                self._published.pop(order.popleft(), None)
            order.append(stamp)
        self._published[stamp] = time.monotonic()

    def published_at(self, stamp_s: float) -> float | None:
        """``time.monotonic()`` when the arm state stamped ``stamp_s`` was published (one of
        the last :data:`PUBLISHED_STATES_KEPT`), else None."""
        return self._published.get(stamp_s)

    def wrench(self, msg: m.WrenchMsg) -> None:
        self._wrench.put(msg.encode())

    def safety(self, msg: m.SafetyStatusMsg) -> None:
        (self._event if msg.event else self._status).put(msg.encode())

    def ack(self, msg: m.CommandAck) -> None:
        self._ack.put(msg.encode())

    def frame(self, frame: Any, with_intrinsics: bool) -> None:
        """Publish an :class:`~pdlor.drivers.base.RgbdFrame` (colour, depth, intrinsics)."""
        self._img_seq += 1
        s = frame.stamp_s
        self._color.put(m.ImageMsg(m.ImageKind.COLOR, frame.color_rgb, frame.sequence, frame.dropped_before,
                                   frame.frame, s, self._img_seq).encode())
        self._depth.put(m.ImageMsg(m.ImageKind.DEPTH, frame.depth_m, frame.sequence, frame.dropped_before,
                                   frame.frame, s, self._img_seq).encode())
        if with_intrinsics:
            self.intrinsics(frame.intrinsics, s)

    def intrinsics(self, K: Any, stamp_s: float) -> None:
        self._intr.put(m.CameraIntrinsicsMsg(K.width, K.height, K.fx, K.fy, K.cx, K.cy,
                                             tuple(K.coeffs), "camera_color_optical", stamp_s).encode())

    def forward(self, leaf: str, payload: Any) -> None:
        """Re-publish a camera node payload (ZBytes, unchanged) on ``camera/<leaf>``."""
        pub = self._forward.get(leaf)
        if pub is not None:
            pub.put(payload)

    def undeclare(self) -> None:
        for p in self._all:
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001 - session may be closing
                pass


class LoopStats:
    """Ring buffer of realtime tick periods (s) for the info reply and the benchmark."""

    def __init__(self, n: int) -> None:
        self.periods = np.zeros(max(16, n))
        self.n = 0
        self.work = np.zeros(max(16, n))

    def add(self, period_s: float, work_s: float) -> None:
        i = self.n % len(self.periods)
        self.periods[i] = period_s
        self.work[i] = work_s
        self.n += 1

    def summary(self) -> dict[str, float]:
        k = min(self.n, len(self.periods))
        if k == 0:
            return {"samples": 0}
        p = np.sort(self.periods[:k])  # SIMD-sorted: cheaper than np.percentile's partition
        w = np.sort(self.work[:k])
        return {"samples": int(k), "period_p50_us": _quantile(p, 0.5) * 1e6,
                "period_p99_us": _quantile(p, 0.99) * 1e6, "period_max_us": float(p[-1]) * 1e6,
                "work_p50_us": _quantile(w, 0.5) * 1e6, "work_p99_us": _quantile(w, 0.99) * 1e6}


def _quantile(a_sorted: np.ndarray, q: float) -> float:
    """The ``q`` quantile of a sorted, non-empty array, interpolated linearly (numpy's
    default method)."""
    x = q * (len(a_sorted) - 1)
    lo = int(x)
    hi = min(lo + 1, len(a_sorted) - 1)
    return float(a_sorted[lo] + (a_sorted[hi] - a_sorted[lo]) * (x - lo))


class MissLog:
    """Where the time of the realtime loop's missed ticks went: each :data:`TICK_SECTIONS`
    duration's typical value (an exponential average over ~100 ticks) and the last ``n``
    missed ticks with how late they started, their section durations and what made them late:
    the section that ran longest over its typical duration, or ``late_start`` when the tick
    started later than that (judged when the miss happens, against the typical values then)."""

    def __init__(self, n: int = 64, alpha: float = 0.01) -> None:
        self.typical_s = [0.0] * len(TICK_SECTIONS)
        self.alpha = alpha
        self.entries: collections.deque[
            tuple[int, float, float, tuple[float, ...], str, float, tuple[float, float, float]]] = \
            collections.deque(maxlen=n)

    def tick(self, sections_s: list[float]) -> None:
        """Every tick: update the typical durations."""
        a, t = self.alpha, self.typical_s
        for i, v in enumerate(sections_s):
            t[i] += a * (v - t[i])

    def missed(self, tick: int, late_start_s: float, work_s: float, sections_s: list[float],
               run_queue_s: float = math.nan, on_cpu_s: float = math.nan, window_s: float = math.nan) -> None:
        """``run_queue_s`` / ``on_cpu_s``: the loop thread's run-queue wait and on-CPU time
        (:class:`~pdlor.thread_sched.ThreadSchedClock`) over ``window_s``, from the previous
        tick's start to this tick's end (NaN where the kernel does not say)."""
        ex = [v - t for v, t in zip(sections_s, self.typical_s, strict=True)]
        i = max(range(len(ex)), key=ex.__getitem__)
        cause, excess = ("late_start", late_start_s) if late_start_s > ex[i] else (TICK_SECTIONS[i], ex[i])
        self.entries.append((tick, late_start_s, work_s, tuple(sections_s), cause, excess,
                             (run_queue_s, on_cpu_s, window_s)))

    def summary(self, last: int = 8) -> dict[str, Any]:
        """``typical_us`` per section; how many logged misses each cause made late
        (``largest_excess``) with the median excess; the ``last`` few in full."""
        names = TICK_SECTIONS
        entries = list(self.entries)
        cause = collections.Counter(e[4] for e in entries)
        excess_us = sorted(e[5] * 1e6 for e in entries)
        known = [e for e in entries if math.isfinite(e[6][0])]
        waits_us = sorted(e[6][0] * 1e6 for e in known)
        return {
            "logged": len(entries),
            "typical_us": {n: round(v * 1e6, 1) for n, v in zip(names, self.typical_s, strict=True)},
            "largest_excess": dict(cause.most_common()),
            "largest_excess_p50_us": round(_quantile(np.asarray(excess_us), 0.5), 1) if excess_us else None,
            # Misses whose lateness this kernel's scheduler explains (the loop thread waited on
            # the run queue for at least half the excess), of those the kernel reported on.
            "scheduler_reported": len(known),
            "run_queue_explains": sum(1 for e in known if e[6][0] >= 0.5 * e[5]),
            "run_queue_wait_p50_us": round(_quantile(np.asarray(waits_us), 0.5), 1) if waits_us else None,
            "last": [{"tick": k, "start_late_us": round(late * 1e6, 1), "work_us": round(w * 1e6, 1),
                      "cause": c, "excess_us": round(x * 1e6, 1),
                      "sections_us": {n: round(v * 1e6, 1) for n, v in zip(names, sec, strict=True)},
                      "window_us": _us_or_none(win), "on_cpu_us": _us_or_none(cpu),
                      "run_queue_wait_us": _us_or_none(rq)}
                     for k, late, w, sec, c, x, (rq, cpu, win) in entries[-last:]],
        }


class LockstepStats:
    """Where a lockstep daemon's time goes, summed since it started: waiting for requests
    (busy-waiting or sleeping), serving them (of which the ticks) and handing each reply to
    Zenoh; and how many requests came while the daemon busy-waited (``lockstep_spin_s``). A
    client that times its own requests subtracts the daemon's share from its wall time to get
    the transport and its own Python (``bench/bench_lockstep.py`` does)."""

    def __init__(self) -> None:
        self.requests = 0
        self.resets = 0
        self.ticks = 0
        self.taken_spinning = 0
        self.waited_s = 0.0
        self.ticks_s = 0.0
        self.serve_s = 0.0
        self.reply_s = 0.0
        self.cut_short = 0
        """Steps stopped at their request's timeout (its client had given up)."""

    def served(self, is_reset: bool, n_ticks: int, waited_s: float, spinning: bool, ticks_s: float,
               serve_s: float) -> None:
        """One request, counted before its reply goes out (so a client that asks for the info
        right after its reply sees it): ``waited_s`` idle before it was taken (``spinning``:
        while busy-waiting)."""
        if is_reset:
            self.resets += 1
        else:
            self.requests += 1
        self.ticks += n_ticks
        self.taken_spinning += bool(spinning)
        self.waited_s += waited_s
        self.ticks_s += ticks_s
        self.serve_s += serve_s

    def replied(self, reply_s: float) -> None:
        """The hand-off of that request's reply to Zenoh took ``reply_s``."""
        self.reply_s += reply_s

    def summary(self) -> dict[str, Any]:
        n = self.requests + self.resets
        per = (lambda x: round(x / n * 1e6, 1)) if n else (lambda x: None)
        return {
            "requests": self.requests, "resets": self.resets, "ticks": self.ticks,
            "taken_spinning": self.taken_spinning, "cut_short": self.cut_short,
            "waited_s": self.waited_s, "ticks_s": self.ticks_s, "serve_s": self.serve_s, "reply_s": self.reply_s,
            "per_request_us": {"waited": per(self.waited_s), "ticks": per(self.ticks_s),
                               "serve_other": per(self.serve_s - self.ticks_s), "reply": per(self.reply_s)},
            "tick_us": round(self.ticks_s / self.ticks * 1e6, 1) if self.ticks else None,
            "note": "step and reset requests; waited: idle between the previous reply and taking the "
                    "request from Zenoh's FIFO; taken_spinning: taken while busy-waiting (lockstep_spin_s); "
                    "cut_short: steps stopped when their request's timeout passed; "
                    "ticks: the control ticks (with lockstep_camera = cadence, their renders); "
                    "serve_other: decoding, the request's command, a render on request, a reset, building "
                    "the reply; reply: query.reply and its final",
        }


def _us_or_none(x_s: float) -> float | None:
    return round(x_s * 1e6, 1) if math.isfinite(x_s) else None


class Daemon:
    """The daemon process: hardware, loop, Zenoh session. :meth:`run` blocks until stopped."""

    def __init__(self, cfg: DaemonConfig, pipeline_cfg: PipelineConfig | None = None, sim_cfg: Any = None,
                 config_path: str | Path | None = None, hardware_cfg: Any = None) -> None:
        """``hardware_cfg``: :class:`~pdlor.hardware.HardwareConfig` for real/hil (None: defaults)."""
        self.cfg = cfg
        self._hardware_cfg = hardware_cfg
        self._config_path = config_path
        self._camera_node: Any = None
        self.keys = m.keys(cfg.robot_id)
        self.lockstep = cfg.clock == "lockstep"
        self._stop = threading.Event()
        self._step_subs: list[Any] = []  # lockstep: the step and reset queryables' FIFOs
        self.lockstep_stats = LockstepStats()
        self.lease = WorldLease()
        """Lockstep: which client steps the world (the one whose token lives, see world_lease)."""
        self._held_warned: set[tuple[int, int | None]] = set()
        self._served_ticks: tuple[int, float] = (0, 0.0)
        self._info_sub: Any = None
        self._camera_sub: Any = None
        self._info_pending: collections.deque[tuple[float, Any]] = collections.deque()
        self._info_cost_s = 0.001
        self._info_costs: collections.deque[float] = collections.deque([0.001], maxlen=8)
        self._hw: Hardware | None = None
        self._session: Any = None
        self._decls: list[Any] = []
        self._cmd_sub: Any = None
        self._sink: ZenohSink | None = None
        self.loop: ControlLoop | None = None
        self._loop_cpus: dict[str, Any] | None = None  # loop_cpu: what was pinned where
        self.stats = LoopStats(cfg.stats_window)
        self.cmd_latency = LoopStats(4096)
        """Command latency, client stamp -> the daemon takes the command (realtime: from Zenoh's
        FIFO, as it arrives while the loop spins or at its next tick; lockstep: Zenoh's
        callback), same-host clients only."""
        self.state_cmd_latency = LoopStats(4096)
        self.misses = MissLog()
        self._loop_sched: ThreadSchedClock | None = None
        self._cpu_wake: CpuWakeLatency | None = None
        self._pipeline_cfg = pipeline_cfg
        self._sim_cfg = sim_cfg
        self._world_lock = threading.RLock()
        self._started_wall = time.time()
        self._camera_thread: threading.Thread | None = None
        self._frames_published = 0
        self._last_intr_t = -1e9
        self._next_render_sim_t = 0.0

    # ------------------------------------------------------------------ set-up
    def _sim_payload(self, pcfg: PipelineConfig | None) -> PipelineConfig | None:
        """Simulated hardware: a pipeline configured without a payload compensates the
        simulated tool's (the F/T carries 0.425 kg; uncompensated, tilting the tool read as up
        to 8 N of external force, which the admittance followed and the force limit counted).
        A payload set in the config is kept."""
        if self.cfg.hardware != "sim":
            return pcfg
        from pdlor.sim_hardware.world import SimWorldConfig, world_payload_ft

        pcfg = pcfg or PipelineConfig()
        w = pcfg.wrench
        if w.payload_mass_kg != 0.0:
            return pcfg
        mass, com = world_payload_ft(self._sim_cfg or SimWorldConfig())
        log.info("pipeline payload from the simulated tool: %.3f kg, centre of mass %s m in ft_sensor",
                 mass, [round(v, 4) for v in com])
        return dataclasses.replace(pcfg, wrench=dataclasses.replace(w, payload_mass_kg=mass, payload_com_ft_m=com))

    def open(self) -> None:
        c = self.cfg
        self._reserve_loop_cpu()  # first: every thread and child made from here on avoids it
        if c.hardware in ("real", "hil"):
            from pdlor.hardware import build_device_hardware

            self._hw = build_device_hardware(c.hardware, self._hardware_cfg, camera=c.camera,
                                             camera_rate_hz=c.camera_rate_hz, config_path=self._config_path)
        else:
            self._hw = build_hardware(c.hardware, c.rate_hz, self.lockstep, self._sim_cfg)
        try:
            self._session = open_session(c.listen, c.connect, shared_memory=c.shared_memory)
            self._sink = ZenohSink(self._session, self.keys)
            lcfg = LoopConfig(rate_hz=c.rate_hz, safety_status_rate_hz=c.safety_status_rate_hz,
                              zero_ft_on_start=c.zero_ft_on_start, lockstep=self.lockstep)
            self.loop = ControlLoop(self._hw, self._sink, lcfg, self._sim_payload(self._pipeline_cfg))
            self.loop.start()
            s = self._session
            k = self.keys
            if self.lockstep:
                self._decls.append(s.declare_subscriber(k.commands_wildcard, self._on_command))
            else:
                # Realtime: commands wait in Zenoh's own FIFO (no Python, no GIL on Zenoh's
                # threads) and the loop takes them at the start of each tick. A Python callback
                # would take the GIL while the loop spins to its deadline and start the tick
                # late. A full FIFO holds Zenoh's receiver back (nothing is dropped) until
                # the next tick empties it; in lockstep no tick may come, so a callback queues.
                import zenoh

                self._cmd_sub = s.declare_subscriber(
                    k.commands_wildcard, zenoh.handlers.FifoChannel(self.loop.cfg.command_queue_size))
                self._decls.append(self._cmd_sub)
                self.loop.inbox = self._poll_commands
            if self.lockstep:
                self._decls.append(s.declare_queryable(k.info, self._on_info))
            else:
                # Realtime: info queries wait in Zenoh's FIFO and the loop answers them in its
                # idle time (building the reply takes the GIL for ~1 ms: on Zenoh's thread it
                # would stall the tick it lands in; polled at 10 Hz that was 180-780 missed
                # deadlines per minute).
                import zenoh

                self._info_sub = s.declare_queryable(k.info, zenoh.handlers.FifoChannel(16))
                self._decls.append(self._info_sub)
            if self.lockstep:
                # Step and reset queries wait in Zenoh's FIFOs for the main thread, which
                # busy-waits for them for lockstep_spin_s after each reply: no Python on Zenoh's
                # threads, no hand-off between threads, and the ticks run on warm caches.
                import zenoh

                self._step_subs = [s.declare_queryable(key, zenoh.handlers.FifoChannel(STEP_QUEUE_SIZE))
                                   for key in (k.step, k.reset)]
                self._decls.extend(self._step_subs)
                # One client at a time holds the world, for as long as its token lives.
                self._decls.append(s.liveliness().declare_subscriber(k.clients, self._on_client_token, history=True))
            else:
                self._decls.append(s.declare_queryable(k.step, self._on_step))
                self._decls.append(s.declare_queryable(k.reset, self._on_reset))
            if self.lockstep:
                self._decls.append(s.declare_subscriber(k.internal_camera, self._on_camera_node))
            else:
                # The camera node's frames (realtime simulation) wait in a FIFO too and the loop
                # forwards them in its idle time: no Python on Zenoh's threads during a tick.
                import zenoh

                self._camera_sub = s.declare_subscriber(k.internal_camera, zenoh.handlers.FifoChannel(16))
                self._decls.append(self._camera_sub)
            self._decls.append(s.liveliness().declare_token(k.alive))
            # Build one info reply now: the first one pays for one-time lookups (package
            # metadata, ~15 ms) that must not land in a realtime tick's idle time.
            m.InfoReply(_json_safe(self.info())).encode()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Tear everything down (idempotent, never raises)."""
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decls.clear()
        if self.loop is not None:
            with self._world_lock:
                self.loop.shutdown()
            # Zenoh may keep a declared callback's closure (and so this object) past the
            # undeclare; the loop, its pipeline and ruckig's native objects must not wait on it
            self.loop = None
        if self._sink is not None:
            self._sink.undeclare()
            self._sink = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass
            self._session = None
        if self._hw is not None:
            try:
                self._hw.close()
            except Exception as e:  # noqa: BLE001
                log.warning("closing hardware: %s", e)
            self._hw = None

    def _reserve_loop_cpu(self) -> None:
        """``loop_cpu``: move this (main) thread, and so every thread and process it creates
        from now on, off the loop's CPU; :meth:`_pin_loop_thread` puts the loop on it."""
        cpu = self.cfg.loop_cpu
        if cpu < 0:
            return
        if not hasattr(os, "sched_setaffinity"):
            raise ConfigError("loop_cpu needs Linux (sched_setaffinity)")
        allowed = os.sched_getaffinity(0)
        if cpu not in allowed:
            raise ConfigError(f"loop_cpu {cpu}: not a CPU this process may run on (allowed: {sorted(allowed)})")
        others = allowed - {cpu}
        if not others:
            log.warning("loop_cpu %d is the only CPU this process may use: nothing to keep off it", cpu)
        self._loop_cpus = {"requested": cpu, "others": sorted(others or allowed), "loop_thread": None,
                           "threads_moved": 0}
        if others:
            os.sched_setaffinity(0, others)
            self._keep_off_loop_cpu()  # the threads that exist already (e.g. a BLAS pool made at import)

    def _keep_off_loop_cpu(self, loop_tid: int | None = None) -> None:
        """Move every thread of this process but the loop's off ``loop_cpu``. A thread inherits
        its creator's CPUs, and Zenoh starts some of its threads lazily, from whichever thread
        first needs them (the loop's, for a put): the loop calls this about once a second."""
        lc = self._loop_cpus
        if lc is None:
            return
        cpu, others = self.cfg.loop_cpu, set(lc["others"])
        if cpu in others:
            return  # the only CPU there is
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            return
        for tid in tids:
            if tid == loop_tid:
                continue
            try:
                if cpu in os.sched_getaffinity(tid):
                    os.sched_setaffinity(tid, others)
                    lc["threads_moved"] += 1
            except OSError:  # ended meanwhile
                pass

    def _pin_loop_thread(self) -> int | None:
        """Called on the loop's thread as it starts: run it on ``loop_cpu`` alone. Returns its
        native thread id (None without ``loop_cpu``)."""
        if self._loop_cpus is None:
            return None
        os.sched_setaffinity(0, {self.cfg.loop_cpu})
        self._loop_cpus["loop_thread"] = sorted(os.sched_getaffinity(0))
        return threading.get_native_id()

    def request_stop(self, *_: object) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ zenoh callbacks
    def _poll_commands(self, limit: int | None = None) -> int:
        """Take commands from Zenoh's FIFO (realtime), decode them and queue them for the loop:
        at most ``limit`` (default: what the loop's queue has room for, so one tick never
        applies more than ``command_queue_size``; the rest waits in the FIFO). Called as the
        loop's inbox at the start of a tick and while the loop waits for its deadline, so a
        command is decoded (and its latency stamped) when it arrives, not in the next tick.
        Returns how many it took."""
        sub = self._cmd_sub
        loop = self.loop
        if loop is None or sub is None:
            return 0
        room = loop.queue_room()
        n = room if limit is None else min(limit, room)
        taken = 0
        while taken < n:
            sample = _try_take(sub, "command subscriber")
            if sample is None:
                break
            taken += 1
            self._on_command(sample)
        return taken

    def _wait_until(self, deadline: float, clock: Callable[[], float] = time.perf_counter) -> None:
        """Realtime: idle until ``deadline`` (``clock`` seconds). First forward the camera
        node's frames and answer the pending info queries that fit, then sleep until
        ``spin_s`` before the deadline, then spin. While spinning, commands are taken from
        Zenoh's FIFO as they arrive (:meth:`_poll_commands`); between polls sched_yield gives
        the CPU to any other runnable thread of this core. The spin keeps the CPU awake: a
        halted vCPU wakes late and runs the next tick on cold caches."""
        self._forward_camera_frames()
        self._serve_info_queries(deadline, clock)
        remaining = deadline - clock() - self.cfg.spin_s
        if remaining > 0:
            time.sleep(remaining)
        poll = self._poll_commands if self._cmd_sub is not None else (lambda limit=None: 0)
        while clock() < deadline:
            if not poll(1):
                _yield_cpu()

    def _on_command(self, sample: Any) -> None:
        loop = self.loop
        if loop is None:
            return
        key = str(sample.key_expr)
        expect = self.keys.command_type_of(key)
        suffix = key[len(self.keys.prefix) + 1:]
        if expect is None:
            # Counted but not acknowledged (an ack answering a stray key could feed a loop).
            loop.counters.malformed += 1
            loop.counters.malformed_by_key[suffix] += 1
            return
        try:
            msg = m.decode(sample.payload.to_bytes(), expect)
        except Exception as e:  # noqa: BLE001 - whatever the bytes are, the daemon stays up
            why = str(e) if isinstance(e, ProtocolError) else f"undecodable: {type(e).__name__}: {e}"
            log.info("malformed payload on %s: %s", key, why)
            loop.count_malformed(suffix, why)
            if expect is m.MsgType.EMERGENCY_STOP:
                # Whatever arrives on the e-stop key stops: a garbled stop is still a stop
                # (a reason over 512 B, bad UTF-8, a wrong header, from a non-pdlor client).
                loop.submit(suffix, m.EmergencyStop(f"malformed emergency stop payload ({why})",
                                                    stamp_s=time.monotonic()))  # always queued
            return
        now = time.monotonic()
        sink = self._sink
        published = sink.published_at(msg.stamp_s) if sink is not None else None
        if published is not None:  # stamped with the state it answers
            self.state_cmd_latency.add(now - published, 0.0)
        else:
            lat = now - msg.stamp_s  # same-host clients stamp with CLOCK_MONOTONIC
            if 0.0 <= lat < 1.0:
                self.cmd_latency.add(lat, 0.0)
        if not loop.submit(suffix, msg):
            log.warning("command queue full; dropped %s", expect.name)

    def _on_camera_node(self, sample: Any) -> None:
        """Forward a frame from the camera node unchanged (no copy; clients validate it)."""
        sink = self._sink
        if sink is None:
            return
        leaf = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            sink.forward(leaf, sample.payload)
            if leaf == "depth":
                self._frames_published += 1
        except Exception as e:  # noqa: BLE001
            log.debug("camera forward: %s", e)

    def info(self) -> dict[str, Any]:
        c = self.cfg
        loop = self.loop
        hw = self._hw
        out: dict[str, Any] = {
            "robot_id": c.robot_id,
            "robot_model": ROBOT_MODEL,
            "pdlor_version": __version__,
            "schema_version": m.SCHEMA_VERSION,
            "zenoh_version": _dist_version("eclipse-zenoh"),
            "python": sys.version.split()[0],
            "native": _native.status(),
            "pid": os.getpid(),
            "hardware": c.hardware,
            "clock": c.clock,
            "rate_hz": c.rate_hz,
            "camera": {"enabled": c.camera and hw is not None and hw.devices.camera is not None,
                       "rate_hz": c.camera_rate_hz, "lockstep": c.lockstep_camera,
                       "frames_published": self._frames_published,
                       "renderer": ("process" if self._camera_node is not None else
                                    "thread" if self._camera_thread is not None else "in loop")},
            "listen": list(c.listen),
            "connect": list(c.connect),
            "uptime_s": time.time() - self._started_wall,
            "keys": self.keys.table(),
        }
        if hw is not None:
            out["hardware_info"] = hw.info
            if hw.kind in ("real", "hil"):
                from pdlor.hardware import live_counters

                out["hardware_counters"] = live_counters(hw.devices)
            cam = hw.devices.camera
            if cam is not None:
                K = cam.intrinsics
                out["camera"]["intrinsics"] = {"width": K.width, "height": K.height, "fx": K.fx, "fy": K.fy,
                                               "cx": K.cx, "cy": K.cy}
        if loop is not None:
            out["counters"] = loop.counters.as_dict()
            out["controller"] = loop.pipe.mode.value
            out["controlled_frame"] = loop.pipe.cfg.controlled_frame
            sc = loop.pipe.safety.cfg
            out["safety"] = {"latched": loop.pipe.safety.latched, "reason": loop.pipe.safety.reason,
                             "force_limit_n": sc.force_limit_n, "torque_limit_nm": sc.torque_limit_nm,
                             "watchdog_timeout_s": sc.watchdog_timeout_s,
                             "workspace_min_b_m": list(sc.workspace_min_b_m),
                             "workspace_max_b_m": list(sc.workspace_max_b_m)}
            out["sim_time_s"] = hw.clock.now_s() if hw is not None else None
        out["loop"] = self.stats.summary()
        out["missed_ticks"] = self.misses.summary()
        out["lockstep"] = self.lockstep_stats.summary() if self.lockstep else None
        if self.lockstep:
            out["lockstep"]["world"] = self.lease.summary()
        sched = self._loop_sched
        out["loop_thread"] = sched.snapshot() if sched is not None else None
        out["loop_cpu"] = dict(self._loop_cpus) if self._loop_cpus is not None else {"requested": -1}
        wake = self._cpu_wake
        out["cpu_wake_latency"] = (wake.status() if wake is not None else
                                   {"requested_us": c.cpu_wake_latency_us, "held": False, "error": None})
        taken = ("taken from Zenoh's FIFO by the loop: as it arrives while the loop spins "
                 "(spin_s), else when the loop wakes or starts its next tick")
        out["command_latency"] = _latency(self.cmd_latency, f"client stamp (CLOCK_MONOTONIC, same host) -> {taken}")
        out["state_to_command_latency"] = _latency(
            self.state_cmd_latency, f"publication of the arm state whose stamp the command carries -> {taken}")
        return out

    def _on_info(self, query: Any) -> None:
        try:
            body = m.InfoReply(_json_safe(self.info())).encode()
        except Exception as e:  # noqa: BLE001
            body = m.ErrorReply(m.ErrorCode.INTERNAL, f"info: {e}").encode()
        try:
            query.reply(self.keys.info, body)
        except Exception as e:  # noqa: BLE001 - the querier gave up, or the session is closing
            log.debug("info reply: %s", e)

    def _forward_camera_frames(self) -> None:
        """Realtime, in the loop's idle time: forward what the camera node sent (a frame is
        three puts of shared-memory payloads, no copy)."""
        sub = self._camera_sub
        if sub is None:
            return
        for _ in range(16):
            sample = _try_take(sub, "camera subscriber")
            if sample is None:
                return
            self._on_camera_node(sample)

    def _serve_info_queries(self, deadline: float, clock: Callable[[], float]) -> None:
        """Realtime, at the start of the loop's idle time: answer the pending info queries
        that fit before ``deadline`` (the median cost of the last 8 replies +
        ``INFO_MARGIN_S``), and one query per idle time that has waited ``INFO_MAX_WAIT_S`` whatever the time left
        (an overloaded loop still answers, at the price of a late tick). At most
        ``INFO_PENDING_MAX`` queries are taken from Zenoh's FIFO; a client flooding info waits
        on its own link."""
        sub = self._info_sub
        if sub is None:
            return
        pending = self._info_pending
        while len(pending) < INFO_PENDING_MAX:
            q = _try_take(sub, "info queryable")
            if q is None:
                break
            pending.append((clock(), q))
        overdue_served = False
        while pending:
            now = clock()
            seen, q = pending[0]
            if deadline - now < self._info_cost_s + INFO_MARGIN_S:
                if overdue_served or now - seen < INFO_MAX_WAIT_S:
                    return
                overdue_served = True
            pending.popleft()
            self._on_info(q)
            costs = self._info_costs
            costs.append(clock() - now)
            self._info_cost_s = sorted(costs)[len(costs) // 2]  # the median: one stall does not count

    def _on_step(self, query: Any) -> None:
        """Realtime: refused (a lockstep daemon takes step queries from a FIFO)."""
        query.reply(self.keys.step, m.ErrorReply(
            m.ErrorCode.WRONG_CLOCK_MODE, "the daemon runs in realtime; start it with --clock lockstep").encode())

    def _on_reset(self, query: Any) -> None:
        """Realtime: reset the world between two ticks (lockstep: from a FIFO, in order with
        the steps, on the main thread)."""
        try:
            with self._world_lock:
                reply = self._serve_reset(query)
        except Exception as e:  # noqa: BLE001
            reply = m.ErrorReply(m.ErrorCode.INTERNAL, f"{type(e).__name__}: {e}").encode()
        query.reply(self.keys.reset, reply)

    def _on_client_token(self, sample: Any) -> None:
        """A client's liveliness token came or went (Zenoh's thread; a set update)."""
        import zenoh

        cid = self.keys.client_id_of(str(sample.key_expr))
        if cid is None:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            self.lease.client_left(cid)
        else:
            self.lease.client_appeared(cid)

    def _admit(self, client_id: int, what: str) -> bytes | None:
        """Lockstep: None when this client may step or reset the world (it holds it now), else
        the encoded refusal (logged)."""
        why = self.lease.admit(client_id, what)
        if why is None:
            return None
        pair = (client_id, self.lease.holder)
        if pair not in self._held_warned:  # once per client and holder: a client retrying in a
            self._held_warned.add(pair)  # loop must not flood the log (info counts them all)
            log.warning("%s", why)
        return m.ErrorReply(m.ErrorCode.HELD, why).encode()

    def _decode_query(self, query: Any, name: str, msg_type: m.MsgType) -> m.Message | bytes:
        """The query's request message, or (malformed: counted) the encoded error reply."""
        assert self.loop is not None
        payload = query.payload
        try:
            return m.decode(payload.to_bytes() if payload is not None else b"", msg_type)
        except ProtocolError as e:
            self.loop.count_malformed(name, str(e))
            return m.ErrorReply(m.ErrorCode.MALFORMED, str(e)).encode()

    def _serve_reset(self, query: Any) -> bytes:
        loop = self.loop
        hw = self._hw
        assert loop is not None and hw is not None
        req = self._decode_query(query, "reset", m.MsgType.RESET_REQUEST)
        if isinstance(req, bytes):
            return req
        assert isinstance(req, m.ResetRequest)
        if self.lockstep and (refused := self._admit(req.client_id, "reset")) is not None:
            return refused
        if hw.world is None:
            return m.ErrorReply(m.ErrorCode.REJECTED, "reset needs simulated hardware").encode()
        q: np.ndarray | None = None
        if req.mode == 1:
            q = np.asarray(req.q_rad)
        elif req.mode == 2:
            from pdlor.geometry import Pose

            home = np.asarray(hw.world.config.q_home_rad, dtype=np.float64)
            try:
                target = Pose(req.pose_b[:3], req.pose_b[3:]).matrix()
            except PdlorError as e:
                return m.ErrorReply(m.ErrorCode.REJECTED, f"reset: {e}").encode()
            res = hw.kinematics.ik(target, home, "tool0")
            if not res.success:
                return m.ErrorReply(m.ErrorCode.REJECTED, f"reset: pose unreachable ({res.message})").encode()
            q = res.q_rad
        try:
            loop.reset_world(q)
        except PdlorError as e:
            return m.ErrorReply(m.ErrorCode.REJECTED, f"reset: {e}").encode()
        self._next_render_sim_t = hw.clock.now_s()
        return loop.step_reply().encode()

    # ------------------------------------------------------------------ running
    def run(self) -> int:
        if self.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()
        return 0

    def _hold_cpu_wake_latency(self) -> CpuWakeLatency | None:
        """The PM QoS request of ``cpu_wake_latency_us`` while the loop runs (None at -1)."""
        if self.cfg.cpu_wake_latency_us < 0:
            return None
        wake = self._cpu_wake = CpuWakeLatency(self.cfg.cpu_wake_latency_us)
        if not wake.held:
            log.warning("CPU wake latency %d us not requested (idle CPUs may halt and wake late): %s",
                        wake.requested_us, wake.error)
        return wake

    def _run_realtime(self) -> None:
        loop = self.loop
        assert loop is not None
        hw = self._hw
        assert hw is not None
        if self.cfg.camera and hw.devices.camera is not None:
            if hw.kind == "sim":
                self._start_camera_node()
            else:
                self._camera_thread = threading.Thread(target=self._camera_worker, name="pdlor-camera",
                                                       daemon=True)
                self._camera_thread.start()
        period = 1.0 / self.cfg.rate_hz
        clock = time.perf_counter
        # Everything allocated so far (models, worlds, sessions) lives for the whole run: move it
        # out of the collector's reach, so a full collection never scans it inside a tick.
        gc.collect()
        gc.freeze()
        loop_tid = self._pin_loop_thread()
        next_sweep = clock() + 0.2
        if self.cfg.rt_priority > 0:
            try:  # Linux: the native id names this thread only (Zenoh's threads keep their policy)
                os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO,
                                      os.sched_param(self.cfg.rt_priority))
            except (OSError, AttributeError) as e:
                log.warning("cannot run the loop under SCHED_FIFO %d: %s", self.cfg.rt_priority, e)
        wake = self._hold_cpu_wake_latency()
        # The kernel's account of this thread (on CPU, waiting on the run queue), read at each
        # tick's start: a missed tick says whether this kernel's scheduler took the CPU away.
        sched = self._loop_sched = ThreadSchedClock()
        deadline = clock()
        last_start = deadline
        last_sched = sched.read()
        misses = self.misses
        while not self._stop.is_set():
            start = clock()
            at_start = sched.read()
            with self._world_lock:
                loop.tick()
            end = clock()
            self.stats.add(start - last_start, end - start)
            misses.tick(loop.tick_sections_s)
            due = deadline
            deadline += period
            if end > deadline:
                loop.counters.missed_deadlines += 1
                on_cpu, waited = sched.read()
                misses.missed(loop.counters.ticks, max(0.0, start - due), end - start, loop.tick_sections_s,
                              run_queue_s=waited - last_sched[1], on_cpu_s=on_cpu - last_sched[0],
                              window_s=end - last_start)
                if end > deadline + period:
                    deadline = end  # re-anchor: no burst of catch-up ticks
            last_start, last_sched = start, at_start
            if loop_tid is not None and end > next_sweep:
                self._keep_off_loop_cpu(loop_tid)
                next_sweep = clock() + 1.0
            # (after a re-anchor the deadline is now: no sleep, no spin, but frames still go
            # out and an overdue info query is answered, however overloaded the loop is)
            self._wait_until(deadline, clock)
        self._loop_sched = None  # the thread's totals stop with the loop
        sched.close()
        if wake is not None:
            wake.close()
        if self._camera_thread is not None:
            self._camera_thread.join(timeout=2.0)
        self._stop_camera_node()

    def _start_camera_node(self) -> None:
        """Realtime simulation: render in a separate process (see :mod:`pdlor.camera_node`);
        the CPU renderer would stall this loop for tens of milliseconds per frame."""
        import subprocess

        eps = list(self.cfg.listen) or list(self.cfg.connect)
        cmd = [sys.executable, "-m", "pdlor.camera_node", "--robot-id", self.cfg.robot_id,
               "--rate-hz", str(self.cfg.camera_rate_hz), "--intrinsics-period-s", str(self.cfg.intrinsics_period_s)]
        for ep in eps:
            cmd += ["--connect", ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1")]
        if self._config_path is not None:
            cmd += ["--config", str(self._config_path)]
        try:
            self._camera_node = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
            log.info("camera node started (pid %d)", self._camera_node.pid)
        except OSError as e:
            log.warning("camera node not started: %s", e)

    def _stop_camera_node(self) -> None:
        node = getattr(self, "_camera_node", None)
        if node is None:
            return
        import subprocess

        if node.poll() is None:
            node.terminate()
            try:
                node.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()
        self._camera_node = None

    def _camera_worker(self) -> None:
        assert self._hw is not None and self._sink is not None
        cam = self._hw.devices.camera
        period = 1.0 / self.cfg.camera_rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                self._render_and_publish(cam)
            except Exception as e:  # noqa: BLE001 - a camera fault does not stop the arm loop
                log.warning("camera: %s", e)
                self._stop.wait(0.5)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = time.monotonic()

    def _render_and_publish(self, cam: Any) -> None:
        frame = cam.read()
        now = time.monotonic()
        with_intr = now - self._last_intr_t >= self.cfg.intrinsics_period_s
        if with_intr:
            self._last_intr_t = now
        self._sink.frame(frame, with_intr)  # type: ignore[union-attr]
        self._frames_published += 1

    def _next_request(self) -> tuple[Any, float, bool]:
        """Lockstep: wait for the next step or reset query; returns it (None once stopping),
        how long it waited and whether it came while busy-waiting. Busy-waits
        ``lockstep_spin_s`` after the previous reply (sched_yield between polls), then polls
        with sleeps of 5 % of the idle time so far, 0.2 ms to 5 ms: a request after a long
        pause waits at most ~5 ms, an idle daemon wakes at most ~200 times a second."""
        clock = time.monotonic
        start = clock()
        spin_until = start + self.cfg.lockstep_spin_s
        subs = self._step_subs
        while not self._stop.is_set():
            for sub in subs:
                q = _try_take(sub, "step queryable")
                if q is not None:
                    now = clock()
                    return q, now - start, now <= spin_until
            now = clock()
            if now < spin_until:
                _yield_cpu()
            else:
                time.sleep(min(IDLE_POLL_MAX_S, max(IDLE_POLL_MIN_S, 0.05 * (now - start))))
        return None, clock() - start, False

    def _run_lockstep(self) -> None:
        gc.collect()
        gc.freeze()  # as in realtime: long-lived objects out of the collector's scans
        loop_tid = self._pin_loop_thread()
        wake = self._hold_cpu_wake_latency()
        clock = time.monotonic
        next_sweep = clock() + 0.2
        stats = self.lockstep_stats
        try:
            while True:
                query, waited, spinning = self._next_request()
                if query is None:
                    break
                taken = clock()
                self._served_ticks = (0, 0.0)
                is_reset = False
                try:
                    is_reset = str(query.key_expr) == self.keys.reset
                    reply = self._serve_reset(query) if is_reset else self._serve_step(query)
                except Exception as e:  # noqa: BLE001
                    log.exception("step")
                    reply = m.ErrorReply(m.ErrorCode.INTERNAL, f"{type(e).__name__}: {e}").encode()
                built = clock()
                n_ticks, ticks_s = self._served_ticks
                stats.served(is_reset, n_ticks, waited, spinning, ticks_s, built - taken)
                try:
                    query.reply(str(query.key_expr), reply)
                except Exception as e:  # noqa: BLE001 - the asking client may be gone
                    log.info("step reply: %s", e)
                del query  # the last reference: Zenoh sends the query's final now
                stats.replied(clock() - built)
                if loop_tid is not None and built > next_sweep:
                    self._keep_off_loop_cpu(loop_tid)  # after the reply: not on the client's clock
                    next_sweep = clock() + 1.0
        finally:
            if wake is not None:
                wake.close()
        # Answer whatever is still queued so no client waits for a timeout.
        for sub in self._step_subs:
            while (q := _try_take(sub, "step queryable")) is not None:
                q.reply(str(q.key_expr), m.ErrorReply(m.ErrorCode.INTERNAL, "daemon shutting down").encode())
                del q

    def _serve_step(self, query: Any) -> bytes:
        loop = self.loop
        hw = self._hw
        assert loop is not None and hw is not None
        req = self._decode_query(query, "step", m.MsgType.STEP_REQUEST)
        if isinstance(req, bytes):
            return req
        assert isinstance(req, m.StepRequest)
        if (refused := self._admit(req.client_id, "step")) is not None:
            return refused
        if req.command is not None:
            key = self.keys.command_key(req.command.TYPE)[len(self.keys.prefix) + 1:]
            ok, reason = loop.apply(key, req.command, hw.clock.now_s())
            if not ok:
                return m.ErrorReply(m.ErrorCode.REJECTED, f"{req.command.TYPE.name.lower()}: {reason}").encode()
        cam = hw.devices.camera if self.cfg.camera else None
        cadence = cam is not None and self.cfg.lockstep_camera == "cadence"
        every = self.cfg.lockstep_publish == "tick"
        last = req.n_ticks - 1
        stopping = self._stop.is_set
        clock = time.monotonic
        with self._world_lock:
            t0 = clock()
            # The client's wait, counted from here (the time the request queued is not known):
            # past it nobody reads the reply, and the steps queued behind wait for nothing.
            deadline = t0 + req.timeout_s if req.timeout_s > 0.0 else math.inf
            for i in range(req.n_ticks):
                if stopping():  # SIGTERM / Ctrl-C in a long step (1e6 ticks: minutes)
                    self._served_ticks = (i, clock() - t0)
                    log.info("step of %d ticks cut short after %d: shutting down", req.n_ticks, i)
                    return m.ErrorReply(m.ErrorCode.INTERNAL,
                                        f"daemon shutting down: stepped {i} of {req.n_ticks} ticks").encode()
                if clock() > deadline:
                    self._served_ticks = (i, clock() - t0)
                    self.lockstep_stats.cut_short += 1
                    log.warning("step of %d ticks cut short after %d: its client's timeout of %g s passed",
                                req.n_ticks, i, req.timeout_s)
                    return m.ErrorReply(m.ErrorCode.TIMEOUT,
                                        f"the request's timeout of {req.timeout_s:g} s passed: stepped {i} of "
                                        f"{req.n_ticks} ticks (the world stays where they left it)").encode()
                loop.tick(feed_watchdog=True, publish=every or i == last)
                if cadence and hw.clock.now_s() >= self._next_render_sim_t:
                    # The next frame one period after this one was due, not after now (frames
                    # came every 34 ms, 29.4 Hz, at 30 Hz on 2 ms ticks); a period after now
                    # only if that is already past (no burst of frames catching up).
                    period = 1.0 / self.cfg.camera_rate_hz
                    nxt = self._next_render_sim_t + period
                    self._next_render_sim_t = nxt if nxt > hw.clock.now_s() else hw.clock.now_s() + period
                    self._render_and_publish(cam)
            self._served_ticks = (req.n_ticks, time.monotonic() - t0)
            if cam is not None and self.cfg.lockstep_camera == "request" and req.flags & m.FLAG_RENDER:
                self._render_and_publish(cam)
        return loop.step_reply().encode()


def _try_take(fifo: Any, what: str) -> Any:
    """The next sample (or query) waiting in a Zenoh FIFO handler; None when it is empty, or
    undeclared (at shutdown, or a closed session: logged)."""
    try:
        return fifo.try_recv()
    except Exception as e:  # noqa: BLE001
        log.debug("%s: %s", what, e)
        return None


def _latency(stats: LoopStats, note: str) -> dict[str, Any]:
    """A latency statistic for the info reply (LoopStats' periods as latencies)."""
    s = stats.summary()
    if s["samples"] == 0:
        return {"samples": 0, "note": note}
    return {"samples": s["samples"], "p50_us": s["period_p50_us"], "p99_us": s["period_p99_us"],
            "max_us": s["period_max_us"], "note": note}


@functools.cache
def _dist_version(name: str) -> str:
    """An installed distribution's version (cached: the lookup parses its metadata, ~0.8 ms)."""
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001
        return "unknown"


def _json_safe(o: Any) -> Any:
    """``o`` with only JSON types: numpy scalars to Python numbers, NaN/inf to None, tuples to
    lists, anything else to its str (the plain types first: this runs on every info reply)."""
    t = type(o)
    if t is str or t is int or t is bool or o is None:
        return o
    if t is float:
        return o if math.isfinite(o) else None
    if t is dict:
        return {str(k): _json_safe(v) for k, v in o.items()}
    if t is list or t is tuple:
        return [_json_safe(v) for v in o]
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer, int)):
        return int(o)
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, str):
        return str(o)
    return str(o)


# ============================================================================ CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pdlor daemon", description="Run the robot daemon (a Zenoh peer "
                                "owning the control loop of one arm).")
    p.add_argument("--robot-id", help=f"robot name in the key space pdlor/<id>/... (default {m.DEFAULT_ROBOT_ID})")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on, repeatable (default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to, repeatable")
    p.add_argument("--config", metavar="FILE", help="TOML file with [daemon], [pipeline], [sim] tables")
    p.add_argument("--rate-hz", type=float, help="control rate (default 500)")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="realtime: SCHED_FIFO priority 1-99 for the control loop thread (default 0: off)")
    p.add_argument("--loop-cpu", type=int, metavar="N",
                   help="run the control loop on CPU N alone, the daemon's other threads on the others "
                        "(default -1: no pinning)")
    p.add_argument("--cpu-wake-latency-us", type=int, metavar="US",
                   help="hold every CPU's wake-up latency at US microseconds while running "
                        "(PM QoS; 0 = idle CPUs poll; -1 = leave alone; default 0)")
    p.add_argument("--clock", choices=["realtime", "lockstep"], help="clock mode (default realtime)")
    p.add_argument("--hardware", choices=["sim", "fake", "real", "hil"], help="devices (default sim)")
    p.add_argument("--no-camera", action="store_true", help="do not render/publish camera frames")
    p.add_argument("--lockstep-camera", choices=["request", "cadence", "off"],
                   help="lockstep rendering (default request)")
    p.add_argument("--lockstep-spin-s", type=float, metavar="S",
                   help="lockstep: busy-wait this long after each reply for the next step request (default 0.002; "
                        "0: poll with sleeps only)")
    g = p.add_argument_group("real and hil hardware (override the [hardware] tables)")
    g.add_argument("--ur-host", help="UR controller address (ur_rtde: fixed ports 30004/29999/30003)")
    g.add_argument("--can-interface", help="python-can interface of the F/T board (real; default socketcan)")
    g.add_argument("--can-channel", help="CAN channel of the F/T board (default can0)")
    g.add_argument("--can-bitrate", type=int, help="CAN bit rate handed to the interface (bit/s)")
    g.add_argument("--can-connect", action="append", metavar="ENDPOINT",
                   help="bus option connect=[...] (real with interface pdlor_zenoh), repeatable")
    g.add_argument("--camera-serial", help="RealSense serial number (real; default: the first found)")
    g.add_argument("--hil-endpoint", metavar="ENDPOINT", help="Zenoh endpoint of `pdlor sim robot` "
                   "(hil; default tcp/127.0.0.1:7460)")
    g.add_argument("--hil-sim-id", help=f"key space name of the simulator (hil; default {m.DEFAULT_SIM_ROBOT_ID})")
    g.add_argument("--hil-spawn", action="store_true", help="hil: start `pdlor sim robot` as a child process")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return p


def _hardware_from_args(args: argparse.Namespace, base: Any) -> Any:
    """The [hardware] config with the command-line overrides applied (imports the drivers
    only when needed)."""
    names = ("ur_host", "can_interface", "can_channel", "can_bitrate", "can_connect", "camera_serial",
             "hil_endpoint", "hil_sim_id")
    if base is None and not args.hil_spawn and all(getattr(args, n, None) is None for n in names):
        return None
    from pdlor.hardware import HardwareConfig

    h = base or HardwareConfig()
    try:
        arm, ft, cam, hil = h.arm, h.ft, h.camera, h.hil
        if args.ur_host is not None:
            arm = dataclasses.replace(arm, host=args.ur_host)
        fto: dict[str, Any] = {}
        if args.can_interface is not None:
            fto["interface"] = args.can_interface
        if args.can_channel is not None:
            fto["channel"] = args.can_channel
        if args.can_bitrate is not None:
            fto["bitrate"] = args.can_bitrate
        if args.can_connect:
            fto["bus_options"] = {**ft.bus_options, "connect": list(args.can_connect)}
        ft = dataclasses.replace(ft, **fto)
        if args.camera_serial is not None:
            cam = dataclasses.replace(cam, serial=args.camera_serial)
        hilo: dict[str, Any] = {}
        if args.hil_endpoint is not None:
            hilo["endpoint"] = args.hil_endpoint
        if args.hil_sim_id is not None:
            hilo["sim_id"] = args.hil_sim_id
        if args.hil_spawn:
            hilo["spawn"] = True
        hil = dataclasses.replace(hil, **hilo)
        return dataclasses.replace(h, arm=arm, ft=ft, camera=cam, hil=hil)
    except ValueError as e:  # ConfigError from a __post_init__
        raise ConfigError(str(e)) from None


def config_from_args(args: argparse.Namespace) -> DaemonFile:
    f = load_config(args.config)
    over: dict[str, Any] = {}
    if args.robot_id is not None:
        over["robot_id"] = args.robot_id
    if args.listen:
        over["listen"] = tuple(args.listen)
    if args.connect:
        over["connect"] = tuple(args.connect)
        if not args.listen:
            over.setdefault("listen", f.daemon.listen if args.config else ())
    if args.rate_hz is not None:
        over["rate_hz"] = args.rate_hz
    if args.rt_priority is not None:
        over["rt_priority"] = args.rt_priority
    if args.loop_cpu is not None:
        over["loop_cpu"] = args.loop_cpu
    if args.cpu_wake_latency_us is not None:
        over["cpu_wake_latency_us"] = args.cpu_wake_latency_us
    if args.lockstep_spin_s is not None:
        over["lockstep_spin_s"] = args.lockstep_spin_s
    if args.clock is not None:
        over["clock"] = args.clock
    if args.hardware is not None:
        over["hardware"] = args.hardware
    if args.no_camera:
        over["camera"] = False
    if args.lockstep_camera is not None:
        over["lockstep_camera"] = args.lockstep_camera
    try:
        d = dataclasses.replace(f.daemon, **over)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return DaemonFile(d, f.pipeline, f.sim, _hardware_from_args(args, f.hardware))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        fc = config_from_args(args)
    except ConfigError as e:
        print(f"pdlor daemon: config error: {e}", file=sys.stderr)
        return 2
    d = Daemon(fc.daemon, fc.pipeline, fc.sim, args.config, fc.hardware)
    signal.signal(signal.SIGTERM, d.request_stop)
    signal.signal(signal.SIGINT, d.request_stop)
    try:
        d.open()
    except (DeviceNotAvailableError, ConfigError) as e:
        print(f"pdlor daemon: {e}", file=sys.stderr)
        return 2
    except PdlorError as e:
        print(f"pdlor daemon: cannot start: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - e.g. the listen port is taken
        print(f"pdlor daemon: cannot start: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    c = fc.daemon
    print(f"pdlor daemon: robot {c.robot_id!r} ready on {', '.join(c.listen) or '-'}"
          f"{' -> ' + ', '.join(c.connect) if c.connect else ''} ({c.hardware}, {c.clock}, {c.rate_hz:g} Hz)",
          flush=True)
    try:
        rc = d.run()
    finally:
        d.close()  # drops the loop: its pipeline (ruckig) must go before interpreter teardown
    gc.collect()
    log.info("stopped cleanly")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
