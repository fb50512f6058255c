"""``pdlor sim robot``: the whole simulated robot cell behind its vendor protocols, in one
process, over ONE physics world, for hardware-in-the-loop runs of the real drivers.

One :class:`~pdlor.sim_hardware.world.SimWorld`, stepped in real time by the simulated UR10
controller's 2 ms cycle (:class:`~pdlor.sim_hardware.ur10_controller.Ur10Controller`), serves:

* **UR10**: RTDE (30004), dashboard (29999), script (30003) on ``--host`` (a loopback address;
  ur_rtde always uses the fixed ports, so several cells need several 127.x.y.z hosts);
* **ATI F/T**: the NETCANOEM board (:class:`~pdlor.sim_hardware.ati_sim.SimAtiNetCanOem`) on a
  CAN channel over the ``pdlor_zenoh`` python-can interface (Zenoh key ``pdlor/can/<channel>``);
  its gauges encode ``world.ft_raw_ft()``: the wrench of the very arm the RTDE client moves;
* **camera**: the world's camera, rendered by a separate process (:mod:`pdlor.camera_node`, the
  daemon's renderer, reused unchanged: PyBullet's CPU renderer holds the interpreter for
  20-150 ms per frame and would stall the 500 Hz cycle and the CAN answers) which mirrors the
  arm's joints from this process's ``state/arm`` stream and publishes frames on
  ``pdlor/<sim_id>/internal/camera/*``; this process republishes them unchanged on
  ``pdlor/<sim_id>/camera/{color,depth,intrinsics}``.

Key space of the simulator (``pdlor/<sim_id>/...``, defaults ``ur10-sim``, see
:data:`pdlor.messages.DEFAULT_SIM_ROBOT_ID`): ``alive`` (liveliness token), ``state/arm``
(``ARM_STATE``: physics ground truth, ``--state-rate-hz``), ``state/wrench`` (``WRENCH``: the raw
physics F/T wrench before the CAN encoding, ``ft_sensor`` frame), ``internal/camera/*`` (from
the renderer) and ``camera/*`` (the same frames, republished).
These are ground truth for tests and tools; the daemon under test reads the devices only through
their protocols.

The daemon side of the camera (:class:`ZenohCameraFeed`) lives here too: it pushes the frames
that arrive over Zenoh into an ``rs.software_device`` inside the daemon process, where the real
:class:`~pdlor.drivers.realsense.RealSenseD435i` driver reads them through its ``source=`` seam.

ur_rtde's constructors hold Python's GIL while they wait for the controller, so this simulator
must never share a process with a ur_rtde client (the daemon): run it as its own process.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from pdlor import messages as m
from pdlor.drivers.base import CameraIntrinsics
from pdlor.errors import NotConnectedError, ProtocolError

log = logging.getLogger("pdlor.sim_robot")

DEFAULT_SIM_ENDPOINT = "tcp/127.0.0.1:7460"
"""Zenoh endpoint ``pdlor sim robot`` listens on by default (CAN frames, camera, ground truth)."""


# ============================================================================ simulator side


class RobotSim:
    """The simulated cell: world + UR controller + ATI board + ground-truth stream + renderer
    process. :meth:`start` brings everything up; :meth:`stop` tears it down (idempotent).

    :param args: the parsed ``pdlor sim robot`` options (see :func:`build_parser`).
    """

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self._stop = threading.Event()
        self.world: Any = None
        self.ctrl: Any = None
        self.session: Any = None
        self.bus: Any = None
        self.ati: Any = None
        self._decls: list[Any] = []
        self._gt_thread: threading.Thread | None = None
        self.camera_node: subprocess.Popen | None = None
        self.keys = m.keys(args.sim_id)
        self.gt_published = 0
        self.frames_relayed = 0

    def start(self) -> None:
        a = self.args
        import can

        from pdlor.config import load_toml
        from pdlor.sim_hardware.ati_sim import SimAtiNetCanOem, SimCalibration
        from pdlor.sim_hardware.ur10_controller import Ur10Controller, Ur10ControllerConfig
        from pdlor.sim_hardware.world import SimWorld, SimWorldConfig
        from pdlor.transport import open_session

        sim_cfg = load_toml(SimWorldConfig, a.config, "sim", required=False) if a.config else SimWorldConfig()
        self.world = world = SimWorld(sim_cfg)
        try:
            ccfg = Ur10ControllerConfig(host=a.host, version=a.version, unlock_delay_s=a.unlock_delay_s)
            self.ctrl = Ur10Controller(ccfg, world=world)
            self.ctrl.start(realtime=True, rt_priority=a.rt_priority)
            self.session = open_session(a.listen, a.connect)
            self.bus = can.Bus(interface="pdlor_zenoh", channel=a.can_channel, session=self.session,
                               ignore_config=True)
            self.ati = SimAtiNetCanOem(self.bus, world.ft_raw_ft,  # takes world.lock itself
                                       calibrations={0: SimCalibration.mini45_like(a.ft_seed)},
                                       serial=a.ft_serial, gauge_offset_counts=a.ft_gauge_offset,
                                       noise_counts_std=a.ft_noise_counts, seed=a.ft_seed)
            self.ati.start()
            k = self.keys
            self._arm_pub = self.session.declare_publisher(k.arm_state)
            self._wrench_pub = self.session.declare_publisher(k.wrench)
            self._decls += [self._arm_pub, self._wrench_pub]
            if not a.no_camera:
                self._relay_camera()
            self._decls.append(self.session.liveliness().declare_token(k.alive))
            self._gt_thread = threading.Thread(target=self._ground_truth, name="sim-robot-gt", daemon=True)
            self._gt_thread.start()
            if not a.no_camera:
                self._start_camera_node()
        except BaseException:
            self.stop()
            raise

    def _relay_camera(self) -> None:
        """Forward the renderer's frames (``internal/camera/*``) unchanged to ``camera/*``.
        Zenoh peers do not route for each other, so the renderer (connected to this process)
        cannot reach the daemon (also connected here) directly; this is the daemon's own
        renderer arrangement (its node publishes internally, the owner republishes)."""
        import zenoh

        k = self.keys
        img = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)
        pubs = {"color": self.session.declare_publisher(k.camera_color, **img),
                "depth": self.session.declare_publisher(k.camera_depth, **img),
                "intrinsics": self.session.declare_publisher(k.camera_intrinsics, **img)}
        self._decls += list(pubs.values())

        def forward(sample: Any) -> None:
            pub = pubs.get(str(sample.key_expr).rsplit("/", 1)[-1])
            if pub is not None:
                try:
                    pub.put(sample.payload)
                    self.frames_relayed += 1
                except Exception as e:  # noqa: BLE001 - closing session
                    log.debug("camera relay: %s", e)

        self._decls.append(self.session.declare_subscriber(k.internal_camera, forward))

    def _start_camera_node(self) -> None:
        a = self.args
        eps = [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "127.0.0.1") for ep in a.listen] or list(a.connect)
        cmd = [sys.executable, "-m", "pdlor.camera_node", "--robot-id", a.sim_id,
               "--rate-hz", str(a.camera_rate_hz), "--intrinsics-period-s", "1.0"]
        for ep in eps:
            cmd += ["--connect", ep]
        if a.config:
            cmd += ["--config", str(a.config)]
        self.camera_node = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        log.info("renderer process started (pid %d)", self.camera_node.pid)

    def _ground_truth(self) -> None:
        """Publish the physics state (joints, tool0, raw F/T) at ``--state-rate-hz``: the
        renderer process follows it, tests compare it with what the drivers report."""
        world, ctrl = self.world, self.ctrl
        period = 1.0 / self.args.state_rate_hz
        arm = ctrl.arm
        nxt = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            try:
                with world.lock:
                    st = arm.read()
                    ft = world.ft_raw_ft()
                    tick = world.steps
                    safety = int(ctrl.safety_mode)
                seq += 1
                self._arm_pub.put(m.ArmStateMsg(st.q_rad, st.dq_rad_s, st.tcp_pose_b.as_array(), tick,
                                                int(st.robot_mode), safety, 0, 0, st.stamp_s, seq).encode())
                self._wrench_pub.put(m.WrenchMsg(ft, np.zeros(6), "ft_sensor", "ft_sensor", st.stamp_s,
                                                 seq).encode())
                self.gt_published += 1
            except Exception as e:  # noqa: BLE001 - a closing world/session ends the stream
                if not self._stop.is_set():
                    log.warning("ground truth: %s", e)
                self._stop.wait(0.1)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = time.monotonic()

    def ready_line(self) -> str:
        a = self.args
        return ("pdlor sim robot: ready " + json.dumps({
            "ur_host": a.host, "rtde_port": 30004, "dashboard_port": 29999, "script_port": 30003,
            "version": a.version, "zenoh": list(a.listen) or list(a.connect),
            "can": {"interface": "pdlor_zenoh", "channel": a.can_channel, "key": f"pdlor/can/{a.can_channel}"},
            "camera": None if a.no_camera else f"{self.keys.prefix}/camera/*",
            "ground_truth": [self.keys.arm_state, self.keys.wrench], "sim_id": a.sim_id}))

    def wait(self, duration_s: float = 0.0) -> None:
        """Block until :meth:`request_stop` (or ``duration_s``, if > 0); also ends if the
        controller's cycle thread died."""
        t_end = time.monotonic() + duration_s if duration_s > 0 else None
        while not self._stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            node = self.camera_node
            if node is not None and node.poll() is not None:
                log.warning("renderer process exited with %s; no camera frames any more", node.returncode)
                self.camera_node = None
            self._stop.wait(0.2)

    def request_stop(self, *_: object) -> None:
        self._stop.set()

    def stop(self) -> None:
        """Tear everything down in reverse order (idempotent, never raises)."""
        self._stop.set()
        node, self.camera_node = self.camera_node, None
        if node is not None and node.poll() is None:
            node.terminate()
            try:
                node.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()
        if self._gt_thread is not None:
            self._gt_thread.join(timeout=2.0)
            self._gt_thread = None
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decls.clear()
        for name, method in (("ati", "stop"), ("bus", "shutdown"), ("ctrl", "stop"), ("session", "close"),
                             ("world", "close")):
            obj = getattr(self, name)
            if obj is None:
                continue
            try:
                getattr(obj, method)()
            except Exception as e:  # noqa: BLE001
                log.warning("stopping %s: %s", name, e)
        self.ati = self.bus = self.ctrl = self.session = self.world = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pdlor sim robot", description=(
        "The simulated cell in one process over one physics world: UR10 controller (RTDE/dashboard/"
        "script), ATI NETCANOEM board on CAN over Zenoh, camera frames from a renderer process."))
    p.add_argument("--host", default="127.0.0.1",
                   help="address the UR servers bind to (fixed ports 30004/29999/30003; use 127.x.y.z "
                        "to run several)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on, repeatable (default {DEFAULT_SIM_ENDPOINT})")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (e.g. a router), repeatable")
    p.add_argument("--sim-id", default=m.DEFAULT_SIM_ROBOT_ID,
                   help=f"key space pdlor/<sim-id>/... (default {m.DEFAULT_SIM_ROBOT_ID})")
    p.add_argument("--can-channel", default="can0", help="CAN channel of the F/T board (Zenoh key pdlor/can/<channel>)")
    p.add_argument("--config", type=Path, help="TOML file; its [sim] table configures the world (and the renderer)")
    p.add_argument("--camera-rate-hz", type=float, default=30.0, help="renderer rate (frames/s, wall clock)")
    p.add_argument("--no-camera", action="store_true", help="no renderer process, no frames")
    p.add_argument("--state-rate-hz", type=float, default=100.0, help="ground-truth state rate (Hz)")
    p.add_argument("--version", default="5.15.0.0", help="URControl version to claim")
    p.add_argument("--unlock-delay-s", type=float, default=5.0)
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the controller cycle (0: off)")
    p.add_argument("--ft-serial", default="FT45123")
    p.add_argument("--ft-seed", type=int, default=0, help="seed of the F/T calibration matrix and offsets")
    p.add_argument("--ft-gauge-offset", type=float, nargs=6, default=None, metavar="C",
                   help="no-load gauge offsets in counts (default: seeded random, ~250 counts)")
    p.add_argument("--ft-noise-counts", type=float, default=0.0, help="gauge noise std (counts)")
    p.add_argument("--duration-s", type=float, default=0.0, help="exit after this long (0: until SIGINT/SIGTERM)")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not a.listen and not a.connect:
        a.listen = [DEFAULT_SIM_ENDPOINT]
    a.listen = a.listen or []
    for name in ("camera_rate_hz", "state_rate_hz"):
        if not getattr(a, name) > 0:
            print(f"pdlor sim robot: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    try:
        m.check_robot_id(a.sim_id)
    except ValueError as e:
        print(f"pdlor sim robot: {e}", file=sys.stderr)
        return 2
    # The cycle thread, the RTDE streams and the CAN answers share the GIL: switch often.
    sys.setswitchinterval(0.0005)
    sim = RobotSim(a)
    signal.signal(signal.SIGTERM, sim.request_stop)
    signal.signal(signal.SIGINT, sim.request_stop)
    try:
        sim.start()
    except OSError as e:
        print(f"pdlor sim robot: cannot start: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - config errors, zenoh listen failures
        print(f"pdlor sim robot: cannot start: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(sim.ready_line(), flush=True)
    try:
        sim.wait(a.duration_s)
    finally:
        sim.stop()
    log.info("stopped cleanly")
    return 0


# ============================================================================ daemon side


class ZenohCameraFeed:
    """Daemon side of the HIL camera path: frames rendered by ``pdlor sim robot`` arrive over
    Zenoh (``pdlor/<sim_id>/camera/*``) and are pushed into a librealsense
    ``software_device`` (:class:`~pdlor.sim_hardware.realsense_sim.SimRealSenseD435i`) in this
    process; ``RealSenseD435i(source=feed.source)`` then reads them with the real driver code
    (syncer, ``rs.align``, depth units).

    The device is built from the first intrinsics message (waits up to ``timeout_s``; raises
    :class:`~pdlor.errors.NotConnectedError` if none comes). Colour and depth come from one
    viewpoint, so the model is :meth:`D435iCameraModel.single_view` and ``rs.align`` maps
    identity (it leaves ~1-2 % of pixels empty in thin stripes, a librealsense effect). Depth is
    quantised to 1 mm Z16 counts; no extra noise is added here (the world's ``[sim]`` depth
    noise settings apply at the renderer).
    """

    def __init__(self, session: Any, sim_id: str = m.DEFAULT_SIM_ROBOT_ID, timeout_s: float = 10.0,
                 fps: int = 30) -> None:
        from pdlor.sim_hardware.realsense_sim import D435iCameraModel, SimRealSenseD435i

        self.keys = m.keys(sim_id)
        self._lock = threading.Lock()
        self._intr: CameraIntrinsics | None = None
        self._have_intr = threading.Event()
        self._color: tuple[int, np.ndarray] | None = None
        self._pair: tuple[np.ndarray, np.ndarray] | None = None
        self.sim: SimRealSenseD435i | None = None
        self.frames_in = 0
        """Colour+depth pairs pushed into the software device."""
        self.frames_rejected = 0
        """Images that could not be decoded or did not match the device's size."""
        k = self.keys
        self._subs = [session.declare_subscriber(key, cb)
                      for key, cb in ((k.camera_intrinsics, self._on_intr), (k.camera_color, self._on_color),
                                      (k.camera_depth, self._on_depth))]
        try:
            if not self._have_intr.wait(timeout_s):
                raise NotConnectedError(
                    f"hil camera: no frames from the robot simulator on {self.keys.prefix}/camera/* "
                    f"within {timeout_s:g} s (is `pdlor sim robot` running with its camera?)")
            K = self._intr
            assert K is not None
            self.intrinsics = K
            sim = SimRealSenseD435i(self._render, D435iCameraModel.single_view(K, fps=fps),
                                    depth_noise_m_per_m2=0.0, hole_fraction=0.0, serial="SIM435I-HIL")
            with self._lock:
                self.sim = sim
        except BaseException:
            self.close()
            raise
        self.source = sim.source
        """The ``rs.syncer`` to hand to ``RealSenseD435i(source=...)``."""

    def _render(self) -> tuple[np.ndarray, np.ndarray]:
        pair = self._pair
        assert pair is not None
        return pair

    def _on_intr(self, sample: Any) -> None:
        if self._have_intr.is_set():
            return
        try:
            msg = m.decode(sample.payload.to_bytes(), m.MsgType.CAMERA_INTRINSICS)
        except ProtocolError as e:
            log.warning("hil camera intrinsics: %s", e)
            return
        self._intr = CameraIntrinsics(msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy,  # type: ignore[attr-defined]
                                      tuple(msg.coeffs))  # type: ignore[attr-defined]
        self._have_intr.set()

    def _decode(self, sample: Any) -> m.ImageMsg | None:
        try:
            msg = m.decode(sample.payload.to_bytes(), m.MsgType.IMAGE)
        except ProtocolError as e:
            self.frames_rejected += 1
            log.debug("hil camera image: %s", e)
            return None
        return msg  # type: ignore[return-value]

    def _on_color(self, sample: Any) -> None:
        msg = self._decode(sample)
        if msg is not None and msg.kind == m.ImageKind.COLOR:
            with self._lock:
                self._color = (msg.sequence, msg.data)

    def _on_depth(self, sample: Any) -> None:
        msg = self._decode(sample)
        if msg is None or msg.kind != m.ImageKind.DEPTH:
            return
        with self._lock:
            sim, color = self.sim, self._color
            if sim is None or color is None or color[0] != msg.sequence:
                return  # not built yet, or the colour image of this capture was lost
            K = sim.model.color
            if color[1].shape != (K.height, K.width, 3) or msg.data.shape != (K.height, K.width):
                self.frames_rejected += 1
                return
            self._pair = (color[1], msg.data)
            self._color = None
            try:
                sim.push()
                self.frames_in += 1
            except Exception as e:  # noqa: BLE001 - a closing device
                log.debug("hil camera push: %s", e)

    def close(self) -> None:
        """Undeclare the subscribers and stop the software device (idempotent)."""
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs = []
        with self._lock:
            sim, self.sim = self.sim, None
        if sim is not None:
            sim.close()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
