"""``pdlor daemon --hardware hil`` against ``pdlor sim robot``: the real drivers (ur_rtde,
the ATI CAN driver, the RealSense driver) talk their vendor protocols to one simulated cell in
another process, over loopback, nothing mocked.

    client -> Zenoh -> daemon -> Ur10RtdeArm -> RTDE (TCP, 127.x.y.z) -> simulated controller -> PyBullet
                               AtiCanForceTorque -> CAN frames over Zenoh -> simulated NETCANOEM (same world)
                               RealSenseD435i <- software_device <- frames over Zenoh <- renderer (same joints)

The simulator also publishes its physics ground truth (``pdlor/<sim>/state/arm`` and
``state/wrench``), which the tests compare with what comes out of the daemon.
"""

from __future__ import annotations

import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pdlor import messages as m

pytestmark = [pytest.mark.hil, pytest.mark.slow]

SIM_ID = "hil-cell"
UNLOCK_DELAY_S = 2.0
"""The simulated controller refuses to unlock a protective stop sooner than this (UR: 5 s)."""
CAM_W, CAM_H = 160, 120

CONFIG = f"""
[daemon]
camera_rate_hz = 5.0

[hardware]
# The shared 2-core CI machine stalls processes for 100+ ms at times; on a real cell keep the
# default (0.05 s).
ft_max_stale_s = 0.5

[hardware.arm]
# Same reason: the UR watchdog's 100 ms default would stop the control script on such a stall
# (and did, once in a full run); on a real cell keep the default (10 Hz).
watchdog_min_frequency_hz = 2.0
# and half a second without a new RTDE state before a read is a timeout (0.1 s default)
max_stale_s = 0.5

[hardware.hil]
sim_id = "{SIM_ID}"
connect_timeout_s = 20.0

[sim]
camera_width_px = {CAM_W}
camera_height_px = {CAM_H}
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _random_loopback_host() -> str:
    """A 127.x.y.z address nobody else uses (ur_rtde's UR ports are fixed; only the host varies)."""
    r = random.Random(os.getpid() ^ time.monotonic_ns())
    return f"127.{r.randint(1, 254)}.{r.randint(1, 254)}.{r.randint(2, 254)}"


@dataclass
class Proc:
    proc: subprocess.Popen
    log_path: Path
    ready_line: str
    cmd: list[str]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"no exit within {timeout_s} s of SIGTERM:\n{self.log()[-3000:]}") from None
        return self.proc.returncode


