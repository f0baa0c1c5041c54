#!/usr/bin/env bash
# Report state, rate, iteration time, missed frames and latency per process: scripts/status.sh [CONF] [--json]
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
conf="${1:-conf/plwfs.yaml}"; shift || true
exec python -m rtc.runtime.runctl status --conf "$conf" "$@"
