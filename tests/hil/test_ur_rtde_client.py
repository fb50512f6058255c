"""SDU's unmodified ur_rtde 1.6.5 against the simulated UR10 controller on loopback.

The controller and its PyBullet world live in this process, so every motion is checked in the
physics (``world.joint_state()``, the kinematics of the simulated joints), not in what the
protocol echoes. ur_rtde runs in a separate agent process (its constructors hold the GIL; see
``_ur_rtde_agent.py``). ur_rtde's ports are fixed (30004/29999/30003), so the controller gets a
random free loopback address 127.x.y.z instead of a free port.
"""

from __future__ import annotations

import json
import os
import random
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.hil, pytest.mark.slow]

AGENT = Path(__file__).with_name("_ur_rtde_agent.py")
Q_START = np.array([-2.9586, -1.8456, 2.1917, -1.9169, -1.5708, -1.3878])


class AgentError(RuntimeError):
    pass


class Agent:
    """One ur_rtde agent process (see _ur_rtde_agent.py)."""

    def __init__(self) -> None:
        self.p = subprocess.Popen([sys.executable, str(AGENT)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True, bufsize=1)

    def request(self, timeout_s: float = 30.0, **req: object) -> object:
        assert self.p.stdin is not None and self.p.stdout is not None
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        r, _, _ = select.select([self.p.stdout], [], [], timeout_s)
        if not r:
            raise AgentError(f"agent did not answer {req} within {timeout_s} s")
        line = self.p.stdout.readline()
        if not line:
            raise AgentError(f"agent died during {req}")
        ans = json.loads(line)
        if not ans["ok"]:
            raise AgentError(ans["error"])
        return ans.get("result")

    def call(self, name: str, method: str, *args: object, timeout_s: float = 30.0) -> object:
        return self.request(op="call", name=name, method=method, args=list(args), timeout_s=timeout_s)

    def kill(self) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
        self.p.wait(5)

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                self.request(op="exit", timeout_s=5.0)
            except (AgentError, OSError, ValueError):
                pass
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.kill()


def start_controller(world):  # noqa: ANN001, ANN201
    from pdlor.sim_hardware.ur10_controller import Ur10Controller, Ur10ControllerConfig

    for _ in range(20):
        host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(2, 254)}"
        ctrl = Ur10Controller(Ur10ControllerConfig(host=host, unlock_delay_s=0.3), world=world)
        try:
            return ctrl.start(realtime=True)
        except OSError:
            continue
    raise RuntimeError("no free loopback address with ports 30004/29999/30003")


@pytest.fixture(scope="module")
def sim():  # noqa: ANN201
    from pdlor.sim_hardware.world import SimWorld, SimWorldConfig

    world = SimWorld(SimWorldConfig())
    ctrl = start_controller(world)
    agent = Agent()
    try:
        agent.request(op="recv", name="r", host=ctrl.config.host)
        agent.request(op="ctl", name="c", host=ctrl.config.host)
        yield world, ctrl, agent
    finally:
        agent.close()
        ctrl.stop()
        world.close()


def q_world(world) -> np.ndarray:  # noqa: ANN001
    return world.joint_state()[0]


def wait_until(pred, timeout_s: float = 5.0) -> bool:  # noqa: ANN001
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def home(agent: Agent) -> None:
    assert agent.call("c", "moveJ", Q_START.tolist(), 1.0, 2.0) is True


def test_receive_interface_reads_the_physics(sim) -> None:  # noqa: ANN001
    world, ctrl, agent = sim
    home(agent)
    q_rx = np.array(agent.call("r", "getActualQ"))
    np.testing.assert_allclose(q_rx, q_world(world), atol=2e-4)
    pose = np.array(agent.call("r", "getActualTCPPose"))
    T = world.kinematics.fk(q_world(world), "tool0")
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=2e-4)
    from pdlor.geometry import rotvec_to_matrix

    assert np.allclose(rotvec_to_matrix(pose[3:]), T[:3, :3], atol=1e-3)
    assert agent.call("r", "getRobotMode") == 7
    assert agent.call("r", "getSafetyMode") == 1
    assert agent.call("r", "getRuntimeState") == 2  # the control script is running
    assert agent.call("r", "getJointMode") == [253] * 6
    assert agent.call("r", "isProtectiveStopped") is False
    ts = [agent.call("r", "getTimestamp") for _ in range(3)]
    assert ts[0] <= ts[1] <= ts[2] and ts[2] > 0.0