def _start(cmd: list[str], log_path: Path, timeout_s: float = 60.0) -> Proc:
    logf = open(log_path, "w")  # noqa: SIM115 - lives as long as the process
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=logf, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    logf.close()
    assert proc.stdout is not None
    got: list[str] = []

    def pump() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            got.append(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        ready = [ln for ln in got if "ready" in ln]
        if ready:
            return Proc(proc, log_path, ready[0].strip(), cmd)
        time.sleep(0.05)
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    raise AssertionError(f"{cmd[3:5]} not ready (rc {proc.returncode}):\n{log_path.read_text(errors='replace')[-3000:]}")


@dataclass
class Cell:
    sim: Proc
    daemon: Proc
    ur_host: str
    sim_endpoint: str
    daemon_endpoint: str
    robot_id: str

    def client(self):  # noqa: ANN201
        from pdlor.client import RobotClient

        return RobotClient.connect(self.robot_id, [self.daemon_endpoint], timeout_s=10.0)


@pytest.fixture(scope="module")
def cell() -> Iterator[Cell]:
    tmp = Path(tempfile.mkdtemp(prefix="pdlor_hilmode_"))
    cfg = tmp / "hil.toml"
    cfg.write_text(CONFIG)
    host = _random_loopback_host()
    sim_ep = f"tcp/127.0.0.1:{_free_port()}"
    d_ep = f"tcp/127.0.0.1:{_free_port()}"
    py = [sys.executable, "-m", "pdlor.cli"]
    # Gauge offsets 0: the unloaded board reads zero counts, so the driver's raw wrench is the
    # physics wrench (a real board needs ft.zero(); the daemon's pipeline takes its own bias).
    sim = _start(py + ["sim", "robot", "--host", host, "--listen", sim_ep, "--sim-id", SIM_ID,
                       "--config", str(cfg), "--camera-rate-hz", "5", "--ft-gauge-offset", "0", "0", "0", "0",
                       "0", "0", "--unlock-delay-s", str(UNLOCK_DELAY_S), "--log-level", "INFO"], tmp / "sim.log")
    try:
        daemon = _start(py + ["daemon", "--hardware", "hil", "--robot-id", "hilmode", "--listen", d_ep,
                              "--ur-host", host, "--hil-endpoint", sim_ep, "--config", str(cfg)], tmp / "daemon.log")
    except BaseException:
        sim.stop()
        raise
    c = Cell(sim, daemon, host, sim_ep, d_ep, "hilmode")
    yield c
    for p in (c.daemon, c.sim):  # (a test restarts the simulator)
        try:
            p.stop()
        except AssertionError:
            pass


class GroundTruth:
    """Subscriber on the simulator's physics ground truth and CAN channel (not the daemon)."""

    def __init__(self, sim_endpoint: str) -> None:
        from pdlor.transport import open_session

        self.session = open_session(connect=[sim_endpoint])
        k = m.keys(SIM_ID)
        self.arm: m.ArmStateMsg | None = None
        self.wrench: m.WrenchMsg | None = None
        self.intrinsics: m.CameraIntrinsicsMsg | None = None
        self.can_frames = 0
        self._subs = [
            self.session.declare_subscriber(k.arm_state, lambda s: setattr(
                self, "arm", m.decode(s.payload.to_bytes(), m.MsgType.ARM_STATE))),
            self.session.declare_subscriber(k.wrench, lambda s: setattr(
                self, "wrench", m.decode(s.payload.to_bytes(), m.MsgType.WRENCH))),
            self.session.declare_subscriber(k.camera_intrinsics, lambda s: setattr(
                self, "intrinsics", m.decode(s.payload.to_bytes(), m.MsgType.CAMERA_INTRINSICS))),
            self.session.declare_subscriber("pdlor/can/can0", self._on_can),
        ]

    def _on_can(self, _sample: object) -> None:
        self.can_frames += 1

    def wait(self, what: str, timeout_s: float = 10.0) -> object:
        deadline = time.monotonic() + timeout_s
        while getattr(self, what) is None:
            assert time.monotonic() < deadline, f"no ground truth {what!r} from the simulator"
            time.sleep(0.02)
        return getattr(self, what)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def truth(cell: Cell) -> Iterator[GroundTruth]:
    gt = GroundTruth(cell.sim_endpoint)
    yield gt
    gt.close()


def test_state_matches_the_physics_and_a_move_goes_through_rtde(cell: Cell, truth: GroundTruth) -> None:
    with cell.client() as c:
        info = c.info()
        assert info["hardware"] == "hil" and info["hardware_info"]["ur_host"] == cell.ur_host
        st = c.wait_state()
        assert st.safety_mode == 1 and not st.protective_stop, c.info()["safety"]
        truth.wait("arm")
        np.testing.assert_allclose(st.q_rad, truth.arm.q_rad, atol=2e-3)  # type: ignore[union-attr]
        target = st.q_rad + np.array([0.12, 0.0, -0.05, 0.0, 0.0, 0.1])
        c.move_joint(target, wait=True, timeout_s=20.0)
        # the motion happened in the simulator's physics (ground truth, not the daemon's echo)
        deadline = time.monotonic() + 3.0
        while np.max(np.abs(truth.arm.q_rad - target)) > 3e-3 and time.monotonic() < deadline:  # type: ignore[union-attr]
            time.sleep(0.02)
        np.testing.assert_allclose(truth.arm.q_rad, target, atol=3e-3)  # type: ignore[union-attr]
        np.testing.assert_allclose(c.state().q_rad, target, atol=3e-3)
        # tool0 pose reported over RTDE agrees with the physics' tool0
        np.testing.assert_allclose(c.state().tcp_pose_b[:3], truth.arm.tcp_pose_b[:3], atol=2e-3)  # type: ignore[union-attr]
        info = c.info()
        assert info["counters"]["device_faults"] == 0
        # the loop's reads feed the controller's RTDE watchdog: a dead daemon stops the arm
        assert info["hardware_counters"]["arm_watchdog_kicks"] > 0


def test_wrench_is_the_physics_reading_carried_by_can_frames(cell: Cell, truth: GroundTruth) -> None:
    from pdlor.kinematics import UR10Kinematics
    from pdlor.sim_hardware.world import SimWorldConfig

    with cell.client() as c:
        c.wait_state()
        n0 = truth.can_frames
        time.sleep(0.5)
        w = c.wrench()
        st = c.state()
    assert truth.can_frames - n0 > 100, "the F/T driver does not poll over the CAN channel"
    assert w is not None and w.ft_frame == "ft_sensor"
    gt = truth.wait("wrench")
    # what the driver decoded from gauge counts = the physics wrench (to a few gauge counts)
    np.testing.assert_allclose(w.wrench_ft, gt.wrench_ft, atol=0.05)  # type: ignore[union-attr]
    # and it is the payload's weight, along gravity seen from the sensor
    cfg = SimWorldConfig()
    mass = cfg.ft_body_mass_kg + cfg.flange_mass_kg + len(cfg.tool_geometry.peg_positions_m) * cfg.peg_mass_kg
    R_b_ft = UR10Kinematics().fk(st.q_rad, "ft_sensor")[:3, :3]
    expect = R_b_ft.T @ np.array([0.0, 0.0, -mass * cfg.gravity_m_s2])
    np.testing.assert_allclose(w.wrench_ft[:3], expect, atol=0.1)
    assert abs(np.linalg.norm(w.wrench_ft[:3]) - mass * cfg.gravity_m_s2) < 0.1


def test_camera_frame_through_the_realsense_driver(cell: Cell, truth: GroundTruth) -> None:
    from pdlor.sim_hardware.world import SimWorldConfig

    with cell.client() as c:
        f = c.camera_frame(timeout_s=15.0)
        f2 = c.camera_frame(timeout_s=15.0, newer_than=f.sequence)
        info = c.info()
    assert f2.sequence > f.sequence  # frames keep coming (librealsense frame numbers)
    fx = (CAM_W / 2) / math.tan(math.radians(SimWorldConfig().camera_hfov_deg) / 2)
    K = f.intrinsics
    assert (K.width, K.height) == (CAM_W, CAM_H)
    assert abs(K.fx - fx) < 1e-3 and abs(K.fy - fx) < 1e-3
    assert abs(K.cx - (CAM_W - 1) / 2) < 1e-6 and abs(K.cy - (CAM_H - 1) / 2) < 1e-6
    ti = truth.wait("intrinsics")
    assert abs(ti.fx - K.fx) < 1e-4  # type: ignore[union-attr]
    assert f.color_rgb.shape == (CAM_H, CAM_W, 3) and f.depth_m.shape == (CAM_H, CAM_W)
    valid = f.depth_m > 0
    assert valid.mean() > 0.8  # rs.align leaves thin stripes; the rest sees the rack and floor
    assert 0.1 < float(np.median(f.depth_m[valid])) < 5.0
    # depth went through Z16 counts of 1 mm (the software device's depth units)
    mm = f2.depth_m[f2.depth_m > 0] * 1000.0
    assert np.max(np.abs(mm - np.round(mm))) < 1e-2
    assert f.color_rgb.std() > 1.0
    assert info["camera"]["renderer"] == "thread"


def test_a_daemon_stop_is_the_controllers_protective_stop_and_reset_recovers_it(cell: Cell, truth: GroundTruth) -> None:
    """The supervisor's stop reaches the UR controller (triggerProtectiveStop over RTDE), and
    the reset goes through the driver's recover(): the dashboard's unlock, which the controller
    refuses too soon after the stop, then a new control script; then the arm moves again."""
    from pdlor.errors import SafetyStop

    with cell.client() as c:
        q0 = c.wait_state().q_rad
        c.emergency_stop("hil test", wait=True)
        t_stop = time.monotonic()
        deadline = t_stop + 3.0
        while truth.arm.safety_mode != 3 and time.monotonic() < deadline:  # type: ignore[union-attr]
            time.sleep(0.01)
        assert truth.arm.safety_mode == 3, "the simulated controller is not protective-stopped"  # type: ignore[union-attr]
        st = c.wait_until(lambda s: s.emergency_stop and s.protective_stop, 3.0)
        with pytest.raises(SafetyStop, match="move_joint refused"):
            c.move_joint(q0 + 0.05, wait=True)
        print(f"\nreset tried {time.monotonic() - t_stop:.2f} s after the stop (unlock delay {UNLOCK_DELAY_S} s)")
        if time.monotonic() - t_stop < UNLOCK_DELAY_S - 0.5:  # else this loaded machine was too slow
            with pytest.raises(SafetyStop, match="reset refused by the arm.*after occurrence"):
                c.reset_protective_stop(wait=True)
            assert c.state().protective_stop and truth.arm.safety_mode == 3  # type: ignore[union-attr]
        time.sleep(max(0.0, t_stop + UNLOCK_DELAY_S + 0.2 - time.monotonic()))
        ack = c.reset_protective_stop(wait=True, timeout_s=15.0)
        assert ack is not None and ack.accepted
        st = c.wait_until(lambda s: not s.protective_stop and not s.emergency_stop and s.safety_mode == 1, 5.0)
        assert truth.arm.safety_mode == 1  # type: ignore[union-attr]
        target = st.q_rad + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.08])
        c.move_joint(target, wait=True, timeout_s=20.0)  # the new control script moves the physics
        deadline = time.monotonic() + 3.0
        while np.max(np.abs(truth.arm.q_rad - target)) > 3e-3 and time.monotonic() < deadline:  # type: ignore[union-attr]
            time.sleep(0.02)
        np.testing.assert_allclose(truth.arm.q_rad, target, atol=3e-3)  # type: ignore[union-attr]


