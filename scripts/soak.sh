#!/usr/bin/env bash
# The soak: the loop closed with the AR(1) disturbance and telemetry on, sampled every minute.
#   scripts/soak.sh [--conf CONF] [--minutes 30] [--every 60]
# The chaos soak: seeded kill -9 of random real-time processes, the DM's silence measured per kill.
#   scripts/soak.sh --chaos [--conf CONF] [--kills 100] [--minutes 15] [--seed 1] [--standby conf|on|off]
# Not run in CI (they take 15-30 minutes); their figures are in docs/reliability.md.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
if [[ "${1:-}" == "--chaos" ]]; then
  shift
  exec python -m rtc.ops.chaos "$@"
fi
if command -v cc >/dev/null; then  # the bare sleeper that measures the machine's own missed frames
  mkdir -p build && cc -O2 -o build/timer_probe bench/timer_probe.c
fi
exec python -m rtc.ops.soak "$@"