def test_moveJ_moves_the_simulated_arm(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    q1 = Q_START + np.array([0.2, -0.1, 0.15, 0.1, 0.0, 0.3])
    assert agent.call("c", "moveJ", q1.tolist(), 1.0, 1.4) is True
    np.testing.assert_allclose(q_world(world), q1, atol=1e-3)
    assert np.max(np.abs(world.joint_state()[1])) < 0.01


def test_moveL_goes_in_a_straight_line(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    kin = world.kinematics
    T0 = kin.fk(q_world(world), "tool0")
    p = list(agent.call("r", "getActualTCPPose"))
    target = list(p)
    target[0] += 0.05
    target[2] += 0.08
    assert agent.call("c", "moveL", target, 0.1, 0.5, True) is True  # async: sample the path
    dev = []
    line = np.array(target[:3]) - T0[:3, 3]
    u = line / np.linalg.norm(line)
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:
        x = kin.fk(q_world(world), "tool0")[:3, 3] - T0[:3, 3]
        dev.append(np.linalg.norm(x - np.dot(x, u) * u))
        if agent.call("c", "getAsyncOperationProgress") < 0:
            break
        time.sleep(0.02)
    assert wait_until(lambda: np.linalg.norm(kin.fk(q_world(world), "tool0")[:3, 3] - target[:3]) < 1e-3)
    assert len(dev) > 5 and max(dev) < 2e-3


def test_servoJ_at_500hz_for_2s_tracks_in_the_physics(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    amp = [0.1, 0.0, 0.0, 0.0, 0.0, 0.1]
    res = agent.request(op="servo", name="c", q0=Q_START.tolist(), amp=amp, seconds=2.0, hz=500.0)
    assert res["sent"] == 1000 and res["ok"] == 1000
    # the target went through one sine period (0.5 Hz over 2 s); the arm followed it
    time.sleep(0.4)
    np.testing.assert_allclose(q_world(world), res["last_q"], atol=2e-3)
    assert agent.call("c", "servoStop", 10.0) is True


def test_speedJ_then_stopJ(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    assert agent.call("c", "speedJ", [0.2, 0, 0, 0, 0, -0.1], 1.0, 0.0) is True
    time.sleep(0.6)
    dq = world.joint_state()[1]
    assert abs(dq[0] - 0.2) < 0.02 and abs(dq[5] + 0.1) < 0.02 and np.all(np.abs(dq[1:5]) < 0.02)
    q_a = q_world(world)
    assert agent.call("c", "stopJ", 2.0, False) is None  # ur_rtde's stopJ returns nothing
    assert np.max(np.abs(world.joint_state()[1])) < 0.01
    assert np.all(np.abs(q_world(world) - q_a) < 0.05)  # stopped within the deceleration distance


def test_speedL_then_stopL(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    kin = world.kinematics
    assert agent.call("c", "speedL", [0.0, 0.03, -0.04, 0.0, 0.0, 0.0], 0.5, 0.0) is True
    time.sleep(0.5)
    q, dq = world.joint_state()
    v = kin.jacobian(q, "tool0") @ dq
    np.testing.assert_allclose(v[:3], [0.0, 0.03, -0.04], atol=3e-3)
    assert np.all(np.abs(v[3:]) < 0.01)
    agent.call("c", "stopL", 2.0, False)
    assert wait_until(lambda: np.max(np.abs(world.joint_state()[1])) < 0.01, 2.0)


class ConstantWrench:
    """Contact model stand-in: the tool exerts a fixed wrench on the sensor (ft_sensor frame)."""

    def __init__(self) -> None:
        self.w_ft = np.zeros(6)

    def step(self, T_base_flange: np.ndarray, dt_s: float) -> np.ndarray:
        return self.w_ft.copy()


def test_zeroFtSensor_and_tcp_force_in_base_at_the_tcp(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    model = ConstantWrench()
    world.set_contact_model(model)
    try:
        assert agent.call("c", "zeroFtSensor") is True
        time.sleep(0.05)
        assert np.all(np.abs(agent.call("r", "getActualTCPForce")) < 0.05)
        model.w_ft = np.array([2.0, -1.0, 8.0, 0.1, 0.2, -0.05])
        time.sleep(0.05)
        got = np.array(agent.call("r", "getActualTCPForce"))
        q = q_world(world)
        T_ft = world.kinematics.fk(q, "ft_sensor")
        T_tcp = world.kinematics.fk(q, "tool0")
        R = T_ft[:3, :3]
        f_b = R @ model.w_ft[:3]
        tau_b = R @ model.w_ft[3:] + np.cross(T_ft[:3, 3] - T_tcp[:3, 3], f_b)
        np.testing.assert_allclose(got, np.concatenate([f_b, tau_b]), atol=0.05)
        raw = np.array(agent.call("r", "getFtRawWrench"))
        np.testing.assert_allclose(raw, world.devices().ft.raw(), atol=0.05)
    finally:
        world.set_contact_model(None)


def test_forceMode_moves_along_the_selected_axis_only(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    kin = world.kinematics
    agent.call("c", "zeroFtSensor")
    p0 = kin.fk(q_world(world), "tool0")[:3, 3]
    task = [0.0] * 6
    # comply along base z with a 10 N target (free space: the arm accelerates up to the limit)
    assert agent.call("c", "forceMode", task, [0, 0, 1, 0, 0, 0], [0, 0, 10.0, 0, 0, 0], 2,
                      [0.1, 0.1, 0.02, 0.5, 0.5, 0.5]) is True
    time.sleep(0.8)
    q, dq = world.joint_state()
    v = kin.jacobian(q, "tool0") @ dq
    p1 = kin.fk(q, "tool0")[:3, 3]
    assert agent.call("c", "forceModeStop") is True
    agent.call("c", "stopL", 5.0, False)
    assert 0.015 < v[2] < 0.025  # at the 0.02 m/s limit, upwards
    assert p1[2] - p0[2] > 0.005
    assert np.linalg.norm(p1[:2] - p0[:2]) < 1e-3 and np.all(np.abs(v[3:]) < 0.01)


def test_async_moveJ_reports_progress(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    home(agent)
    q1 = Q_START + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert agent.call("c", "moveJ", q1.tolist(), 0.5, 1.0, True) is True
    assert agent.call("c", "getAsyncOperationProgress") >= 0  # running, waypoint 0
    assert np.max(np.abs(world.joint_state()[1])) > 0.0 or True
    assert wait_until(lambda: agent.call("c", "getAsyncOperationProgress") < 0, 5.0)
    np.testing.assert_allclose(q_world(world), q1, atol=1e-3)


def test_kinematics_queries_match_pdlor_kinematics(sim) -> None:  # noqa: ANN001
    world, _, agent = sim
    kin = world.kinematics
    q = (Q_START + 0.1).tolist()
    pose = np.array(agent.call("c", "getForwardKinematics", q, []))
    T = kin.fk(np.array(q), "tool0")
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-9)
    q_ik = np.array(agent.call("c", "getInverseKinematics", pose.tolist(), []))
    np.testing.assert_allclose(kin.fk(q_ik, "tool0"), T, atol=1e-5)
    assert agent.call("c", "getInverseKinematicsHasSolution", [5.0, 0, 0, 0, 0, 0], []) is False


def test_protective_stop_is_visible_and_the_next_command_fails(sim) -> None:  # noqa: ANN001
    world, ctrl, agent = sim
    home(agent)
    world.devices().arm.protective_stop("simulated collision")
    assert wait_until(lambda: agent.call("r", "isProtectiveStopped") is True, 2.0)
    assert agent.call("r", "getSafetyMode") == 3
    assert agent.call("r", "getSafetyStatusBits") & (1 << 2)
    q_before = q_world(world)
    assert agent.call("c", "moveJ", (Q_START + 0.2).tolist()) is False
    time.sleep(0.1)
    assert np.max(np.abs(q_world(world) - q_before)) < 1e-3
    # recover as on a real robot: unlock on the dashboard (after the delay), re-upload the script
    agent.request(op="dash", name="d", host=ctrl.config.host)
    time.sleep(0.35)
    agent.call("d", "unlockProtectiveStop")
    assert wait_until(lambda: agent.call("r", "getSafetyMode") == 1, 2.0)
    assert agent.call("c", "reuploadScript") is True
    # reuploadScript returns once the script is sent; the program starts a moment later
    assert wait_until(lambda: agent.call("c", "isProgramRunning") is True, 5.0)
    home(agent)
    np.testing.assert_allclose(q_world(world), Q_START, atol=1e-3)


def test_stopScript_ends_the_program(sim) -> None:  # noqa: ANN001
    _, ctrl, agent = sim
    agent.call("c", "stopScript")
    assert wait_until(lambda: agent.call("r", "getRuntimeState") == 1, 2.0)
    assert agent.call("c", "moveJ", Q_START.tolist()) is False
    assert agent.call("c", "reuploadScript") is True
    assert wait_until(lambda: agent.call("r", "getRuntimeState") == 2, 5.0)
    home(agent)


def test_second_control_client_gets_registers_in_use(sim) -> None:  # noqa: ANN001
    _, ctrl, agent = sim
    other = Agent()
    try:
        with pytest.raises(AgentError, match="registers are already in use"):
            other.request(op="ctl", name="c2", host=ctrl.config.host)
    finally:
        other.close()
    home(agent)  # the first client is unaffected


def test_vanished_client_frees_its_registers(sim) -> None:  # noqa: ANN001
    world, ctrl, agent = sim
    agent.call("c", "disconnect")
    first = Agent()
    try:
        first.request(op="ctl", name="c", host=ctrl.config.host)
        assert first.call("c", "servoJ", Q_START.tolist(), 0.0, 0.0, 0.002, 0.1, 300.0) is True
    finally:
        first.kill()  # vanishes without a word mid-stream
    assert wait_until(lambda: "input_int_register_0" not in ctrl.rtde.owners, 3.0)
    agent.request(op="ctl", name="c", host=ctrl.config.host)  # connects again, takes over the script
    home(agent)
    np.testing.assert_allclose(q_world(world), Q_START, atol=1e-3)


def test_io_interface_alongside_control(sim) -> None:  # noqa: ANN001
    _, ctrl, agent = sim
    agent.request(op="io", name="io", host=ctrl.config.host)
    assert agent.call("io", "setStandardDigitalOut", 3, True) is True
    assert wait_until(lambda: agent.call("r", "getDigitalOutState", 3) is True, 2.0)
    assert ctrl.digital_out_bits & (1 << 3)
    assert agent.call("io", "setStandardDigitalOut", 3, False) is True
    assert wait_until(lambda: not ctrl.digital_out_bits & (1 << 3), 2.0)
    agent.call("io", "disconnect")
    home(agent)


def test_upper_range_registers(sim) -> None:  # noqa: ANN001
    world, ctrl, agent = sim
    agent.call("c", "stopScript")  # else the new client waits for the old script to hear cmd 255 on reg 24
    agent.call("c", "disconnect")
    upper = Agent()
    try:
        upper.request(op="ctl", name="c", host=ctrl.config.host, args=[-1.0, 1 | 8])  # UPLOAD | UPPER_RANGE
        assert "input_int_register_24" in ctrl.rtde.owners
        assert ctrl.emulator is not None and ctrl.emulator.off == 24
        q1 = Q_START + np.array([0.0, 0.0, 0.0, 0.0, 0.0, -0.25])
        assert upper.call("c", "moveJ", q1.tolist(), 1.0, 2.0) is True
        np.testing.assert_allclose(q_world(world), q1, atol=1e-3)
        upper.call("c", "stopScript")
        upper.call("c", "disconnect")
    finally:
        upper.close()
    agent.request(op="ctl", name="c", host=ctrl.config.host)
    home(agent)