def test_the_daemon_recovers_a_cell_that_died_and_came_back_through_one_reset(cell: Cell, truth: GroundTruth) -> None:
    """The whole simulated cell (UR controller, ATI board, camera) is killed and started again,
    as after a power cycle. The daemon latches a device fault, keeps serving and refuses motion;
    once the cell answers again, one reset_protective_stop reconnects the UR driver (a new RTDE
    session and control script on the restarted controller) and a move goes through to the new
    physics."""
    from pdlor.errors import SafetyStop

    with cell.client() as c:
        q0 = c.wait_state().q_rad
        cell.sim.proc.kill()
        cell.sim.proc.wait()
        st = c.wait_until(lambda s: s.protective_stop, 10.0)
        info = c.info()  # the daemon still answers
        assert info["counters"]["device_faults"] >= 1, info["counters"]
        with pytest.raises(SafetyStop, match="refused"):
            c.move_joint(q0 + 0.05, wait=True)
        truth.arm = None
        cell.sim = _start(cell.sim.cmd, cell.sim.log_path.with_name("sim_restarted.log"))
        truth.wait("arm", 20.0)  # the new controller publishes its physics
        # the drivers see the new cell within a few reads; until then a reset is refused
        deadline = time.monotonic() + 30.0
        while True:
            try:
                ack = c.reset_protective_stop(wait=True, timeout_s=15.0)
            except SafetyStop as e:
                assert time.monotonic() < deadline, f"reset still refused: {e}\n{cell.daemon.log()[-3000:]}"
                time.sleep(0.5)
                continue
            break
        assert ack is not None and ack.accepted, ack
        st = c.wait_until(lambda s: not s.protective_stop and s.safety_mode == 1, 10.0)
        target = st.q_rad + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.08])
        c.move_joint(target, wait=True, timeout_s=20.0)
        deadline = time.monotonic() + 3.0
        while np.max(np.abs(truth.arm.q_rad - target)) > 3e-3 and time.monotonic() < deadline:  # type: ignore[union-attr]
            time.sleep(0.02)
        np.testing.assert_allclose(truth.arm.q_rad, target, atol=3e-3)  # type: ignore[union-attr]
        # the F/T reading comes from the restarted ATI board again: the new physics' wrench
        truth.wrench = None
        gt = truth.wait("wrench")
        time.sleep(0.3)
        w = c.wrench()
        assert w is not None
        np.testing.assert_allclose(w.wrench_ft, gt.wrench_ft, atol=0.05)  # type: ignore[union-attr]
        # and the camera's frames come from the new renderer
        f = c.camera_frame(timeout_s=15.0)
        f2 = c.camera_frame(timeout_s=15.0, newer_than=f.sequence)
        assert f2.sequence > f.sequence and f2.stamp_s > f.stamp_s
        assert (f2.depth_m > 0).mean() > 0.8


