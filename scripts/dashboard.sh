#!/usr/bin/env bash
# The live dashboard of a running loop (docs/dashboard.md): a web server on the conf's
# dashboard.listen (http://127.0.0.1:8765/ by default) that is a zenoh client of the gateway.
#   scripts/dashboard.sh [CONF] [--listen HOST:PORT] [--connect ENDPOINT] [--viewer]
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then
    conf="$1"; shift
    exec python -m rtc.dashboard --conf "$conf" "$@"
fi
exec python -m rtc.dashboard "$@"
