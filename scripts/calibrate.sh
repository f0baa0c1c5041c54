#!/usr/bin/env bash
# Calibrate a running loop: scripts/calibrate.sh [CONF] [FLAGS of rtc calib all]
# In order: dark (source off), reference (flat DM, loop open), push-pull response matrix through
# dm{NN}disp04, control matrix; each step writes its FITS under the conf's calib_dir and loads it
# into the loop. Flags: --amplitude RAD --cycles N --settle N --frames N --dark-frames N
# --ref-frames N --dir DIR --quiet. Ctrl-C leaves the probe flat and the old calibration in force.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
conf="conf/plwfs.yaml"
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then conf="$1"; shift; fi
exec python -m rtc.cli calib all --conf "$conf" "$@"
