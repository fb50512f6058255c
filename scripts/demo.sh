#!/usr/bin/env bash
# Quick start 1: set up, then run the main job on simulated hardware (Zenoh on localhost).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/pdlor demo "$@"
