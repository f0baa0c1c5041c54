#!/usr/bin/env bash
# Loop benchmark: scripts/bench.sh [CONF] [--seconds 60] [--no-search] [--also CONF2,CONF3]
#                 [--pin camsim=0,wfsproc=1,...]   (A/B options)
# End-to-end and per-hop latency off the source stamps, beside the C relay of the same hops
# (built here with cc) before and after, camsim jitter, missed frames, CPU and memory per process, and the
# highest clean camera rate, per process iteration times; the loops of the --also confs beside it, same run.
# Prints a table; writes {run_dir}/bench/loop.json.
#
# The chain alone: scripts/bench.sh --chain [CONF] [--rates 1000,2000,5000,10000,20000] [--seconds S]
#   a C camera on the real libImageStreamIO drives wfsproc -> mvm -> ctrl -> dmcomb of a private copy of
#   CONF's loop (no camsim), the C relay timed at each rate; writes {run_dir}/bench/chain.json.
# Cost against size: scripts/bench.sh --scale [CONF] [--quick]
#   ports / modes / DM size on the real chain beside a STREAM-like copy and a GEMV; writes {run_dir}/bench/scale.json.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
mode=""
if [ $# -gt 0 ] && { [ "$1" = "--chain" ] || [ "$1" = "--scale" ]; }; then mode="${1#--}"; shift; fi
conf="conf/plwfs.yaml"
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then conf="$1"; shift; fi
command -v cc >/dev/null || { echo "error: bench.sh needs a C compiler (cc)" >&2; exit 1; }
mkdir -p build
cc -O2 -o build/c_relay bench/c_relay.c -pthread
case "$mode" in
  chain) exec python -m bench.chain --conf "$conf" --c-relay build/c_relay "$@" ;;
  scale) exec python -m bench.scale --conf "$conf" --c-relay build/c_relay "$@" ;;
  *) exec python -m bench.bench_loop --conf "$conf" --c-relay build/c_relay "$@" ;;
esac
