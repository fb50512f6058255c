"""The realtime loop's thread and its CPUs, as the kernel sees them (Linux): where the thread's
time went (``schedstat``), and how fast an idle CPU wakes (PM QoS ``/dev/cpu_dma_latency``).

``/proc/self/task/<tid>/schedstat`` holds three numbers for one thread: nanoseconds on a
CPU, nanoseconds waiting on a run queue (runnable, but the scheduler ran another task), and
the number of times it was put on a CPU. The realtime loop reads them at every tick (an
``os.pread`` on a file it keeps open: about 1 us) to tell, for each missed deadline, whether
this kernel's scheduler took the CPU away (run-queue wait: another task of this machine ran;
fixable with CPU isolation or a realtime priority) or not. A tick that came late while the
kernel counted the thread as running the whole time lost its CPU below the kernel: the
hypervisor descheduled the virtual CPU (unless the host reports steal time, a guest kernel
counts that as running), or firmware (SMIs) took it.

Elsewhere (not Linux, or ``/proc`` unreadable) :attr:`ThreadSchedClock.available` is False
and every reading is NaN.

:class:`CpuWakeLatency` asks the kernel to keep every CPU's wake-up latency within a bound
while it is held (the PM QoS interface that ``cyclictest`` uses). At 0 an idle CPU polls
instead of halting, so a thread woken on it (a Zenoh receiver, a client waiting for a state)
runs at once; a virtual machine's halted vCPU wakes only when the hypervisor resumes it (the
figures are in the README's Benchmarks). The price is that idle CPUs keep spinning.
"""

from __future__ import annotations

import math
import os
import struct
import threading

__all__ = ["CpuWakeLatency", "ThreadSchedClock", "parse_schedstat"]

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


def parse_schedstat(text: bytes | str) -> tuple[float, float, int]:
    """``(on_cpu_s, run_queue_wait_s, timeslices)`` from the text of a ``schedstat`` file
    (``"<on-cpu ns> <run-queue ns> <timeslices>"``). Raises ValueError on anything else."""
    parts = text.split()
    if len(parts) != 3:
        raise ValueError(f"schedstat: expected 3 fields, got {text!r}")
    on_cpu, wait, slices = (int(p) for p in parts)
    if on_cpu < 0 or wait < 0 or slices < 0:
        raise ValueError(f"schedstat: negative field in {text!r}")
    return on_cpu * 1e-9, wait * 1e-9, slices


class ThreadSchedClock:
    """The scheduler's account of one thread: create it on that thread (default) or pass a
    native thread id. Keeps the ``schedstat`` file open; :meth:`close` releases it."""

    def __init__(self, tid: int | None = None) -> None:
        self.tid = threading.get_native_id() if tid is None else int(tid)
        self._dir = f"/proc/self/task/{self.tid}"
        self._fd: int | None = None
        try:
            fd = os.open(f"{self._dir}/schedstat", os.O_RDONLY)
        except (OSError, AttributeError):
            return
        try:
            parse_schedstat(os.pread(fd, 128, 0))
        except (OSError, ValueError):
            os.close(fd)
            return
        self._fd = fd

    @property
    def available(self) -> bool:
        return self._fd is not None

    def read(self) -> tuple[float, float]:
        """``(on_cpu_s, run_queue_wait_s)`` since the thread started (NaN, NaN if unavailable)."""
        fd = self._fd
        if fd is None:
            return math.nan, math.nan
        try:
            on_cpu, wait, _ = parse_schedstat(os.pread(fd, 128, 0))
        except (OSError, ValueError):
            return math.nan, math.nan
        return on_cpu, wait

    def snapshot(self) -> dict[str, float | int | None]:
        """Totals for an info reply: on-CPU and run-queue seconds, timeslices, and the voluntary
        and involuntary context switches (``/proc/.../status``); None where unavailable."""
        out: dict[str, float | int | None] = {"tid": self.tid, "on_cpu_s": None, "run_queue_wait_s": None,
                                              "timeslices": None, "voluntary_switches": None,
                                              "involuntary_switches": None}
        fd = self._fd
        if fd is None:
            return out
        try:
            on_cpu, wait, slices = parse_schedstat(os.pread(fd, 128, 0))
            out.update(on_cpu_s=on_cpu, run_queue_wait_s=wait, timeslices=slices)
            with open(f"{self._dir}/status", "rb") as f:
                for line in f:
                    if line.startswith(b"voluntary_ctxt_switches:"):
                        out["voluntary_switches"] = int(line.split()[1])
                    elif line.startswith(b"nonvoluntary_ctxt_switches:"):
                        out["involuntary_switches"] = int(line.split()[1])
        except (OSError, ValueError):
            pass
        return out

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


class CpuWakeLatency:
    """Hold a PM QoS request: every CPU wakes from idle within ``us`` microseconds while this
    object is open (0: idle CPUs poll). Needs write access to ``/dev/cpu_dma_latency``
    (root, or a udev rule); without it :attr:`held` is False and :attr:`error` says why.
    The kernel drops the request when the file is closed: :meth:`close`, or the process's
    exit, whichever comes first."""

    def __init__(self, us: int, path: str = CPU_DMA_LATENCY) -> None:
        if not isinstance(us, int) or isinstance(us, bool) or not 0 <= us <= 2_000_000_000:
            raise ValueError(f"cpu wake latency must be an int in [0, 2e9] us, got {us!r}")
        self.requested_us = us
        self.path = path
        self.error = ""
        self._fd: int | None = None
        try:
            fd = os.open(path, os.O_WRONLY)
        except OSError as e:
            self.error = f"cannot open {path}: {e.strerror or e}"
            return
        try:
            os.write(fd, struct.pack("=i", us))  # the kernel reads a native s32
        except OSError as e:
            os.close(fd)
            self.error = f"cannot write {path}: {e.strerror or e}"
            return
        self._fd = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def status(self) -> dict[str, object]:
        return {"requested_us": self.requested_us, "held": self.held, "error": self.error or None}

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
