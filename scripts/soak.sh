#!/usr/bin/env bash
# The soak: the loop closed with the AR(1) disturbance and telemetry on, sampled every minute.
#   scripts/soak.sh [--conf CONF] [--minutes 30] [--every 60]
# Not run in CI (it takes half an hour); its figures are in docs/reliability.md.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
exec python -m rtc.soak "$@"
