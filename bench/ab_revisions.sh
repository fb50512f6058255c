#!/usr/bin/env bash
# A/B of two code revisions on one benchmark: each revision is built (no deps, from a git
# worktree) into its own folder that goes first on PYTHONPATH, and the runs alternate A, B,
# A, B, ... so both see the same hour of a noisy host. The working tree is revision "WORK".
#
#   bash bench/ab_revisions.sh REV_A REV_B RUNS -- bench/bench_lockstep.py --seconds 4
#   bash bench/ab_revisions.sh HEAD WORK 3 -- bench/bench_control_tick.py
#
# Logs: bench_logs/ab_<UTC time>/{A,B}.log (each run's output, headed by its revision).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 5 ] && [ "$4" = "--" ] || { echo "usage: $0 REV_A REV_B RUNS -- SCRIPT [ARGS...]" >&2; exit 2; }
REV_A=$1; REV_B=$2; RUNS=$3; shift 4
PY=${PY:-$PWD/.venv/bin/python}
OUT=bench_logs/ab_$(date -u +%Y%m%dT%H%M%SZ)
TMP=$(mktemp -d)
trap 'for w in "$TMP"/wt_*; do [ -d "$w" ] && git worktree remove --force "$w"; done; rm -rf "$TMP"' EXIT
mkdir -p "$OUT"
build() {  # revision, label: prints the folder to put on PYTHONPATH
  local rev=$1 label=$2 src
  if [ "$rev" = "WORK" ]; then
    src=$PWD
  else
    src=$TMP/wt_$label
    git worktree add -q --detach "$src" "$rev"
  fi
  "$PY" -m pip install -q --no-deps --no-build-isolation --target "$TMP/site_$label" "$src" >/dev/null 2>&1
  echo "$TMP/site_$label"
}
SITE_A=$(build "$REV_A" A)
SITE_B=$(build "$REV_B" B)
work=""
if [ "$REV_A" = "WORK" ] || [ "$REV_B" = "WORK" ]; then work=" (WORK = the working tree on $(git rev-parse --short HEAD))"; fi
echo "A = $REV_A, B = $REV_B$work; $(nproc) CPUs, $(date -u)" | tee "$OUT/host.log"
for i in $(seq 1 "$RUNS"); do
  for label in A B; do
    site=SITE_$label
    rev=REV_$label
    echo "== $label (${!rev}) run $i: $*" | tee -a "$OUT/$label.log"
    PYTHONPATH=${!site} "$PY" "$@" 2>&1 | grep -v -e "^pybullet build" -e "nanobind" -e "^ - " | tee -a "$OUT/$label.log"
  done
done
echo "logs in $OUT"
