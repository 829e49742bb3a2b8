#!/usr/bin/env bash
# Install everything and start the operator console on the embedded simulated world.
# Extra arguments go to `novaplan console` (e.g. --port 8090 --seed 3).
set -euo pipefail
NOVAPLAN_EXTRAS=dev . "$(dirname "$0")/_setup.sh"
exec novaplan console "$@"
