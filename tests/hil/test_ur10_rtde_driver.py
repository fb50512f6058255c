"""pdlor's real UR10 driver (Ur10RtdeArm over ur_rtde) against the simulated controller,
started as its own process (``pdlor sim ur10``) on a random loopback address, as a real robot
would be reached. The driver cannot share a process with the controller: ur_rtde's
constructors hold the GIL while they wait for the controller's answers."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from pdlor.drivers.base import RobotMode, SafetyMode
from pdlor.drivers.ur10_rtde import Ur10RtdeArm, Ur10RtdeConfig
from pdlor.errors import LifecycleError, LimitViolation, NotConnectedError, PdlorError, SafetyStop
from pdlor.geometry import Pose

pytestmark = [pytest.mark.hil, pytest.mark.slow]

Q_HOME = np.array([-2.9586, -1.8456, 2.1917, -1.9169, -1.5708, -1.3878])


def start_sim(extra: list[str] | None = None) -> tuple[subprocess.Popen, str]:
    """The simulated controller on a random loopback host. Its log (INFO: programs started and
    stopped, the watchdog's trips with their gap) is kept in ``p.log_path``, printed by the
    ``arm`` fixture, so a failure shows where to look."""
    for _ in range(10):
        host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(2, 254)}"
        fd, log_path = tempfile.mkstemp(prefix="pdlor_simur10_", suffix=".log")
        with os.fdopen(fd, "w") as log:
            p = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "sim", "ur10", "--host", host,
                                  "--unlock-delay-s", "0.3", "--log-level", "INFO", *(extra or [])],
                                 stdout=subprocess.PIPE, stderr=log, text=True)
        p.log_path = log_path  # type: ignore[attr-defined]
        assert p.stdout is not None
        line = p.stdout.readline()
        if line.startswith("pdlor sim ur10: URControl"):
            return p, host
        p.wait(5)
    raise RuntimeError("could not start the simulated controller")


def stop_sim(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5)


@pytest.fixture(scope="module")
def sim():  # noqa: ANN201
    p, host = start_sim()
    yield p, host
    stop_sim(p)


@pytest.fixture
def arm(sim):  # noqa: ANN001, ANN201
    p, host = sim
    print(f"simulated controller's log: {p.log_path}")
    # This VM stalls single processes for over 100 ms: as the HIL configs, a 0.5 s stale limit
    # and a 2 Hz RTDE watchdog (at the default 10 Hz a clean-clone run read a speedJ back at
    # 0 rad/s after 0.4 s, most likely the watchdog after a stall; the simulator's log is not
    # kept). The watchdog's own test below runs at 10 Hz.
    a = Ur10RtdeArm(Ur10RtdeConfig(host=host, max_stale_s=0.5, watchdog_min_frequency_hz=2.0))
    yield a
    a.shutdown()


def wait_still(arm: Ur10RtdeArm, timeout_s: float = 6.0) -> None:
    time.sleep(0.05)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if np.max(np.abs(arm.read().dq_rad_s)) < 1e-3:
            return
        time.sleep(0.02)
    raise AssertionError("arm did not come to rest")


def test_lifecycle_read_and_command_gating(arm: Ur10RtdeArm) -> None:
    with pytest.raises(LifecycleError):
        arm.read()
    arm.configure()
    st = arm.read()
    assert st.robot_mode is RobotMode.RUNNING and st.safety_mode is SafetyMode.NORMAL
    assert st.q_rad.shape == (6,) and st.tcp_pose_b.frame == "base" and st.tcp_pose_b.child == "tool0"
    from pdlor.kinematics import UR10Kinematics

    np.testing.assert_allclose(st.tcp_pose_b.matrix(), UR10Kinematics().fk(st.q_rad, "tool0"), atol=1e-5)
    with pytest.raises(LifecycleError):
        arm.servo_joint(st.q_rad)  # INACTIVE: commands refused
    arm.activate()
    with pytest.raises(LimitViolation):
        arm.servo_joint(np.full(6, np.nan))
    with pytest.raises(LimitViolation):
        arm.move_joint(st.q_rad, speed_rad_s=10.0)
    arm.deactivate()
    assert arm.read().q_rad.shape == (6,)


def reading_for(arm: Ur10RtdeArm, seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        arm.read()
        time.sleep(0.01)


def test_move_joint_move_pose_and_stop(arm: Ur10RtdeArm) -> None:
    arm.activate()
    arm.move_joint(Q_HOME, 1.0, 2.0)
    wait_still(arm)
    q1 = Q_HOME + np.array([0.15, -0.1, 0.1, 0.0, 0.1, 0.2])
    arm.move_joint(q1, 1.0, 1.4)  # asynchronous: returns at once
    assert np.max(np.abs(arm.read().q_rad - q1)) > 0.05
    wait_still(arm)
    np.testing.assert_allclose(arm.read().q_rad, q1, atol=1e-3)
    T = arm.read().tcp_pose_b.matrix()
    T[:3, 3] += [0.03, -0.02, 0.05]
    arm.move_pose(Pose.from_matrix(T, "base", "tool0"), 0.1, 0.5)
    wait_still(arm)
    np.testing.assert_allclose(arm.read().tcp_pose_b.position_m, T[:3, 3], atol=1e-3)
    with pytest.raises(LimitViolation):
        T2 = T.copy()
        T2[:3, 3] = [3.0, 0.0, 0.0]
        arm.move_pose(Pose.from_matrix(T2, "base", "tool0"))
    arm.speed_joint(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]), 1.0)
    reading_for(arm, 0.4)  # as a control loop does (the reads feed the controller's watchdog)
    assert abs(arm.read().dq_rad_s[0] - 0.2) < 0.02
    arm.stop(3.0)
    wait_still(arm)


def test_servo_joint_at_500hz(arm: Ur10RtdeArm) -> None:
    arm.activate()
    arm.move_joint(Q_HOME, 1.0, 2.0)
    wait_still(arm)
    period = 0.002
    t_next = time.perf_counter()
    target = Q_HOME.copy()
    for i in range(500):
        target = Q_HOME + np.array([0.1, 0, 0, 0, 0, 0.1]) * np.sin(np.pi * i / 500)
        arm.servo_joint(target)
        t_next += period
        while time.perf_counter() < t_next:
            pass
    arm.servo_joint(target)
    time.sleep(0.5)
    np.testing.assert_allclose(arm.read().q_rad, target, atol=2e-3)
    arm.stop()


def test_protective_stop_raises_safety_stop_then_recovers(arm: Ur10RtdeArm) -> None:
    arm.activate()
    # The controller runs in another process; ask it for a protective stop (as a collision
    # would cause) through ur_rtde's triggerProtectiveStop on the driver's own control link.
    arm._ctl.triggerProtectiveStop()
    t_end = time.monotonic() + 2.0
    while arm.read().safety_mode is not SafetyMode.PROTECTIVE_STOP and time.monotonic() < t_end:
        time.sleep(0.01)
    assert arm.read().safety_mode is SafetyMode.PROTECTIVE_STOP
    with pytest.raises(SafetyStop):
        arm.move_joint(Q_HOME)
    with pytest.raises(SafetyStop):
        arm.servo_joint(Q_HOME)
    time.sleep(0.35)
    arm.recover()
    assert arm.read().safety_mode is SafetyMode.NORMAL
    arm.move_joint(Q_HOME, 1.0, 2.0)
    wait_still(arm)
    np.testing.assert_allclose(arm.read().q_rad, Q_HOME, atol=1e-3)


def _reset_running_in_a_thread(arm: Ur10RtdeArm):  # noqa: ANN202 - (Thread, list of errors)
    """Protective-stop the active arm, wait out the simulator's unlock delay, and start the
    daemon's reset (reset_protective_stop) in a thread; returns once the reset is under way."""
    import threading

    arm.activate()
    arm._ctl.triggerProtectiveStop()
    t_end = time.monotonic() + 2.0
    while arm.read().safety_mode is not SafetyMode.PROTECTIVE_STOP and time.monotonic() < t_end:
        time.sleep(0.01)
    time.sleep(0.35)  # the simulator's unlock delay
    errors: list[BaseException] = []

    def reset() -> None:
        try:
            arm.reset_protective_stop()
        except BaseException as e:  # noqa: BLE001 - reported by the caller
            errors.append(e)

    t = threading.Thread(target=reset, daemon=True)
    t.start()
    t_end = time.monotonic() + 2.0
    while not arm._link_lock.locked() and t.is_alive() and time.monotonic() < t_end:
        pass
    assert arm._link_lock.locked(), "the reset was not seen running"  # (nothing else reads here)
    return t, errors


def test_a_reset_owns_the_control_link_while_it_runs(arm: Ur10RtdeArm) -> None:
    """The daemon's loop may ask for a stop (a device fault) or a protective stop while its
    reset thread recovers the arm; ur_rtde's interface is not thread-safe, so neither calls
    into the link then: both say a reset owns it, and the reset completes."""
    t, errors = _reset_running_in_a_thread(arm)
    with pytest.raises(NotConnectedError, match="a reset owns the control link"):
        arm.stop()
    with pytest.raises(NotConnectedError, match="a reset owns the control link"):
        arm.protective_stop("device fault meanwhile")
    arm.read()  # reads go on (they keep off the control link)
    t.join(15.0)
    assert not t.is_alive() and not errors, errors
    assert arm.read().safety_mode is SafetyMode.NORMAL
    arm.stop()  # the link is the caller's again
    arm.move_joint(Q_HOME, 1.0, 2.0)
    wait_still(arm)
    np.testing.assert_allclose(arm.read().q_rad, Q_HOME, atol=1e-3)


def test_shutdown_waits_for_a_running_reset(arm: Ur10RtdeArm) -> None:
    """A daemon stopping while its reset thread recovers the arm: shutdown waits for the reset
    to let go of the link instead of disconnecting it under the other thread."""
    t, errors = _reset_running_in_a_thread(arm)
    arm.shutdown()
    t.join(5.0)
    assert not t.is_alive()
    assert not errors, errors  # the reset ran to its end on a link nobody closed under it


def test_dead_controller_raises_not_connected() -> None:
    p, host = start_sim()
    arm = Ur10RtdeArm(Ur10RtdeConfig(host=host))
    try:
        arm.activate()
        arm.read()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(5)
        t_end = time.monotonic() + 5.0
        with pytest.raises(NotConnectedError):
            while time.monotonic() < t_end:
                arm.read()
                arm.servo_joint(Q_HOME)
                time.sleep(0.01)
    finally:
        arm.shutdown()
        stop_sim(p)
    arm2 = Ur10RtdeArm(Ur10RtdeConfig(host=host))
    with pytest.raises(NotConnectedError):
        arm2.configure()  # nobody listens there any more


@pytest.mark.parametrize("watchdog_hz", [10.0, 0.0])
def test_a_driver_that_goes_quiet_stops_the_arm_through_the_controllers_watchdog(sim, watchdog_hz) -> None:
    """The driver's process hangs (or dies) in the middle of a speedJ: no more reads, no more
    commands. With the watchdog (the default, 10 Hz) the controller stops the script and the
    arm within a fraction of a second; without it the arm goes on turning, as a real UR does."""
    import rtde_receive

    _, host = sim
    arm = Ur10RtdeArm(Ur10RtdeConfig(host=host, watchdog_min_frequency_hz=watchdog_hz, max_stale_s=0.5))
    watcher = rtde_receive.RTDEReceiveInterface(host, 100.0)
    try:
        arm.activate()
        arm.move_joint(Q_HOME, 1.0, 2.0)
        wait_still(arm)
        reading_for(arm, 0.3)  # reads alone keep the script alive
        assert arm._ctl.isProgramRunning()
        arm.speed_joint(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.2]), 2.0)
        time.sleep(0.8)  # the driver goes quiet
        dq5 = watcher.getActualQd()[5]
        if watchdog_hz > 0.0:
            assert abs(dq5) < 0.01, f"the arm still turns at {dq5:.3f} rad/s"
            assert not arm._ctl.isProgramRunning()
            with pytest.raises(NotConnectedError, match="not running"):
                arm.servo_joint(Q_HOME)
            # The daemon's reset brings the script back (it did nothing: no protective stop,
            # so every later command failed until the daemon was restarted)
            arm.reset_protective_stop()
            assert arm._ctl.isProgramRunning()
            reading_for(arm, 0.2)  # re-arms the watchdog
            arm.move_joint(Q_HOME, 1.0, 2.0)
            wait_still(arm)
        else:
            assert abs(dq5 - 0.2) < 0.02
            arm.stop(4.0)
            wait_still(arm)
    finally:
        watcher.disconnect()
        arm.shutdown()


