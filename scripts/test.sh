#!/usr/bin/env bash
# Install everything from the lock (Chromium included; the dev and models extras, so the learned-model
# tests run too) and run the whole suite: lint, types, pytest. Extra arguments go to pytest
# (e.g. -m "not slow").
set -euo pipefail
NOVAPLAN_WITH_BROWSER=1 NOVAPLAN_EXTRAS="${NOVAPLAN_EXTRAS:-dev,models}" . "$(dirname "$0")/_setup.sh"
echo "[test] ruff" >&2
ruff check novaplan_core app tests
echo "[test] mypy" >&2
mypy novaplan_core app tests
echo "[test] pytest" >&2
# Test files run in parallel (pytest-xdist) on one worker more than the machine has cores, up to 4: the
# browser, subprocess and service tests spend much of their time waiting on another process, and a third
# worker on 2 cores fills that time (on the 2-core machine: 17.6 min with 3 workers, 20.2 with 2, 19.5 with
# 4). A file stays on one worker, so its module fixtures are built once. Files are handed out in
# tests/conftest.py's order, longest first (--no-loadscope-reorder: xdist would otherwise hand out the files
# with the most tests first, which leaves the long one-test browser files for the end).
# NOVAPLAN_TEST_WORKERS=N sets the count; 0 runs everything in this process.
cores="$(python -c 'import os; print(len(os.sched_getaffinity(0)))')"
workers="${NOVAPLAN_TEST_WORKERS:-$(( cores + 1 < 4 ? cores + 1 : 4 ))}"
exec python -m pytest -q -n "$workers" --dist loadfile --no-loadscope-reorder --durations 15 "$@"
