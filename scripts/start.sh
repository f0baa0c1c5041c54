#!/usr/bin/env bash
# Start the loop's processes in the background: scripts/start.sh [CONF] [PROC ...]
# Refuses a loop that is already running; removes what a crashed run left behind.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
conf="${1:-conf/plwfs.yaml}"; shift || true
exec python -m rtc.runtime.runctl start --conf "$conf" "$@"
