"""AtiCanForceTorque against the simulated NETCANOEM board on python-can's in-process
``virtual`` bus: start-up, conversion, status bits, junk frames, timeouts."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from pdlor.drivers import ati_can_codec as codec
from pdlor.drivers.ati_can import AtiCanConfig, AtiCanForceTorque, AtiGaugeSaturated, AtiSensorFault
from pdlor.errors import ConfigError, DeviceTimeoutError, LifecycleError, ProtocolError
from pdlor.sim_hardware.ati_sim import SimAtiNetCanOem, SimCalibration

LOAD = np.array([12.0, -7.5, -30.0, 0.4, -0.25, 0.12])  # N, N*m in ft_sensor
# Generous deadlines so a loaded CI machine never turns a slow poll into a failure; the tests
# about deadlines set their own.
GENEROUS = {"read_timeout_s": 0.5, "startup_step_timeout_s": 1.0}


def cfg(**kw) -> AtiCanConfig:
    return AtiCanConfig(**{**GENEROUS, **kw})


class Cell:
    """Wrench the simulated sensor feels (settable by the test)."""

    def __init__(self) -> None:
        self.w = np.zeros(6)

    def __call__(self) -> np.ndarray:
        return self.w


@pytest.fixture
def rig(request):
    """(sim, make_driver, cell). Each test gets its own virtual channel."""
    channel = f"ati-{uuid.uuid4().hex}"
    buses = []

    def bus(**kw):
        b = can.Bus(interface="virtual", channel=channel, ignore_config=True, **kw)
        buses.append(b)
        return b

    cell = Cell()
    kwargs = getattr(request, "param", {})
    sim = SimAtiNetCanOem(bus(), cell, **kwargs).start()
    drivers = []

    def make(config: AtiCanConfig | None = None, **bus_kw) -> AtiCanForceTorque:
        d = AtiCanForceTorque(config or cfg(), bus=bus(**bus_kw))
        drivers.append(d)
        return d

    make.bus = bus
    yield sim, make, cell
    for d in drivers:
        d.shutdown()
    sim.stop()
    for b in buses:
        b.shutdown()


def one_count_tolerance(driver: AtiCanForceTorque) -> np.ndarray:
    """Per-axis error allowed by one gauge count of rounding on every gauge."""
    return np.abs(driver.matrix_si).sum(axis=1)


def test_startup_reads_calibration_and_recovers_known_wrench(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    cal = d.calibration
    assert cal.serial == "FT45123" and cal.firmware == (3, 8, 1) and cal.slot == 0
    assert cal.counts_per_force == 1_000_000 and cal.force_unit.name == "N" and cal.torque_unit.name == "N-m"
    np.testing.assert_array_equal(cal.matrix, sim.calibrations[0].matrix)
    d.zero()
    cell.w = LOAD.copy()
    w = d.read()
    assert w.frame == "ft_sensor"
    err = np.abs(w.as_array() - LOAD)
    assert np.all(err <= one_count_tolerance(d)), (err, one_count_tolerance(d))
    # without the bias the gauge offset of the board shows up as a wrench
    assert np.abs(d.matrix_si @ sim.gauge_offset_counts).max() > 10 * one_count_tolerance(d).max()


@pytest.mark.parametrize("rig", [{"calibrations": {0: SimCalibration.mini45_like(
    seed=3, force_unit_code=1, torque_unit_code=1, counts_per_force=4_000_000, counts_per_torque=250_000)}}],
    indirect=True)
def test_imperial_calibration_converted_to_si(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    assert d.calibration.force_unit.name == "lbf" and d.calibration.torque_unit.name == "lbf-in"
    assert (d.calibration.counts_per_force, d.calibration.counts_per_torque) == (4_000_000, 250_000)
    d.zero()
    cell.w = LOAD.copy()
    err = np.abs(d.read().as_array() - LOAD)
    assert np.all(err <= one_count_tolerance(d))


@pytest.mark.parametrize("rig", [{"calibrations": {0: SimCalibration.mini45_like(0),
                                                   3: SimCalibration.mini45_like(7, torque_unit_code=4)}}],
                         indirect=True)
def test_selects_configured_slot_and_empty_slot_reports_bad_calibration(rig):
    sim, make, cell = rig
    d = make(cfg(calibration_slot=3))
    d.configure()
    assert sim.slot == 3 and d.calibration.torque_unit.name == "N-mm"
    np.testing.assert_array_equal(d.calibration.matrix, sim.calibrations[3].matrix)
    d.shutdown()
    bad = make(cfg(calibration_slot=5))  # nothing stored in slot 5
    with pytest.raises(ProtocolError, match="slot 5 is invalid"):  # the board sends zeros
        bad.configure()


@pytest.mark.parametrize("rig", [{"firmware": (3, 6, 0)}], indirect=True)
def test_old_firmware_uses_1e6_and_needs_configured_units(rig):
    sim, make, cell = rig
    with pytest.raises(ConfigError, match="legacy_force_unit_code"):
        make().configure()
    d = make(cfg(legacy_force_unit_code=2, legacy_torque_unit_code=3))
    d.configure()
    assert not d.calibration.counts_per_unit_from_sensor
    assert d.calibration.counts_per_force == codec.LEGACY_COUNTS_PER_UNIT
    d.zero()
    cell.w = LOAD.copy()
    assert np.all(np.abs(d.read().as_array() - LOAD) <= one_count_tolerance(d))


def test_unknown_unit_code_is_refused(rig):
    sim, make, cell = rig
    sim.calibrations[0].force_unit_code = 9
    with pytest.raises(ProtocolError, match="unknown ATI force unit code 9"):
        make().configure()


@pytest.mark.parametrize("bit", [codec.Status.SUPPLY_LOW, codec.Status.BAD_ACTIVE_CALIBRATION,
                                 codec.Status.TEMPERATURE_HIGH, codec.Status.EEPROM_FAILURE])
def test_critical_status_bits_raise_on_every_sample(rig, bit):
    sim, make, cell = rig
    d = make()
    d.configure()
    d.read()
    sim.status_bits = int(bit)
    for _ in range(3):
        with pytest.raises(AtiSensorFault) as ei:
            d.read()
        assert ei.value.status & bit and ei.value.status & codec.Status.ANY_ERROR
        assert bit.name in str(ei.value)
    sim.status_bits = 0
    d.read()
    assert d.faults == 3


def test_warning_bits_are_recorded_not_raised(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    sim.status_bits = int(codec.Status.WATCHDOG_RESET)
    d.read()
    assert d.last_status & codec.Status.WATCHDOG_RESET and d.status_warnings == 1


def test_status_fault_at_startup_names_the_bit(rig):
    sim, make, cell = rig
    sim.status_bits = int(codec.Status.SUPPLY_HIGH)
    with pytest.raises(AtiSensorFault, match="SUPPLY_HIGH"):
        make().configure()


def test_saturated_gauge_raises(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    sim.force_gauge(2, codec.GAUGE_MAX)
    with pytest.raises(AtiGaugeSaturated) as ei:
        d.read()
    assert ei.value.gauges == (2,)
    sim.force_gauge(2, None)
    d.read()
    cell.w = np.array([0, 0, 2000.0, 0, 0, 0])  # far beyond a Mini45's range: gauges clip
    with pytest.raises(AtiGaugeSaturated):
        d.read()


def test_wrong_length_and_unknown_id_frames_are_counted_and_ignored(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    d.zero()
    cell.w = LOAD.copy()
    sim.inject_before_answer([(0x200, bytes(3)), (0x201, bytes(8)), (0x123, b"\x01\x02"), (0x20A, b""),
                              (0x7FF, bytes(8))])
    w = d.read()
    assert np.all(np.abs(w.as_array() - LOAD) <= one_count_tolerance(d))
    assert d.frames_wrong_length == 2
    assert d.frames_unknown_id == 3  # foreign 0x123, unused opcode 0xA, foreign 0x7FF


def test_sensor_that_stops_answering_raises_within_timeout(rig):
    sim, make, cell = rig
    d = make(cfg(read_timeout_s=0.010))  # the default deadline
    d.configure()  # (start-up steps keep their generous deadline)
    sim.silent = True
    t0 = time.perf_counter()
    with pytest.raises(DeviceTimeoutError, match="10 ms"):
        d.read()
    elapsed = time.perf_counter() - t0
    assert 0.009 <= elapsed < 1.0  # waited its 10 ms deadline, did not hang
    assert isinstance(DeviceTimeoutError("x"), TimeoutError)
    assert d.timeouts == 1
    sim.silent = False
    for _ in range(20):  # it answers again (retry: a loaded machine may miss 10 ms once)
        try:
            d.read()
            break
        except DeviceTimeoutError:
            time.sleep(0.01)
    else:
        pytest.fail("driver did not recover after the sensor answered again")


def test_dropped_and_late_answers_do_not_poison_later_samples(rig):
    sim, make, cell = rig
    d = make(cfg(read_timeout_s=0.1))
    d.configure()
    d.zero()
    sim.drop_answers(1)
    with pytest.raises(DeviceTimeoutError):
        d.read()
    sim.answer_delay_s = 0.3  # answers arrive after the 100 ms deadline
    with pytest.raises(DeviceTimeoutError):
        d.read()
    sim.answer_delay_s = 0.0
    time.sleep(0.4)  # the late pair is now queued at the driver
    cell.w = LOAD.copy()
    w = d.read()  # must not return the stale (unloaded) late answer
    assert np.all(np.abs(w.as_array() - LOAD) <= one_count_tolerance(d))
    assert d.frames_unexpected == 2


def test_startup_step_timeout_names_the_step(rig):
    sim, make, cell = rig
    sim.silent = True
    with pytest.raises(DeviceTimeoutError, match="set active calibration"):
        make(cfg(startup_step_timeout_s=0.02)).configure()


def test_own_frames_are_not_mistaken_for_answers(rig):
    """With receive_own_messages the interface echoes our requests (is_rx False); the
    calibration request is byte-identical to its echo, so it must be skipped."""
    sim, make, cell = rig
    sim.silent = True
    d = make(cfg(startup_step_timeout_s=0.02), receive_own_messages=True)
    with pytest.raises(DeviceTimeoutError, match="set active calibration"):
        d.configure()
    sim.silent = False
    d2 = make(receive_own_messages=True)
    d2.configure()
    d2.read()


def test_base_id_and_bitrate_change_apply_after_power_cycle(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    d.write_base_id(0x21)
    d.write_bitrate(1_000_000)
    assert sim.pending_base_id == 0x21 and sim.pending_bitrate == 1_000_000
    d.read()  # still on 0x20 until power-up
    sim.power_cycle()
    assert sim.base_id == 0x21 and sim.bitrate == 1_000_000
    with pytest.raises(DeviceTimeoutError):
        d.read()
    d21 = make(cfg(base_id=0x21))
    d21.configure()
    d21.read()


@pytest.mark.parametrize("rig", [{"calibrations": {0: SimCalibration.mini45_like(0),
                                                   2: SimCalibration.mini45_like(2)}}], indirect=True)
def test_reset_is_silent_and_restart_reselects_slot(rig):
    sim, make, cell = rig
    d = make(cfg(calibration_slot=2))
    d.configure()
    d.reset_and_restart()
    assert sim.resets == 1 and sim.slot == 2
    d.read()
    assert d.read_diagnostic_adc(2) == 25000


def test_zero_averages_noisy_samples(rig):
    sim, make, cell = rig
    sim.noise_counts_std = 3.0
    d = make(cfg(bias_samples=64))
    d.configure()
    d.zero()
    np.testing.assert_allclose(d.bias_counts, sim.gauge_offset_counts, atol=2.0)


def test_lifecycle_gating(rig):
    sim, make, cell = rig
    d = make()
    with pytest.raises(LifecycleError):
        d.read()
    d.activate()
    d.read()
    d.shutdown()
    with pytest.raises(LifecycleError):
        d.read()


def test_config_validation():
    with pytest.raises(ConfigError):
        AtiCanConfig(base_id=0x80)
    with pytest.raises(ConfigError):
        AtiCanConfig(read_timeout_s=0.0)
    with pytest.raises(ConfigError):
        AtiCanConfig(calibration_slot=16)


def test_config_from_toml_mapping():
    from pdlor.config import from_mapping

    cfg = from_mapping(AtiCanConfig, {"interface": "pdlor_zenoh", "channel": "ati0", "base_id": 0x21,
                                      "bus_options": {"connect": ["tcp/127.0.0.1:7450"]}})
    assert cfg.base_id == 0x21 and cfg.bus_options["connect"] == ["tcp/127.0.0.1:7450"]
    with pytest.raises(ConfigError, match="read_timeout"):
        from_mapping(AtiCanConfig, {"read_timeout": 0.01})


EXACT = {"gauge_offset_counts": np.zeros(6), "noise_counts_std": 0.0}
"""A board without gauge offsets or noise: the reading is the source's wrench."""


