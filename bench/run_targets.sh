#!/usr/bin/env bash
# Run every benchmark that an issue target is quoted against, RUNS times each (default 3), and
# keep the logs: the note quotes the medians of these runs. Floors first (what the host allows
# a bare Python loop and a bare Zenoh ping-pong), then pdlor's figures.
#
#   bash bench/run_targets.sh [RUNS] [OUT_DIR]       # ~20 min with RUNS=3 on 2 cores
#   ONLY="loop_spin roundtrip" bash bench/run_targets.sh 3   # a subset, by the names below
#   INTERLEAVE=1 ONLY="roundtrip roundtrip_nowake" bash bench/run_targets.sh 3
#                    # run 1 of each, then run 2 of each, ...: A/B pairs see the same hour
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-3}
OUT=${2:-bench_logs/$(date -u +%Y%m%dT%H%M%SZ)}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
NAMES=(); CMDS=()
run() {  # name, then the command: queued, executed at the end
  local name=$1; shift
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then return; fi
  NAMES+=("$name"); CMDS+=("$*")
}
once() {  # index, run number
  local name=${NAMES[$1]} cmd=${CMDS[$1]}
  echo "== $name run $2: $cmd" | tee -a "$OUT/$name.log"
  $cmd 2>&1 | grep -v -e "^pybullet build" -e "nanobind" -e "^ - " | tee -a "$OUT/$name.log"
}
echo "host: $(nproc) CPUs, load $(cut -d' ' -f1-3 /proc/loadavg), $(date -u)" | tee "$OUT/host.log"
run host_stalls    "$PY" bench/bench_host_stalls.py --duration-s 10
run floor_timer    "$PY" bench/bench_timer_floor.py --duration-s 10
run floor_pingpong "$PY" bench/bench_zenoh_pingpong.py
run loop_sleep     "$PY" bench/bench_loop.py --duration-s 20
run loop_spin      "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002
run loop_position  "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --mode position
run loop_spin_pinned "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --loop-cpu 1 --client-cpus 0
run loop_info      "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --info-hz 10
run loop_camera    "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --camera
run roundtrip      "$PY" bench/bench_roundtrip.py
run roundtrip_spin "$PY" bench/bench_roundtrip.py --client-wait spin
run control_tick   "$PY" bench/bench_control_tick.py
run tick_gap       "$PY" bench/bench_tick_gap.py
run lockstep       "$PY" bench/bench_lockstep.py
run ati_can        "$PY" bench/bench_ati_can.py --polls 5000 --paced-s 5
run rtde           "$PY" bench/bench_rtde.py
# The same with the CPUs' idle as the system has it (no PM QoS request): what
# cpu_wake_latency_us = 0 (the default) changes
run loop_spin_nowake  "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --cpu-wake-latency-us -1
run loop_sleep_nowake "$PY" bench/bench_loop.py --duration-s 20 --cpu-wake-latency-us -1
run roundtrip_nowake  "$PY" bench/bench_roundtrip.py --cpu-wake-latency-us -1
run roundtrip_spin_nowake "$PY" bench/bench_roundtrip.py --client-wait spin --cpu-wake-latency-us -1
# The same with every control-tick module loaded from its Python source instead of compiled
# (core/_native.py): what the wheel's Cython build changes
run loop_spin_pure    env PDLOR_PURE_PYTHON=1 "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002
run roundtrip_pure    env PDLOR_PURE_PYTHON=1 "$PY" bench/bench_roundtrip.py
run control_tick_pure env PDLOR_PURE_PYTHON=1 "$PY" bench/bench_control_tick.py
run lockstep_pure     env PDLOR_PURE_PYTHON=1 "$PY" bench/bench_lockstep.py
# Lockstep without busy-waiting for the next step and without the PM QoS request: what
# lockstep_spin_s = 0.002 and cpu_wake_latency_us = 0 (the defaults) change
run lockstep_nospin "$PY" bench/bench_lockstep.py --lockstep-spin-s 0 --cpu-wake-latency-us -1
if [ -n "${INTERLEAVE:-}" ]; then
  for i in $(seq 1 "$RUNS"); do for k in "${!NAMES[@]}"; do once "$k" "$i"; done; done
else
  for k in "${!NAMES[@]}"; do for i in $(seq 1 "$RUNS"); do once "$k" "$i"; done; done
fi
echo "logs in $OUT"
