#!/usr/bin/env bash
# Regenerate the dependency lock (requirements/*.txt) from pyproject.toml with pip-tools.
# Run after changing dependencies or extras in pyproject.toml, or to upgrade on purpose:
#   bash scripts/lock.sh              keep locked versions where pyproject.toml still allows them
#   bash scripts/lock.sh --upgrade    move every package to the newest version allowed
# pip-tools runs from its own pinned virtualenv (.venv-lock), so the lock does not depend on
# what happens to be installed in .venv.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PIP_VERSION=26.3.1
PIP_TOOLS_VERSION=7.7.0
PY="${PYTHON:-python3}"
if [ ! -x .venv-lock/bin/pip-compile ] || ! .venv-lock/bin/pip-compile --version | grep -q "$PIP_TOOLS_VERSION"; then
  echo "[lock] creating .venv-lock with pip $PIP_VERSION and pip-tools $PIP_TOOLS_VERSION" >&2
  "$PY" -m venv --clear .venv-lock
  .venv-lock/bin/python -m pip install -q "pip==$PIP_VERSION" "pip-tools==$PIP_TOOLS_VERSION" >&2
fi
mkdir -p requirements
upgrade=()
[ "${1:-}" = "--upgrade" ] && upgrade=(--upgrade)
while read -r name extras; do
  args=()
  IFS=',' read -ra ex <<< "$extras"
  for e in "${ex[@]}"; do args+=(--extra "$e"); done
  echo "[lock] requirements/$name.txt (extras: ${extras:-none})" >&2
  .venv-lock/bin/pip-compile -q --generate-hashes --allow-unsafe --strip-extras --no-emit-find-links \
    --no-emit-index-url --build-deps-for editable "${upgrade[@]}" "${args[@]}" \
    --output-file "requirements/$name.txt" pyproject.toml
done < <("$PY" scripts/lock.py sets)
"$PY" scripts/lock.py stamp
echo "[lock] done; commit requirements/ and re-run: bash scripts/test.sh" >&2
