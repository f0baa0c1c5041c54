#!/usr/bin/env bash
# The main job: the loop on conf/plwfs.yaml, calibrated, closed on a static aberration, with a
# live status, until Ctrl-C or --seconds N. On a fresh clone it first sets up .venv.
#   scripts/run.sh [--conf CONF] [--seconds N] [--inject NOLL:RAD,...] [--dashboard]
# --dashboard also serves the live web page (scripts/dashboard.sh, docs/dashboard.md) and prints its URL.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
exec python -m rtc.ops.mainjob "$@"