def test_sigterm_stops_daemon_and_simulator_cleanly(cell: Cell) -> None:
    assert cell.daemon.stop() == 0, cell.daemon.log()[-3000:]
    assert "stopped cleanly" in cell.daemon.log()
    assert cell.sim.stop() == 0, cell.sim.log()[-3000:]
    assert "stopped cleanly" in cell.sim.log()


def test_real_hardware_against_nothing_fails_fast_with_a_clear_error() -> None:
    host = _random_loopback_host()
    cmd = [sys.executable, "-m", "pdlor.cli", "daemon", "--hardware", "real", "--ur-host", host,
           "--listen", f"tcp/127.0.0.1:{_free_port()}"]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    dt = time.monotonic() - t0
    print(f"\n--hardware real against nothing: rc {r.returncode} after {dt:.2f} s")
    assert r.returncode == 1
    assert "NotConnectedError" in r.stderr and host in r.stderr and "30004" in r.stderr
    assert "ready" not in r.stdout


def test_hil_without_a_simulator_fails_with_a_clear_error(tmp_path: Path) -> None:
    cfg = tmp_path / "hil.toml"
    cfg.write_text("[hardware.hil]\nconnect_timeout_s = 1.0\n")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "pdlor.cli", "daemon", "--hardware", "hil", "--hil-endpoint", ep,
           "--listen", f"tcp/127.0.0.1:{_free_port()}", "--config", str(cfg)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1
    assert "no robot simulator" in r.stderr and ep in r.stderr


