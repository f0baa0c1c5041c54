#!/usr/bin/env bash
# Restart one process of a running loop: scripts/restart.sh PROC [CONF]
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
proc="${1:?usage: scripts/restart.sh PROC [CONF]}"
conf="${2:-conf/plwfs.yaml}"
python -m rtc.runtime.runctl stop --conf "$conf" "$proc"
exec python -m rtc.runtime.runctl start --conf "$conf" "$proc"
