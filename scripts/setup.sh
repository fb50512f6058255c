#!/usr/bin/env bash
# All set-up on a fresh machine: system library for pyrealsense2, a venv in .venv with pinned
# dependencies, and pdlor itself installed as a wheel (PDLOR_EDITABLE=1: editable, for developing).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing libusb-1.0-0 (needed by pyrealsense2)"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.pdlor-deps-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  echo "[setup] installing pinned dependencies"
  .venv/bin/pip install -q --upgrade pip setuptools wheel
  .venv/bin/pip install -q ".[learn,test]"
  rm -f .venv/.pdlor-deps-*; touch "$stamp"
fi
if [ "${PDLOR_EDITABLE:-0}" = "1" ]; then
  .venv/bin/pip install -q --no-deps -e .
else
  # Reinstall the wheel of the current tree every time: tests run what a user installs.
  .venv/bin/pip install -q --no-deps --force-reinstall --no-build-isolation .
fi
