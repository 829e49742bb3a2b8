#!/usr/bin/env bash
# Shared set-up: system GL for MuJoCo's offscreen rendering (and Chromium for the
# browser tests when NOVAPLAN_WITH_BROWSER=1), a virtualenv in .venv, the package.
# Sourced by console.sh and test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
# Every package comes from the lock (requirements/<set>.txt, compiled by pip-tools with hashes);
# a lock older than pyproject.toml stops here with the command that regenerates it.
"$PY" scripts/lock.py check
LOCK="$("$PY" scripts/lock.py file "${NOVAPLAN_EXTRAS:-dev}")"

need_pkgs=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib "libEGL.so.1" || need_pkgs+=(libegl1)
have_lib "libOpenGL.so.0" || need_pkgs+=(libopengl0)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] \
  || ls /usr/lib/*/dri/*swrast* >/dev/null 2>&1 || need_pkgs+=(libgl1-mesa-dri)
have_lib "libOSMesa.so" || need_pkgs+=(libosmesa6)
if [ "${NOVAPLAN_WITH_BROWSER:-0}" = "1" ] && [ ! -x /usr/bin/chromium ]; then need_pkgs+=(chromium); fi

if [ ${#need_pkgs[@]} -gt 0 ]; then
  if [ "$(id -u)" = "0" ]; then
    echo "[setup] installing system packages: ${need_pkgs[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >&2
  else
    echo "[setup] missing system packages; run this, then try again:" >&2
    echo "  sudo apt-get update && sudo apt-get install -y ${need_pkgs[*]}" >&2
    exit 1
  fi
fi

PIP_VERSION=26.3.1
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)" >&2
  "$PY" -m venv .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate
# This machine's pip configuration lists local package folders; pip warns about each folder that
# lacks a package. Those lines say nothing about the install, so they are dropped here.
quiet_pip() { python -m pip "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }
quiet_pip install -q "pip==$PIP_VERSION" >&2
echo "[setup] installing $LOCK" >&2
quiet_pip install -q --require-hashes --no-deps -r "$LOCK" >&2
# The package itself, editable, built by the locked hatchling (no build isolation: nothing unlocked).
quiet_pip install -q --no-deps --no-build-isolation -e . >&2
quiet_pip check >&2

# Offline machines of this project keep a FR3 model next to the checkout; use it when present.
if [ -z "${MENAGERIE_ROOT:-}" ] && [ -d "$ROOT/../shared/menagerie/franka_fr3" ]; then
  export MENAGERIE_ROOT="$ROOT/../shared/menagerie"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
