#!/usr/bin/env bash
# Loop benchmark: scripts/bench.sh [CONF] [--seconds 60] [--no-search] [--also CONF2,CONF3]
#                 [--pin camsim=0,wfsproc=1,...]   (A/B options)
# End-to-end and per-hop latency off the source stamps, beside the C relay of the same hops
# (built here with cc) before and after, camsim jitter, missed frames, CPU per process, and the
# highest clean camera rate, per process iteration times; the loops of the --also confs beside it, same run.
# Prints a table; writes {run_dir}/bench/loop.json.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
conf="conf/plwfs.yaml"
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then conf="$1"; shift; fi
command -v cc >/dev/null || { echo "error: bench.sh needs a C compiler (cc)" >&2; exit 1; }
mkdir -p build
cc -O2 -o build/c_relay bench/c_relay.c -pthread
exec python -m bench.bench_loop --conf "$conf" --c-relay build/c_relay "$@"
