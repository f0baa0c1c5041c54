#!/usr/bin/env bash
# The headless 1 kHz smoke loop: scripts/smoke.sh [--conf CONF] [--seconds 20]
# Exit 0 only if the rate, missed-frame, residual and clean-stop checks all pass.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
exec python -m rtc.ops.smoke "$@"
