#!/usr/bin/env bash
# All set-up on a fresh machine: system library for pyrealsense2, a venv in .venv with pinned
# dependencies, and pdlor itself installed as a wheel with the control tick compiled
# (PDLOR_EDITABLE=1: editable, all Python, for developing).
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
  # PDLOR_PURE_PYTHON: this install is for the dependencies; the compiled wheel comes below.
  PDLOR_PURE_PYTHON=1 .venv/bin/pip install -q ".[learn,test,build]"
  rm -f .venv/.pdlor-deps-*; touch "$stamp"
fi
if [ "${PDLOR_EDITABLE:-0}" = "1" ]; then
  rm -f .venv/.pdlor-wheel-*
  .venv/bin/pip install -q --no-deps -e .
  exit 0
fi
# Tests run what a user installs: the wheel of the current tree, with the control tick compiled
# (setup.py; about a minute on 2 cores). It is rebuilt only when a file of the tree (tracked, or
# untracked and not ignored) or PDLOR_PURE_PYTHON changed since the last install, and pdlor still
# imports from that install. Without git: every time.
tree=""
if files=$(git ls-files -co --exclude-standard 2>/dev/null); then
  tree=$( { echo "pure=${PDLOR_PURE_PYTHON:-}"; echo "$files" | tr '\n' '\0' | xargs -0 sha1sum 2>/dev/null; } \
          | sha1sum | cut -c1-16)
fi
wheel_stamp=.venv/.pdlor-wheel-$tree
if [ -n "$tree" ] && [ -f "$wheel_stamp" ] && \
   .venv/bin/python -c 'import sys, pdlor; sys.exit("site-packages" not in pdlor.__file__)' 2>/dev/null; then
  echo "[setup] pdlor is installed from this tree already"
  exit 0
fi
echo "[setup] building and installing pdlor from this tree"
rm -f .venv/.pdlor-wheel-*
.venv/bin/pip install -q --no-deps --force-reinstall --no-build-isolation .
[ -n "$tree" ] && touch "$wheel_stamp"
.venv/bin/pdlor --version
