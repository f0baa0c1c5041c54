#!/usr/bin/env bash
# Benchmark the camera kernel against a plain-numpy version of the same computation.
# Usage: scripts/bench_kernel.sh [--conf FILE] [--frames N] [--json OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/_venv.sh
exec .venv/bin/python -m bench.bench_kernel "$@"
