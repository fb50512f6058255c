"""The console commands end to end: ``pdlor demo`` and ``pdlor client`` against a daemon."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from pdlor import messages as m

pytestmark = pytest.mark.hil


def _pdlor(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdlor.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_demo_moves_above_the_rack_and_exits_cleanly() -> None:
    r = _pdlor("demo")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "arrived" in out and "daemon stopped (exit 0)" in out
    assert "tcp (tool0 in base)" in out and "wrench_ft" in out
    err_mm = float(out.split("position error ")[1].split(" mm")[0])
    assert err_mm < 1.0


def test_client_cli_info_state_move(rt_daemon) -> None:
    base = ["client", "--robot-id", rt_daemon.robot_id, "--connect", rt_daemon.endpoint]
    r = _pdlor(*base, "info")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["robot_id"] == rt_daemon.robot_id and info["schema_version"] == m.SCHEMA_VERSION
    r = _pdlor(*base, "state")
    assert r.returncode == 0 and "q_rad" in r.stdout and "wrench_ctrl" in r.stdout
    q_before = np.array([float(x) for x in r.stdout.split("q_rad")[1].split("[")[1].split("]")[0].split(",")])
    r = _pdlor(*base, "move", "--delta-joints", "0", "0", "0", "0", "0", "0.05")
    assert r.returncode == 0, r.stderr
    q_after = np.array([float(x) for x in r.stdout.split("q_rad")[1].split("[")[1].split("]")[0].split(",")])
    assert q_after[5] - q_before[5] == pytest.approx(0.05, abs=3e-3)


def test_client_cli_without_daemon_says_so(tcp_port) -> None:
    r = _pdlor("client", "--robot-id", "ghost", "--connect", f"tcp/127.0.0.1:{tcp_port}", "--timeout-s", "1", "info")
    assert r.returncode == 1 and "no pdlor daemon for robot 'ghost'" in r.stderr


def _cpus_of_threads(pid: int) -> dict[int, set[int]]:
    """Thread id -> the CPUs it may run on, as the kernel says (Linux)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = os.sched_getaffinity(int(tid))
        except OSError:
            pass  # ended meanwhile
    return out


_TWO_CPUS = hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) >= 2


@pytest.mark.skipif(not _TWO_CPUS, reason="pinning the loop needs Linux and a second CPU for the other threads")
@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_loop_cpu_runs_the_loop_alone_on_its_cpu(daemon_factory, clock) -> None:
    cpu = min(os.sched_getaffinity(0))
    d = daemon_factory("--hardware", "fake", "--no-camera", "--clock", clock, "--loop-cpu", str(cpu), robot_id="pinned")
    with d.client() as c:
        if clock == "lockstep":
            c.step(1)
        else:
            c.wait_state()
        lc = c.info()["loop_cpu"]
    assert lc["requested"] == cpu and lc["loop_thread"] == [cpu]
    assert cpu not in lc["others"]
    # Zenoh starts some threads lazily from the loop's (they inherit its CPU): the loop moves
    # them off about once a second
    deadline = time.monotonic() + 5.0
    while True:
        threads = _cpus_of_threads(d.proc.pid)
        others = {tid: cpus for tid, cpus in threads.items() if tid != d.proc.pid}
        if all(cpu not in cpus for cpus in others.values()) or time.monotonic() > deadline:
            break
        time.sleep(0.2)
        if clock == "lockstep":
            with d.client() as c:  # lockstep: the loop runs (and looks) as it serves steps
                c.step(1)
    assert threads[d.proc.pid] == {cpu}  # the loop runs on the main thread
    assert len(others) >= 3 and all(cpu not in cpus for cpus in others.values()), others  # Zenoh's among them


def test_a_loop_cpu_this_process_may_not_use_is_refused(tcp_port) -> None:
    r = _pdlor("daemon", "--hardware", "fake", "--no-camera", "--listen", f"tcp/127.0.0.1:{tcp_port}",
               "--loop-cpu", "4095", timeout=60.0)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "loop_cpu 4095" in r.stderr and ("may run on" in r.stderr or "needs Linux" in r.stderr), r.stderr[-2000:]
