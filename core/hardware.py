"""The daemon's real-driver hardware: ``--hardware real`` and ``--hardware hil``.

Both build the same device set from the vendor-protocol drivers::

    DeviceSet(arm=Ur10RtdeArm(host),                       # ur_rtde: RTDE 30004, script 30003, dashboard 29999
              ft=AtiCanForceTorque(bus=can.Bus(...)),       # ATI NETCANOEM over python-can
              camera=RealSenseD435i(serial | source=...))   # pyrealsense2, rs.align

* ``real``: the UR controller at ``[hardware.arm] host``, the F/T board on the python-can bus
  of ``[hardware.ft]`` (``interface``/``channel``/``bitrate``/``bus_options``; SocketCAN
  ``can0`` by default), the RealSense with ``[hardware.camera] serial`` (None: the first one).
* ``hil``: the same drivers against ``pdlor sim robot`` (:mod:`pdlor.sim_hardware.robot_sim`),
  one simulated cell in another process over one physics world: ur_rtde talks RTDE to its
  simulated controller at ``[hardware.arm] host`` (a loopback address), the F/T driver polls
  its simulated board on the ``pdlor_zenoh`` CAN channel ``[hardware.ft] channel`` through
  ``[hardware.hil] endpoint``, and its rendered frames arrive over Zenoh and are pushed into a
  librealsense ``software_device`` in this process, which the RealSense driver reads through
  its ``source=`` seam. With ``[hardware.hil] spawn`` the daemon starts the simulator itself
  (and stops it on exit). The simulator must be a separate process: ur_rtde's constructors
  hold the GIL while they wait for the controller.

Nothing connects here: the devices connect in the control loop's ``start()``
(``configure``/``activate``), which raises :class:`~pdlor.errors.NotConnectedError` at once if
a controller, bus or camera is not there (ur_rtde: "connection refused" in milliseconds on a
host with nothing listening).

Loop timing: the loop reads the arm (ur_rtde's receive thread has the latest 500 Hz package,
no wait), takes the newest F/T sample from a poller thread (:class:`PolledForceTorque`, one
Read SG transaction every 1/``ft_poll_rate_hz``; no wait on the bus; a sample older than
``ft_max_stale_s`` is a device fault) and sends one servoJ per tick (no wait). The camera is
read in the daemon's camera thread at ``camera_rate_hz``, never on the loop thread.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pdlor import messages as m
from pdlor.clock import WallClock
from pdlor.drivers.ati_can import AtiCanConfig, AtiCanForceTorque
from pdlor.drivers.base import DeviceSet, ForceTorqueSensor, Wrench
from pdlor.drivers.realsense import RealSenseConfig, RealSenseD435i
from pdlor.drivers.ur10_rtde import Ur10RtdeArm, Ur10RtdeConfig
from pdlor.errors import ConfigError, DeviceTimeoutError, NotConnectedError
from pdlor.robot_loop import Hardware
from pdlor.sim_hardware.robot_sim import DEFAULT_SIM_ENDPOINT

log = logging.getLogger("pdlor.daemon")


@dataclass(frozen=True)
class HilConfig:
    """``[hardware.hil]``: where the simulated cell (``pdlor sim robot``) is."""

    endpoint: str = DEFAULT_SIM_ENDPOINT
    """Zenoh endpoint of ``pdlor sim robot`` (CAN frames and camera frames go through it)."""
    sim_id: str = m.DEFAULT_SIM_ROBOT_ID
    """Key space name of the simulator (``pdlor/<sim_id>/camera/*``)."""
    spawn: bool = False
    """Start ``pdlor sim robot`` as a child process (given this daemon's config file, whose
    ``[sim]`` table configures the world) and stop it on exit."""
    spawn_ready_timeout_s: float = 60.0
    """How long to wait for the spawned simulator's ready line (s)."""
    connect_timeout_s: float = 10.0
    """How long to wait for the simulator's CAN peer and first camera intrinsics (s)."""

    def __post_init__(self) -> None:
        m.check_robot_id(self.sim_id, "hil sim_id")
        for name in ("spawn_ready_timeout_s", "connect_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v <= 3600.0):
                raise ConfigError(f"hil {name} must be in (0, 3600] s, got {v!r}")


@dataclass(frozen=True)
class HardwareConfig:
    """``[hardware]`` table of the daemon config (used by ``--hardware real`` and ``hil``)."""

    arm: Ur10RtdeConfig = field(default_factory=Ur10RtdeConfig)
    """``[hardware.arm]``: the UR10 over RTDE (``host``, servoJ settings, TCP offset...)."""
    ft: AtiCanConfig = field(default_factory=AtiCanConfig)
    """``[hardware.ft]``: the ATI board on CAN (``interface``, ``channel``, ``bitrate``,
    ``bus_options``...). In ``hil`` the bus is always ``pdlor_zenoh`` on ``channel``."""
    camera: RealSenseConfig = field(default_factory=RealSenseConfig)
    """``[hardware.camera]``: the RealSense (``serial``, size, fps, ``frame_timeout_s``)."""
    hil: HilConfig = field(default_factory=HilConfig)
    """``[hardware.hil]``: the simulated cell for ``--hardware hil``."""
    ft_poll_rate_hz: float = 500.0
    """The F/T is polled in its own thread at this rate (Hz; 1 kHz needs >= 500 kbit/s on a
    real bus); the loop takes the newest sample. 0: poll once per tick on the loop thread."""
    ft_max_stale_s: float = 0.05
    """The loop's F/T sample may be this old at most (s); older is a device fault."""

    def __post_init__(self) -> None:
        if not 0.0 < self.ft_max_stale_s <= 0.5:
            raise ConfigError(f"ft_max_stale_s must be in (0, 0.5] s, got {self.ft_max_stale_s}")
        if not 0.0 <= self.ft_poll_rate_hz <= 2000.0:
            raise ConfigError(f"ft_poll_rate_hz must be in [0, 2000], got {self.ft_poll_rate_hz}")


class PolledForceTorque(ForceTorqueSensor):
    """A polled F/T driver as the control loop sees it: a thread polls the wrapped driver at
    ``rate_hz`` while ACTIVE, and :meth:`read` returns the newest sample without waiting on the
    bus. A sample older than ``max_stale_s`` raises :class:`~pdlor.errors.DeviceTimeoutError`
    (the loop then latches a device fault); a sensor fault (status bits, saturated gauges) or a
    lost link seen by the poller is raised by the next :meth:`read` unless a good sample came
    after it. Single timed-out polls are only counted (:attr:`timeouts`). Lifecycle calls go
    to the wrapped driver; while INACTIVE, :meth:`read` polls synchronously."""

    def __init__(self, inner: ForceTorqueSensor, rate_hz: float = 500.0, max_stale_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic, startup_timeout_s: float = 1.0) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.startup_timeout_s = float(startup_timeout_s)
        """activate(): keep polling this long for the first sample (s)."""
        self.period_s = 1.0 / float(rate_hz)
        self.max_stale_s = float(max_stale_s)
        self._clock = clock
        self._latest: tuple[Wrench, float] | None = None
        self._error: tuple[Exception, float] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.polls = 0
        """Successful polls."""
        self.timeouts = 0
        """Polls that timed out (the loop keeps the previous sample while it is fresh enough)."""

    def _on_configure(self) -> None:
        self.inner.configure()

    def _on_activate(self) -> None:
        self.inner.activate()
        # Seed the first sample (read() then has one at once); a single late answer at start-up
        # is retried for up to startup_timeout_s like the poller would. A failure leaves both
        # inactive, so activate() may be tried again (the inner driver stayed active).
        deadline = self._clock() + self.startup_timeout_s
        try:
            while True:
                try:
                    self._latest = (self.inner.read(), self._clock())
                    break
                except DeviceTimeoutError:
                    self.timeouts += 1
                    if self._clock() > deadline:
                        raise
        except BaseException:
            try:
                self.inner.deactivate()
            except Exception as e:  # noqa: BLE001 - the first error is the one to report
                log.debug("%s: deactivate after a failed activate: %s", self.name, e)
            raise
        self._error = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._poll, name=f"{self.name}-poll", daemon=True)
        self._thread.start()

    def _stop_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def _on_deactivate(self) -> None:
        self._stop_thread()
        self.inner.deactivate()

    def _on_shutdown(self) -> None:
        self._stop_thread()
        self.inner.shutdown()

    def _poll(self) -> None:
        nxt = self._clock()
        while not self._stop.is_set():
            try:
                w = self.inner.read()
                self._latest = (w, self._clock())
                self.polls += 1
            except DeviceTimeoutError:
                self.timeouts += 1
            except Exception as e:  # noqa: BLE001 - handed to the loop on its next read
                self._error = (e, self._clock())
                self._stop.wait(0.01)
            nxt += self.period_s
            delay = nxt - self._clock()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = self._clock()

    def read(self) -> Wrench:
        self._require_readable()
        if self._thread is None:
            return self.inner.read()
        latest, err = self._latest, self._error
        now = self._clock()
        if err is not None and (latest is None or err[1] >= latest[1]):
            raise err[0]
        if latest is None or now - latest[1] > self.max_stale_s:
            age = "never" if latest is None else f"{(now - latest[1]) * 1e3:.0f} ms ago"
            raise DeviceTimeoutError(f"{self.name}: no F/T sample within {self.max_stale_s * 1e3:.0f} ms "
                                     f"(last {age}; {self.timeouts} timed-out polls)")
        return latest[0]

    def zero(self) -> None:
        self.inner.zero()


def live_counters(devs: DeviceSet) -> dict[str, Any]:
    """Driver counters for the daemon's info reply (F/T polls and timeouts, the UR watchdog's
    kicks, camera drops)."""
    out: dict[str, Any] = {}
    ft = devs.ft
    if isinstance(ft, PolledForceTorque):
        out["ft_polls"] = ft.polls
        out["ft_poll_timeouts"] = ft.timeouts
        ft = ft.inner
    for name in ("frames_unknown_id", "frames_wrong_length", "frames_unexpected", "frames_other", "late_answers",
                 "status_warnings", "slot_reselections"):
        if hasattr(ft, name):
            out[f"ft_{name}"] = getattr(ft, name)
    arm = getattr(devs, "arm", None)
    if hasattr(arm, "watchdog_kicks"):
        out["arm_watchdog_kicks"] = arm.watchdog_kicks  # the UR's RTDE watchdog is being fed
    cam = devs.camera
    for name in ("frames_dropped", "framesets_incomplete"):
        if cam is not None and hasattr(cam, name):
            out[f"camera_{name}"] = getattr(cam, name)
    return out


# ============================================================================ simulator child


class SpawnedSim:
    """``pdlor sim robot`` as a child process of the daemon."""

    def __init__(self, cmd: list[str], ready_timeout_s: float) -> None:
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        self.ready_line = ""
        ready = threading.Event()

        def pump() -> None:  # read the ready line, then keep the pipe drained
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                if not ready.is_set() and "ready" in line:
                    self.ready_line = line.strip()
                    ready.set()
            ready.set()

        threading.Thread(target=pump, name="pdlor-sim-robot-out", daemon=True).start()
        if not ready.wait(ready_timeout_s) or not self.ready_line:
            rc = self.proc.poll()
            self.stop()
            raise NotConnectedError(f"hil: `{' '.join(cmd[1:])}` did not become ready within "
                                    f"{ready_timeout_s:g} s" + (f" (exit code {rc})" if rc is not None else ""))
        log.info("robot simulator started (pid %d): %s", self.proc.pid, self.ready_line)

    def stop(self, timeout_s: float = 10.0) -> None:
        p = self.proc
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("robot simulator did not exit in %g s; killing it", timeout_s)
                p.kill()
                p.wait()


def robot_sim_command(cfg: HardwareConfig, config_path: str | Path | None, camera: bool,
                      camera_rate_hz: float) -> list[str]:
    """The ``pdlor sim robot`` command line matching this hardware config."""
    h = cfg.hil
    cmd = [sys.executable, "-m", "pdlor.cli", "sim", "robot", "--host", cfg.arm.host, "--listen", h.endpoint,
           "--sim-id", h.sim_id, "--can-channel", cfg.ft.channel, "--camera-rate-hz", f"{camera_rate_hz:g}"]
    if config_path is not None:
        cmd += ["--config", str(config_path)]
    if not camera:
        cmd.append("--no-camera")
    return cmd


# ============================================================================ builder


def build_device_hardware(kind: str, cfg: HardwareConfig | None = None, *, camera: bool = True,
                          camera_rate_hz: float = 30.0, config_path: str | Path | None = None) -> Hardware:
    """Devices for ``kind`` = ``real`` | ``hil`` (see the module docstring). Nothing connects
    yet, except in ``hil``: the simulator (spawned if asked), the CAN peer and the first camera
    intrinsics are waited for here (bounded by the ``[hardware.hil]`` timeouts)."""
    cfg = cfg or HardwareConfig()
    if kind not in ("real", "hil"):
        raise ConfigError(f"build_device_hardware: kind must be real or hil, got {kind!r}")
    from pdlor.kinematics import UR10Kinematics

    closers: list[Callable[[], None]] = []
    info: dict[str, Any] = {"ur_host": cfg.arm.host, "rtde_frequency_hz": cfg.arm.frequency_hz,
                            "ft_poll_rate_hz": cfg.ft_poll_rate_hz, "ft_max_stale_s": cfg.ft_max_stale_s}

    def close() -> None:
        for fn in reversed(closers):
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - closing regardless
                log.warning("closing hardware: %s", e)
        closers.clear()

    try:
        if kind == "real":
            ft_drv = AtiCanForceTorque(cfg.ft)  # opens its bus on configure
            cam = RealSenseD435i(cfg.camera) if camera else None
            info["ft"] = {"interface": cfg.ft.interface, "channel": cfg.ft.channel, "bitrate": cfg.ft.bitrate}
            info["camera"] = {"serial": cfg.camera.serial or "first found"} if camera else None
        else:
            ft_drv, cam = _hil_devices(cfg, camera, camera_rate_hz, config_path, closers, info)
        arm = Ur10RtdeArm(cfg.arm)
        ft: ForceTorqueSensor = (PolledForceTorque(ft_drv, cfg.ft_poll_rate_hz, cfg.ft_max_stale_s)
                                 if cfg.ft_poll_rate_hz > 0 else ft_drv)
    except BaseException:
        close()
        raise
    devs = DeviceSet(arm, ft, cam)

    def close_all() -> None:
        for d in devs.all():  # the loop shut them down already; idempotent
            try:
                d.shutdown()
            except Exception as e:  # noqa: BLE001
                log.warning("shutting down %s: %s", d.name, e)
        close()

    kin = UR10Kinematics()
    return Hardware(kind, devs, kin, WallClock(), None, close_all, info)


def _hil_devices(cfg: HardwareConfig, camera: bool, camera_rate_hz: float, config_path: str | Path | None,
                 closers: list[Callable[[], None]], info: dict[str, Any]) -> tuple[AtiCanForceTorque, Any]:
    import can

    from pdlor.transport import open_session

    h = cfg.hil
    if cfg.ft.interface != "pdlor_zenoh":
        log.info("hil: the F/T bus is pdlor_zenoh (CAN over Zenoh to the simulator), not %r", cfg.ft.interface)
    info["hil"] = {"endpoint": h.endpoint, "sim_id": h.sim_id, "spawned": h.spawn}
    if h.spawn:
        sim = SpawnedSim(robot_sim_command(cfg, config_path, camera, camera_rate_hz), h.spawn_ready_timeout_s)
        closers.append(sim.stop)
        info["hil"]["sim_pid"] = sim.proc.pid
    try:
        # of [hardware.ft] bus_options only busy_poll_s applies (the endpoint is the simulator's)
        bus = can.Bus(interface="pdlor_zenoh", channel=cfg.ft.channel, connect=[h.endpoint],
                      wait_for_peer_s=h.connect_timeout_s, ignore_config=True,
                      busy_poll_s=float(dict(cfg.ft.bus_options or {}).get("busy_poll_s", 0.0)))
    except can.CanError as e:
        raise NotConnectedError(f"hil: no robot simulator on CAN channel {cfg.ft.channel!r} via {h.endpoint} "
                                f"({e}); start `pdlor sim robot --listen {h.endpoint}` or use --hil-spawn") from e
    closers.append(bus.shutdown)
    ft = AtiCanForceTorque(cfg.ft, bus=bus)
    info["ft"] = {"interface": "pdlor_zenoh", "channel": cfg.ft.channel, "key": f"pdlor/can/{cfg.ft.channel}"}
    cam = None
    if camera:
        from pdlor.sim_hardware.robot_sim import ZenohCameraFeed

        session = open_session(connect=[h.endpoint])
        closers.append(session.close)
        feed = ZenohCameraFeed(session, h.sim_id, h.connect_timeout_s, fps=max(1, round(camera_rate_hz)))
        closers.append(feed.close)
        cam = RealSenseD435i(cfg.camera, source=feed.source)
        K = feed.intrinsics
        info["camera"] = {"source": "librealsense software_device fed over Zenoh",
                          "key": f"pdlor/{h.sim_id}/camera/*", "width": K.width, "height": K.height}
    return ft, cam
