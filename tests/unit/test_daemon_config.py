"""Daemon configuration: the shipped example loads, unknown keys and tables are rejected,
command-line options override the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pdlor.daemon import DaemonConfig, build_parser, config_from_args, load_config
from pdlor.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[2] / "configs" / "daemon_sim.toml"


def test_example_config_loads() -> None:
    f = load_config(EXAMPLE)
    assert f.daemon.robot_id == "ur10" and f.daemon.rate_hz == 500.0 and f.daemon.clock == "realtime"
    assert f.pipeline.safety.force_limit_n == 100.0
    assert f.sim is not None and f.sim.camera_width_px == 320


@pytest.mark.parametrize("text,match", [
    ("[daemon]\nrate_hx = 500\n", "rate_hx"),
    ("[deamon]\nrate_hz = 500\n", "deamon"),
    ("[pipeline.safety]\nforce_limit = 5\n", "force_limit"),
    ("[daemon]\nclock = 'fast'\n", "fast"),
    ("[daemon]\nrobot_id = 'a/b'\n", "robot_id 'a/b' must be"),
    ("[daemon]\ncpu_wake_latency_us = -2\n", "cpu_wake_latency_us"),
    ("[daemon]\ncpu_wake_latency_us = 1.5\n", "cpu_wake_latency_us"),
    ("[daemon]\nlockstep_spin_s = -0.001\n", "lockstep_spin_s"),
    ("[daemon]\nlockstep_spin_s = 2.0\n", "lockstep_spin_s"),
    ("[daemon]\nloop_cpu = -2\n", "loop_cpu"),
    ("[daemon]\nloop_cpu = 1.0\n", "loop_cpu"),
])
def test_bad_config_is_rejected(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "d.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_command_line_overrides_the_file() -> None:
    args = build_parser().parse_args(["--config", str(EXAMPLE), "--clock", "lockstep", "--robot-id", "left",
                                      "--listen", "tcp/127.0.0.1:7500", "--no-camera", "--cpu-wake-latency-us", "-1",
                                      "--lockstep-spin-s", "0", "--loop-cpu", "1"])
    f = config_from_args(args)
    assert f.daemon.clock == "lockstep" and f.daemon.robot_id == "left" and f.daemon.cpu_wake_latency_us == -1
    assert f.daemon.lockstep_spin_s == 0.0 and DaemonConfig().lockstep_spin_s == 0.002
    assert f.daemon.loop_cpu == 1 and DaemonConfig().loop_cpu == -1
    assert f.daemon.listen == ("tcp/127.0.0.1:7500",) and f.daemon.camera is False
    assert DaemonConfig().listen == ("tcp/127.0.0.1:7447",)


def test_loop_stats_quantiles_match_numpy_over_the_ring() -> None:
    from pdlor.daemon import LoopStats

    st = LoopStats(1000)
    assert st.summary() == {"samples": 0}
    rng = np.random.default_rng(3)
    x = rng.gamma(2.0, 1e-3, 1700)  # more than the ring holds: the oldest 700 drop out
    for v in x:
        st.add(float(v), float(v) / 4)
    s = st.summary()
    kept = x[-1000:]
    assert s["samples"] == 1000
    for q in (50, 99):
        assert s[f"period_p{q}_us"] == pytest.approx(np.percentile(kept, q) * 1e6, rel=1e-12)
        assert s[f"work_p{q}_us"] == pytest.approx(np.percentile(kept / 4, q) * 1e6, rel=1e-12)
    assert s["period_max_us"] == pytest.approx(kept.max() * 1e6, rel=1e-12)


def test_lockstep_stats_sum_each_part_and_average_per_request() -> None:
    from pdlor.daemon import LockstepStats

    st = LockstepStats()
    s0 = st.summary()
    assert s0["requests"] == 0 and s0["tick_us"] is None and s0["per_request_us"]["ticks"] is None
    st.served(False, 10, waited_s=1e-4, spinning=True, ticks_s=2e-3, serve_s=2.5e-3)
    assert st.summary()["requests"] == 1 and st.reply_s == 0.0  # counted before its reply goes out
    st.replied(3e-4)
    st.served(False, 30, waited_s=3e-4, spinning=False, ticks_s=6e-3, serve_s=6.1e-3)
    st.replied(1e-4)
    st.served(True, 0, waited_s=2e-4, spinning=True, ticks_s=0.0, serve_s=9e-3)
    st.replied(2e-4)
    s = st.summary()
    assert (s["requests"], s["resets"], s["ticks"], s["taken_spinning"]) == (2, 1, 40, 2)
    assert s["ticks_s"] == pytest.approx(8e-3) and s["serve_s"] == pytest.approx(17.6e-3)
    per = s["per_request_us"]
    assert per["waited"] == pytest.approx(200.0) and per["reply"] == pytest.approx(200.0)
    assert per["ticks"] == pytest.approx(8e-3 / 3 * 1e6, abs=0.1)
    assert per["serve_other"] == pytest.approx(9.6e-3 / 3 * 1e6, abs=0.1)
    assert s["tick_us"] == pytest.approx(200.0)  # 8 ms over 40 ticks


def test_json_safe_keeps_json_types_and_replaces_the_rest() -> None:
    from pdlor.daemon import _json_safe

    src = {"a": 1, "b": True, "c": None, "d": "s", "e": 1.5, "f": float("nan"), "g": float("inf"),
           "h": np.float32(2.5), "i": np.int64(7), "j": (1, 2.0), "k": [np.float64("nan")], 3: {"x": b"z"},
           "l": np.bool_(True)}
    out = _json_safe(src)
    assert out == {"a": 1, "b": True, "c": None, "d": "s", "e": 1.5, "f": None, "g": None, "h": 2.5, "i": 7,
                   "j": [1, 2.0], "k": [None], "3": {"x": "b'z'"}, "l": "True"}
    assert type(out["h"]) is float and type(out["i"]) is int
    json.dumps(out, allow_nan=False)  # strict JSON


def test_miss_log_names_the_section_that_ran_over_or_a_late_start() -> None:
    from pdlor.daemon import MissLog
    from pdlor.robot_loop import TICK_SECTIONS

    log = MissLog(n=4, alpha=0.5)
    typical = [10e-6, 50e-6, 150e-6, 20e-6, 100e-6, 90e-6]
    for _ in range(60):
        log.tick(typical)
    assert log.typical_s == pytest.approx(typical)
    slow_pipeline = list(typical)
    slow_pipeline[TICK_SECTIONS.index("pipeline")] += 3e-3
    log.missed(100, 0.0, sum(slow_pipeline), slow_pipeline)
    log.missed(101, 2e-3, sum(typical), typical)  # on time inside, but it started 2 ms late
    slow_publish = list(typical)
    slow_publish[TICK_SECTIONS.index("publish")] += 1e-3
    log.missed(102, 1e-4, sum(slow_publish), slow_publish)
    s = log.summary()
    assert s["logged"] == 3
    assert s["largest_excess"] == {"pipeline": 1, "late_start": 1, "publish": 1}
    assert s["largest_excess_p50_us"] == pytest.approx(2000.0)
    assert [e["tick"] for e in s["last"]] == [100, 101, 102]
    assert s["last"][0]["sections_us"]["pipeline"] == pytest.approx(3150.0)
    for k in range(10):  # the log keeps the last n
        log.missed(200 + k, 0.0, 0.0, typical)
    assert log.summary()["logged"] == 4


def test_miss_log_says_when_the_run_queue_explains_a_miss() -> None:
    from pdlor.daemon import MissLog

    log = MissLog(n=8, alpha=0.5)
    typical = [10e-6, 50e-6, 150e-6, 20e-6, 100e-6, 90e-6]
    for _ in range(60):
        log.tick(typical)
    # 2 ms late; the thread waited 1.8 ms on the run queue: this kernel's scheduler explains it
    log.missed(1, 2e-3, sum(typical), typical, run_queue_s=1.8e-3, on_cpu_s=2.1e-3, window_s=4.4e-3)
    # 2 ms late, the kernel counted the thread as running throughout: below the kernel
    log.missed(2, 2e-3, sum(typical), typical, run_queue_s=20e-6, on_cpu_s=4.4e-3, window_s=4.4e-3)
    log.missed(3, 2e-3, sum(typical), typical)  # no schedstat on this system
    s = log.summary()
    assert s["scheduler_reported"] == 2 and s["run_queue_explains"] == 1
    assert s["run_queue_wait_p50_us"] == pytest.approx(910.0)
    assert s["last"][0]["run_queue_wait_us"] == pytest.approx(1800.0)
    assert s["last"][1]["on_cpu_us"] == pytest.approx(4400.0) and s["last"][1]["window_us"] == pytest.approx(4400.0)
    assert s["last"][2]["run_queue_wait_us"] is None and s["last"][2]["window_us"] is None
    json.dumps(s, allow_nan=False)
