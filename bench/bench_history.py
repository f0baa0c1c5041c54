"""What a stream's history ring costs: writes (Python and compiled) and reads, with and without it.

    .venv/bin/python bench/bench_history.py [--rounds 300] [--calls 100]

For each frame shape (modeval's 12 float32, a 50x50 DM map) and history depth (0, the baseline,
and 2000), times `Stream.write`, the compiled `rtc.fast.prims.write_frame` (called from Python,
so its ~0.6 us call overhead is included), `read_into`, and `read_history` of 1 and of 100 frames.
Each figure is the time per call over `--calls` calls, in `--rounds` rounds: median, p99 and max
over rounds (us), and the ratio of the median to the same call on the history-0 stream measured
in the same run. One process, no semaphores posted (no reader registered).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import streams  # noqa: E402
from rtc.fast.prims import write_frame  # noqa: E402

SHAPES = ((12,), (50, 50))
DEPTHS = (0, 2000)


def per_call_us(fn, rounds: int, calls: int) -> np.ndarray:
    """Time per call (us) of each of `rounds` rounds of `calls` calls."""
    out = np.empty(rounds)
    for r in range(rounds):
        t = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        out[r] = (time.perf_counter_ns() - t) / calls / 1e3
    return out


def measure(shape, depth: int, rounds: int, calls: int) -> dict[str, np.ndarray]:
    name = f"bench_hist_{os.getpid()}"
    w = streams.create(name, shape, "float32", history=depth)
    r = streams.open(name)
    x = np.ones(shape, np.float32)
    hdr, pay, flat = w.header_words(), w.payload_flat(), x.reshape(-1)
    sems, ts = np.zeros(32, np.int64), np.zeros(2, np.int64)
    out, st = np.zeros((100, *shape), np.float32), np.zeros((100, 4), np.int64)
    try:
        for _ in range(max(depth, 100) + 1):
            w.write(x)  # fill the ring; compile write_frame
        write_frame(hdr, pay, flat, -1, -1, sems, 0, ts)
        return {
            "Stream.write": per_call_us(lambda: w.write(x), rounds, calls),
            "write_frame": per_call_us(lambda h=hdr, p=pay: write_frame(h, p, flat, -1, -1, sems, 0, ts), rounds, calls),
            "read_into": per_call_us(lambda: r.read_into(out[0]), rounds, calls),
            "read_history 1": per_call_us(lambda: r.read_history(w.cnt - 1, out, st), rounds, calls),
            "read_history 100": per_call_us(lambda: r.read_history(w.cnt - 100, out, st), rounds, calls),
        }
    finally:
        del hdr, pay
        r.close()
        w.close()
        streams.remove(name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--calls", type=int, default=100)
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}; us per call: median / p99 / max over "
          f"{args.rounds} rounds of {args.calls}; ratio = median / median with history 0")
    print(f"{'frame':>14s} {'history':>7s} {'call':>17s} {'median':>8s} {'p99':>8s} {'max':>8s} {'ratio':>6s}")
    for shape in SHAPES:
        res = {d: measure(shape, d, args.rounds, args.calls) for d in DEPTHS}
        for d in DEPTHS:
            for call, t in res[d].items():
                base = float(np.median(res[0][call]))
                print(f"{'x'.join(map(str, shape)) + ' f4':>14s} {d:7d} {call:>17s} {np.median(t):8.2f} "
                      f"{np.percentile(t, 99):8.2f} {t.max():8.2f} {np.median(t) / base:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
