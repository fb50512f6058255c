"""The kernel's account of a thread (``pdlor.thread_sched``): the schedstat format, on-CPU time
that follows the thread's own work, run-queue wait beside a busy process on the same CPU."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import threading
import time

import pytest

from pdlor.thread_sched import ThreadSchedClock, parse_schedstat


def test_parse_schedstat_accepts_the_kernel_format_only() -> None:
    assert parse_schedstat(b"26523274 5100845 16\n") == pytest.approx((0.026523274, 0.005100845, 16))
    for bad in (b"", b"1 2", b"1 2 3 4", b"a b c", b"-1 2 3"):
        with pytest.raises(ValueError):
            parse_schedstat(bad)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="schedstat is Linux's")
def test_thread_sched_clock_follows_this_thread_on_cpu_and_a_waiting_thread() -> None:
    c = ThreadSchedClock()
    if not c.available:
        pytest.skip("kernel without schedstat (CONFIG_SCHED_INFO)")
    cpu0, wait0 = c.read()
    t = time.thread_time()
    while time.thread_time() - t < 0.05:  # 50 ms of CPU on this thread
        pass
    cpu1, wait1 = c.read()
    assert cpu1 - cpu0 >= 0.045 and wait1 >= wait0
    # A busy process on the same CPU: this thread, busy too, waits on the run queue while the
    # other runs (the scheduler shares the CPU), and the clock says so.
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        before = os.sched_getaffinity(0)
        hog = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
                                "t = time.monotonic()\nwhile time.monotonic() - t < 1.0: pass"])
        try:
            os.sched_setaffinity(0, {cpu})  # this thread only
            time.sleep(0.2)  # the hog is running
            _, w0 = c.read()
            t = time.monotonic()
            while time.monotonic() - t < 0.3:
                pass
            _, w1 = c.read()
        finally:
            os.sched_setaffinity(0, before)
            hog.wait(timeout=10)
        assert w1 - w0 >= 0.05, f"waited {w1 - w0:.3f} s of 0.3 s beside a busy process"
    snap = c.snapshot()
    assert snap["tid"] == threading.get_native_id() and snap["on_cpu_s"] >= cpu1
    assert isinstance(snap["involuntary_switches"], int) and isinstance(snap["timeslices"], int)
    c.close()
    assert not c.available and all(math.isnan(v) for v in c.read())


def test_cpu_wake_latency_is_validated_and_a_refusal_says_why(tmp_path) -> None:
    from pdlor.thread_sched import CpuWakeLatency

    for bad in (-1, 1.5, True, "0", 3_000_000_000):
        with pytest.raises(ValueError):
            CpuWakeLatency(bad)  # type: ignore[arg-type]
    w = CpuWakeLatency(0, path=str(tmp_path / "missing"))
    assert not w.held and "cannot open" in w.error
    assert w.status() == {"requested_us": 0, "held": False, "error": w.error}
    w.close()  # closing what was never held is fine


def test_cpu_wake_latency_writes_the_request_and_holds_it_while_open(tmp_path) -> None:
    """Against a plain file standing in for the device: the request is the native s32 the
    kernel reads, and the file stays open until close()."""
    from pdlor.thread_sched import CpuWakeLatency

    f = tmp_path / "cpu_dma_latency"
    f.write_bytes(b"")
    w = CpuWakeLatency(25, path=str(f))
    assert w.held and w.error == "" and w.status()["held"] is True
    assert struct.unpack("=i", f.read_bytes()) == (25,)
    w.close()
    assert not w.held


@pytest.mark.skipif(not os.access("/dev/cpu_dma_latency", os.W_OK), reason="needs write access to PM QoS (root)")
def test_cpu_wake_latency_sets_the_kernels_pm_qos_target() -> None:
    """Reading /dev/cpu_dma_latency gives the kernel's current target (the least of all held
    requests): ours while held."""
    from pdlor.thread_sched import CpuWakeLatency

    def target() -> int:
        with open("/dev/cpu_dma_latency", "rb") as fh:
            return struct.unpack("=i", fh.read(4))[0]

    w = CpuWakeLatency(0)
    try:
        assert w.held and target() == 0
    finally:
        w.close()
