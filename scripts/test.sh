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
# Test files run in parallel (pytest-xdist), one worker per core up to 4; a file stays on one worker, so its
# module fixtures are built once. Files are handed out in tests/conftest.py's order, longest first
# (--no-loadscope-reorder: xdist would otherwise hand out the files with the most tests first, which leaves
# the long one-test browser files for the end). NOVAPLAN_TEST_WORKERS=0 runs everything in this process.
exec python -m pytest -q -n "${NOVAPLAN_TEST_WORKERS:-auto}" --maxprocesses 4 --dist loadfile --no-loadscope-reorder \
    --durations 15 "$@"
