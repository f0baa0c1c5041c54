#!/usr/bin/env bash
# Stream relay benchmark: 4 hops of 19 float32 between 5 processes, paced at 1 kHz and
# free-running, Python streams beside a plain C relay built here with cc; ratio Python/C.
# Prints the figures and writes run/bench/streams.json. Extra arguments go to
# bench/bench_streams.py (e.g. --frames 20000 --rate 2000).
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
command -v cc >/dev/null || { echo "error: bench_streams.sh needs a C compiler (cc)" >&2; exit 1; }
mkdir -p build
cc -O2 -o build/c_relay bench/c_relay.c -pthread
python -m bench.bench_streams --c-relay build/c_relay "$@"
