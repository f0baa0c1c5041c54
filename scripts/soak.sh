#!/usr/bin/env bash
# The soak: the loop closed with the AR(1) disturbance and telemetry on, sampled every minute.
#   scripts/soak.sh [--conf CONF] [--minutes 30] [--every 60]
# Not run in CI (it takes half an hour); its figures are in docs/reliability.md.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
if command -v cc >/dev/null; then  # the bare sleeper that measures the machine's own missed frames
  mkdir -p build && cc -O2 -o build/timer_probe bench/timer_probe.c
fi
exec python -m rtc.ops.soak "$@"