def test_the_state_carries_the_controllers_target_q(arm: Ur10RtdeArm) -> None:
    """target_q_rad was never filled: the pipeline's restart after a protective stop fell back
    to the measured, load-sagged joints on the real UR."""
    arm.activate()
    st = arm.read()
    assert st.target_q_rad is not None and st.target_q_rad.shape == (6,)
    assert np.max(np.abs(st.target_q_rad - st.q_rad)) < 0.01
    arm.deactivate()


def test_a_failed_activate_releases_the_control_link(sim) -> None:
    """setTcp refused: the driver stayed INACTIVE holding a live control link (and its input
    registers), and the next activate was refused ("registers already in use")."""
    import dataclasses

    _, host = sim
    cfg = Ur10RtdeConfig(host=host, max_stale_s=0.5)
    arm = Ur10RtdeArm(dataclasses.replace(cfg))
    object.__setattr__(arm.config, "tcp_offset", (12.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # past the config's check
    try:
        with pytest.raises(NotConnectedError, match="setTcp"):
            arm.activate()
        assert arm._ctl is None  # noqa: SLF001
        object.__setattr__(arm.config, "tcp_offset", (0.0, 0.0, 0.1, 0.0, 0.0, 0.0))
        arm.activate()
        assert arm.read().robot_mode == RobotMode.RUNNING
    finally:
        arm.shutdown()


def test_a_stalled_controller_is_a_timeout_not_a_frozen_state() -> None:
    """ur_rtde notices a silent controller after 2.5 s, and its getters return the last state
    meanwhile: the control loop acted on a frozen arm for 2.5 s. read() now raises
    DeviceTimeoutError after max_stale_s, and reads again once the state moves."""
    from pdlor.errors import DeviceTimeoutError

    p, host = start_sim()
    arm = Ur10RtdeArm(Ur10RtdeConfig(host=host, max_stale_s=0.1))
    try:
        arm.configure()  # the receive link alone: reads work from INACTIVE
        reading_for(arm, 0.2)
        os.kill(p.pid, signal.SIGSTOP)  # the controller stalls (or the link)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="no new RTDE state"):
            while time.monotonic() - t0 < 2.0:
                arm.read()
                time.sleep(0.005)
        assert time.monotonic() - t0 < 1.0
        os.kill(p.pid, signal.SIGCONT)
        t1 = time.monotonic()
        while True:
            try:
                st = arm.read()
                break
            except DeviceTimeoutError:
                assert time.monotonic() - t1 < 2.0, "reads did not come back"
                time.sleep(0.01)
        assert st.robot_mode is not None
    finally:
        os.kill(p.pid, signal.SIGCONT)
        stop_sim(p)
        arm.shutdown()


def test_the_reset_reconnects_to_a_restarted_controller() -> None:
    """The controller dies and comes back: ur_rtde does not reconnect by itself, and the
    driver kept its dead interfaces (a daemon had to be restarted). The daemon's reset
    (reset_protective_stop) now builds them anew; while the controller is still gone it says
    so."""
    p, host = start_sim()
    arm = Ur10RtdeArm(Ur10RtdeConfig(host=host, max_stale_s=0.5))
    try:
        arm.activate()
        reading_for(arm, 0.2)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(5)
        t0 = time.monotonic()
        with pytest.raises(NotConnectedError):
            while time.monotonic() - t0 < 5.0:
                arm.read()
                time.sleep(0.01)
        with pytest.raises(NotConnectedError):
            arm.reset_protective_stop()  # nothing there yet
        p2 = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "sim", "ur10", "--host", host,
                               "--unlock-delay-s", "0.3"], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
        try:
            assert p2.stdout is not None and p2.stdout.readline().startswith("pdlor sim ur10: URControl")
            arm.reset_protective_stop()
            assert arm.read().robot_mode == RobotMode.RUNNING
            arm.move_joint(Q_HOME, 1.0, 2.0)
            wait_still(arm)
            assert np.allclose(arm.read().q_rad, Q_HOME, atol=2e-3)
        finally:
            stop_sim(p2)  # first: a failing shutdown must not leave a controller running
            arm.shutdown()
    finally:
        stop_sim(p)
        arm.shutdown()


def test_the_reset_after_a_controller_restart_while_the_loop_reads() -> None:
    """The daemon's loop reads at 500 Hz while its reset thread reconnects. A read used to
    arm the new control link's watchdog (setWatchdog) while the reset thread's setTcp waited
    for the controller on the same link; ur_rtde's interface is not thread-safe, and the reset
    hung in setTcp for good (the daemon never acknowledged it; about one restart in three).
    Reads keep off the control link for the whole reset now. Three restarts, a reader at
    2 kHz."""
    import threading

    p, host = start_sim()
    arm = Ur10RtdeArm(Ur10RtdeConfig(host=host, max_stale_s=0.5))
    stop = threading.Event()
    reads = {"ok": 0, "failed": 0}

    def loop() -> None:
        while not stop.is_set():
            try:
                arm.read()
                reads["ok"] += 1
            except PdlorError:
                reads["failed"] += 1
            time.sleep(0.0005)

    procs = [p]
    reader = threading.Thread(target=loop, daemon=True)
    try:
        arm.activate()
        reading_for(arm, 0.2)
        reader.start()
        for cycle in range(3):
            os.kill(procs[-1].pid, signal.SIGKILL)
            procs[-1].wait(5)
            p2 = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "sim", "ur10", "--host", host,
                                   "--unlock-delay-s", "0.3"], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
            procs.append(p2)
            assert p2.stdout is not None and p2.stdout.readline().startswith("pdlor sim ur10: URControl")
            done = threading.Event()
            errors: list[BaseException] = []

            def reset(done: threading.Event = done, errors: list[BaseException] = errors) -> None:
                try:
                    arm.reset_protective_stop()
                except BaseException as e:  # noqa: BLE001 - reported below
                    errors.append(e)
                done.set()

            threading.Thread(target=reset, daemon=True).start()
            assert done.wait(15.0), f"the reset hung (restart {cycle + 1})"
            assert not errors, errors
            n, kicks = reads["ok"], arm.watchdog_kicks
            time.sleep(0.3)
            assert reads["ok"] > n  # the loop reads the new controller
            assert arm.watchdog_kicks > kicks  # and its reads guard the new control script again
        arm.move_joint(Q_HOME, 1.0, 2.0)
        wait_still(arm)
        assert np.allclose(arm.read().q_rad, Q_HOME, atol=2e-3)
    finally:
        stop.set()
        reader.join(2.0)
        for q in reversed(procs):
            stop_sim(q)
        arm.shutdown()


def test_watchdog_setting_is_checked() -> None:
    from pdlor.errors import ConfigError

    for bad in (-1.0, float("nan"), 600.0):
        with pytest.raises(ConfigError, match="watchdog_min_frequency_hz"):
            Ur10RtdeConfig(watchdog_min_frequency_hz=bad)
    for bad in (-1.0, float("nan"), 0.001):
        with pytest.raises(ConfigError, match="max_stale_s"):
            Ur10RtdeConfig(max_stale_s=bad)