def test_lockstep_is_refused_on_real_hardware() -> None:
    r = subprocess.run([sys.executable, "-m", "pdlor.cli", "daemon", "--hardware", "hil", "--clock", "lockstep"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "lockstep needs sim or fake" in r.stderr


def test_hil_spawn_starts_and_stops_the_simulator(tmp_path: Path) -> None:
    """``--hil-spawn``: the daemon runs ``pdlor sim robot`` as its child and stops it on exit."""
    cfg = tmp_path / "hil.toml"
    cfg.write_text("[hardware]\nft_max_stale_s = 0.5\n")
    d_ep = f"tcp/127.0.0.1:{_free_port()}"
    host = _random_loopback_host()
    d = _start([sys.executable, "-m", "pdlor.cli", "daemon", "--hardware", "hil", "--hil-spawn", "--no-camera",
                "--robot-id", "hilspawn", "--listen", d_ep, "--ur-host", host, "--hil-endpoint",
                f"tcp/127.0.0.1:{_free_port()}", "--config", str(cfg)], tmp_path / "daemon.log")
    try:
        from pdlor.client import RobotClient

        with RobotClient.connect("hilspawn", [d_ep], timeout_s=10.0) as c:
            hil = c.info()["hardware_info"]["hil"]
            st = c.wait_state()
            c.move_joint(st.q_rad + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.1]), wait=True, timeout_s=20.0)
        assert hil["spawned"] is True
        child = hil["sim_pid"]
        os.kill(child, 0)  # the simulator runs as the daemon's child
    finally:
        rc = d.stop()
    assert rc == 0, d.log()[-3000:]
    with pytest.raises(ProcessLookupError):
        os.kill(child, 0)
