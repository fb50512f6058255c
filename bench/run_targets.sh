#!/usr/bin/env bash
# Run every benchmark that an issue target is quoted against, RUNS times each (default 3), and
# keep the logs: the note quotes the medians of these runs. Floors first (what the host allows
# a bare Python loop and a bare Zenoh ping-pong), then pdlor's figures.
#
#   bash bench/run_targets.sh [RUNS] [OUT_DIR]       # ~20 min with RUNS=3 on 2 cores
#   ONLY="loop_spin roundtrip" bash bench/run_targets.sh 3   # a subset, by the names below
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-3}
OUT=${2:-bench_logs/$(date -u +%Y%m%dT%H%M%SZ)}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
run() {  # name, then the command
  local name=$1; shift
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then return; fi
  for i in $(seq 1 "$RUNS"); do
    echo "== $name run $i: $*" | tee -a "$OUT/$name.log"
    "$@" 2>&1 | grep -v -e "^pybullet build" -e "nanobind" -e "^ - " | tee -a "$OUT/$name.log"
  done
}
echo "host: $(nproc) CPUs, load $(cut -d' ' -f1-3 /proc/loadavg), $(date -u)" | tee "$OUT/host.log"
run host_stalls    "$PY" bench/bench_host_stalls.py --duration-s 10
run floor_timer    "$PY" bench/bench_timer_floor.py --duration-s 10
run floor_pingpong "$PY" bench/bench_zenoh_pingpong.py
run loop_sleep     "$PY" bench/bench_loop.py --duration-s 20
run loop_spin      "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002
run loop_position  "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --mode position
run loop_info      "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --info-hz 10
run loop_camera    "$PY" bench/bench_loop.py --duration-s 20 --spin-s 0.002 --camera
run roundtrip      "$PY" bench/bench_roundtrip.py
run roundtrip_spin "$PY" bench/bench_roundtrip.py --client-wait spin
run control_tick   "$PY" bench/bench_control_tick.py
run tick_gap       "$PY" bench/bench_tick_gap.py
run lockstep       "$PY" bench/bench_lockstep.py
run ati_can        "$PY" bench/bench_ati_can.py --polls 5000 --paced-s 5
run rtde           "$PY" bench/bench_rtde.py
echo "logs in $OUT"
