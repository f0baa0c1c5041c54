#!/usr/bin/env bash
# Restart processes of a running loop: scripts/restart.sh PROC [CONF]   (or PROC,PROC)
# A running process is stopped first; a crashed one's successor takes up its parameters.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
proc="${1:?usage: scripts/restart.sh PROC [CONF]}"
conf="${2:-conf/plwfs.yaml}"
exec python -m rtc.runtime.runctl restart --conf "$conf" ${proc//,/ }
