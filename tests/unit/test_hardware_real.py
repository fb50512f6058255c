"""``pdlor.hardware``: the F/T poller the daemon puts between the ATI CAN driver and its control
loop (real driver against the simulated board on python-can's ``virtual`` bus), and the
``[hardware]`` config table."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from pdlor.drivers.ati_can import AtiCanConfig, AtiCanForceTorque, AtiSensorFault
from pdlor.errors import ConfigError, DeviceTimeoutError
from pdlor.hardware import HardwareConfig, PolledForceTorque, build_device_hardware, live_counters
from pdlor.sim_hardware.ati_sim import SimAtiNetCanOem


@pytest.fixture
def board():
    """(sim board, driver) on a fresh virtual channel; the sensor feels ``sim.w``."""
    channel = f"hw-{uuid.uuid4().hex}"
    b_sim = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    b_drv = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    w = np.array([1.0, -2.0, 5.0, 0.1, -0.05, 0.02])
    sim = SimAtiNetCanOem(b_sim, lambda: w, gauge_offset_counts=[0.0] * 6).start()
    drv = AtiCanForceTorque(AtiCanConfig(read_timeout_s=0.05, startup_step_timeout_s=1.0), bus=b_drv)
    yield sim, drv, w
    drv.shutdown()
    sim.stop()
    b_sim.shutdown()
    b_drv.shutdown()


def _wait(pred, timeout_s: float = 3.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_poller_serves_the_newest_sample_and_goes_stale_when_the_board_stops(board) -> None:
    sim, drv, w = board
    ft = PolledForceTorque(drv, rate_hz=500.0, max_stale_s=0.15)
    ft.activate()
    try:
        np.testing.assert_allclose(ft.read().as_array(), w, atol=0.05)  # seeded at activate
        n = ft.polls
        _wait(lambda: ft.polls > n + 20)  # the thread keeps polling
        sim.silent = True
        time.sleep(0.05)
        np.testing.assert_allclose(ft.read().as_array(), w, atol=0.05)  # still fresh enough
        time.sleep(0.3)
        with pytest.raises(DeviceTimeoutError, match="no F/T sample within 150 ms"):
            ft.read()
        assert ft.timeouts > 0
        sim.silent = False
        _wait(lambda: _reads_ok(ft))  # answers again: fresh samples, no error
    finally:
        ft.shutdown()
    assert drv.lifecycle.value == "finalized"


def _reads_ok(ft: PolledForceTorque) -> bool:
    try:
        ft.read()
        return True
    except DeviceTimeoutError:
        return False


def test_a_sensor_fault_seen_by_the_poller_reaches_the_loop(board) -> None:
    sim, drv, _ = board
    ft = PolledForceTorque(drv, rate_hz=500.0, max_stale_s=0.5)
    ft.activate()
    try:
        sim.status_bits = 1 << 2  # a critical status bit
        deadline = time.monotonic() + 3.0
        with pytest.raises(AtiSensorFault):
            while time.monotonic() < deadline:
                ft.read()
                time.sleep(0.005)
    finally:
        ft.shutdown()
    assert live_counters(_Devs(ft))["ft_polls"] == ft.polls


class _Devs:
    def __init__(self, ft: PolledForceTorque) -> None:
        self.ft = ft
        self.camera = None


def test_hardware_table_validates_and_real_builds_without_connecting() -> None:
    with pytest.raises(ConfigError):
        HardwareConfig(ft_max_stale_s=0.0)
    with pytest.raises(ConfigError):
        HardwareConfig(ft_poll_rate_hz=-1.0)
    hw = build_device_hardware("real", HardwareConfig(), camera=False)  # nothing connects yet
    try:
        assert hw.kind == "real" and hw.advance is None and hw.devices.camera is None
        assert isinstance(hw.devices.ft, PolledForceTorque)
        assert hw.devices.arm.lifecycle.value == "unconfigured"
    finally:
        hw.close()


def test_a_failed_first_sample_leaves_the_polled_sensor_ready_to_activate_again() -> None:
    """The inner driver stayed ACTIVE while the wrapper was INACTIVE: the retry of
    activate() was refused ("cannot activate while active"), and so was deactivate()."""
    from pdlor.drivers.base import Lifecycle
    from pdlor.drivers.fake import FakeForceTorque
    from pdlor.errors import NotConnectedError

    inner = FakeForceTorque()
    ft = PolledForceTorque(inner, rate_hz=500.0, max_stale_s=0.05, startup_timeout_s=0.05)
    ft.configure()
    inner.disconnect()  # not answering at activation (cable, power)
    with pytest.raises(NotConnectedError):
        ft.activate()
    assert ft.lifecycle is Lifecycle.INACTIVE and inner.lifecycle is Lifecycle.INACTIVE
    inner.reconnect()
    ft.activate()
    assert ft.lifecycle is Lifecycle.ACTIVE and np.all(np.isfinite(ft.read().as_array()))
    ft.deactivate()
    ft.shutdown()
