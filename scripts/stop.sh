#!/usr/bin/env bash
# Stop the loop's processes and remove its streams, semaphores and blocks: scripts/stop.sh [CONF] [PROC ...]
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
conf="${1:-conf/plwfs.yaml}"; shift || true
exec python -m rtc.runtime.runctl stop --conf "$conf" "$@"
