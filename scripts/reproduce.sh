#!/usr/bin/env bash
# The paper's five experiments in one command, with one report:
#   scripts/reproduce.sh [--quick] [--conf KEY=FILE ...] [--out DIR]
# For conf/plwfs.yaml (latency, static), conf/lwe.yaml, conf/dynamic.yaml, conf/stability.yaml in
# turn: start the loop, calibrate it (measured), run its experiments, stop. Writes
# {run_dir}/report/index.html and report.md (figures, the paper's numbers beside the model's and
# ours, what each experiment printed, the environment). --quick: reduced scans (a few minutes).
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
exec python -m rtc.ops.reproduce "$@"