class Counting:
    """Wrench source whose Fx is the number of samples the board has taken (N)."""

    def __init__(self) -> None:
        self.k = 0

    def __call__(self) -> np.ndarray:
        self.k += 1
        return np.array([float(self.k), 0.0, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("rig", [EXACT], indirect=True)
def test_a_sensor_that_answers_late_every_time_never_yields_an_earlier_polls_sample(rig):
    """Answers come 15 ms after each request, the deadline is 10 ms. Without bookkeeping
    every late pair is taken as the next poll's answer and the samples fall further behind
    (245 polls after 3 s); here a sample, when one comes, is the answer to the latest poll."""
    sim, make, _ = rig
    counting = Counting()
    sim.wrench_source = counting
    d = make(cfg(read_timeout_s=0.010))
    d.configure()
    sim.answer_delay_s = 0.015
    ok = 0
    for _ in range(40):
        try:
            w = d.read()
        except DeviceTimeoutError:
            continue
        ok += 1
        sent = d.polls + d.timeouts  # Read SG requests sent so far, the start-up's included
        assert w.force_n[0] == pytest.approx(sent, abs=0.5), "a sample answered an earlier poll"
    assert d.timeouts > 20  # the sensor is too slow for the deadline: it says so
    assert d.late_answers >= d.timeouts - 2 - ok  # late pairs were recognised and discarded
    sim.answer_delay_s = 0.0
    w = d.read()  # back in time: the next read is the fresh sample
    assert w.force_n[0] == pytest.approx(d.polls + d.timeouts, abs=0.5)


@pytest.mark.parametrize("rig", [EXACT], indirect=True)
def test_a_lost_answer_costs_one_timeout_not_a_chain_of_them(rig):
    sim, make, _ = rig
    counting = Counting()
    sim.wrench_source = counting
    d = make(cfg(read_timeout_s=0.05))
    d.configure()
    sim.drop_answers(1)
    with pytest.raises(DeviceTimeoutError):
        d.read()
    for _ in range(5):  # every later answer is taken for what it is
        w = d.read()
        assert w.force_n[0] == pytest.approx(d.polls + d.timeouts, abs=0.5)
    assert d.timeouts == 1 and d.late_answers == 0


def test_the_simulated_board_survives_a_non_finite_wrench_and_answers_again(rig):
    sim, make, cell = rig
    d = make(cfg(read_timeout_s=0.05))
    d.configure()
    cell.w = np.array([np.nan, 0, 0, 0, 0, 0])
    with pytest.raises(DeviceTimeoutError):
        d.read()  # the board cannot sample a NaN: no answer, logged and counted
    assert sim.handler_errors == 1
    cell.w = LOAD.copy()
    d.zero()
    cell.w = np.zeros(6)
    assert np.all(np.abs(d.read().as_array() + LOAD) <= one_count_tolerance(d))
    assert d.read_diagnostic_adc(0) >= 0  # other opcodes too


def test_the_simulated_board_refuses_gauge_values_a_16_bit_gauge_cannot_read(rig):
    from pdlor.errors import LimitViolation

    sim, _, _ = rig
    for bad in (40000, -40000, 1.5, True):
        with pytest.raises(LimitViolation):
            sim.force_gauge(0, bad)
    with pytest.raises(LimitViolation):
        sim.force_gauge(6, 0)
    sim.force_gauge(np.int64(1), np.int64(codec.GAUGE_MAX))  # numpy integers are integers


def test_a_bus_closed_under_the_driver_is_a_typed_error(rig):
    from pdlor.errors import NotConnectedError

    sim, make, _ = rig
    bus = make.bus()
    d = AtiCanForceTorque(cfg(), bus=bus)
    d.configure()
    bus.shutdown()
    with pytest.raises(NotConnectedError):
        d.read()


def test_fd_error_and_remote_frames_are_counted_and_ignored(rig):
    sim, make, cell = rig
    d = make()
    d.configure()
    d.zero()
    other = make.bus()
    base = codec.can_id(codec.DEFAULT_BASE_ID, 0)
    other.send(can.Message(arbitration_id=base, data=bytes(8), is_extended_id=False, is_fd=True))
    other.send(can.Message(arbitration_id=base, is_extended_id=False, is_remote_frame=True, dlc=8))
    other.send(can.Message(arbitration_id=base, is_error_frame=True))
    time.sleep(0.05)
    cell.w = LOAD.copy()
    assert np.all(np.abs(d.read().as_array() - LOAD) <= one_count_tolerance(d))
    assert d.frames_other == 3


def test_a_timeout_with_rejected_answers_says_so(rig):
    sim, make, cell = rig
    d = make(cfg(read_timeout_s=0.05))
    d.configure()
    sim.answers_reversed = True  # second half first: the first half then waits for ever
    with pytest.raises(DeviceTimeoutError, match="came but were rejected"):
        d.read()
    sim.answers_reversed = False
    sim.silent = True
    with pytest.raises(DeviceTimeoutError, match="sensor powered"):
        d.read()


def test_integer_settings_must_be_integers():
    for kw in ({"base_id": 32.0}, {"base_id": -1.5}, {"calibration_slot": 1.5}, {"bias_samples": 2.5},
               {"read_timeout_s": float("inf")}, {"read_timeout_s": "0.1"}, {"base_id": True}):
        with pytest.raises(ConfigError):
            AtiCanConfig(**kw)


def test_maintenance_arguments_are_never_truncated(rig):
    from pdlor.errors import LimitViolation

    sim, make, _ = rig
    d = make()
    d.configure()
    for call, arg in ((d.write_base_id, 1.5), (d.read_diagnostic_adc, 1.9), (d.write_bitrate, 0),
                      (d.write_bitrate, 1_000_000.0)):
        with pytest.raises(LimitViolation):
            call(arg)
    assert sim.pending_base_id is None


@pytest.mark.parametrize("rig", [{"calibrations": {0: SimCalibration.mini45_like(0),
                                                   2: SimCalibration.mini45_like(2)}}], indirect=True)
def test_after_a_silence_the_configured_slot_is_selected_again(rig):
    """A power glitch: the board goes silent, reboots on slot 0 (the slot is not stored) and
    answers again. The driver kept reading with slot 2's matrix, wrong by 1.5 N and 60 % on
    Tz, with a clean status word."""
    sim, make, cell = rig
    d = make(cfg(calibration_slot=2))
    d.configure()
    d.zero()
    cell.w = LOAD.copy()
    assert np.all(np.abs(d.read().as_array() - LOAD) <= one_count_tolerance(d))
    sim.silent = True
    with pytest.raises(DeviceTimeoutError):
        d.read()
    sim.power_cycle()
    assert sim.slot == 0
    sim.silent = False
    w = d.read()
    assert sim.slot == 2 and d.slot_reselections == 1
    assert np.all(np.abs(w.as_array() - LOAD) <= one_count_tolerance(d))
    d.read()
    assert d.slot_reselections == 1  # once, after the silence only
