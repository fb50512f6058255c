#!/usr/bin/env bash
# Quick start 2: set up, then run the whole test suite. Exit code 5 (no tests collected) fails.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
cd tests && ../.venv/bin/python -m pytest -p no:cacheprovider "$@" .
rc=$?
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi
exit "$rc"
