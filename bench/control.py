"""Benchmark of ctrl's per-frame math: ``python -m bench.control``.

Prints median / p99 / max per call (us) of ``LeakyIntegrator.step`` (guards, integration,
modes -> DM, stroke clip, fused in one numba call) for the paper's 12 modes on a 50x50 DM,
beside a baseline measured in the same run: the same arithmetic written in plain numpy
(no guards).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rtc.control.integrator import LeakyIntegrator


def _times(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = (clock() - t0) / 1e3
    return out


def _line(name: str, t: np.ndarray, base: float | None) -> str:
    ratio = f"  x{np.median(t) / base:5.2f} baseline" if base else ""
    return f"{name:34s} median {np.median(t):7.2f}  p99 {np.percentile(t, 99):7.2f}  max {t.max():8.2f} us{ratio}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.control", description=__doc__.splitlines()[0])
    ap.add_argument("--modes", type=int, default=12, help="controlled modes")
    ap.add_argument("--frames", type=int, default=5000, help="calls per measurement")
    args = ap.parse_args(argv)
    k = args.modes
    rng = np.random.default_rng(0)
    dmmodes = (0.01 * rng.standard_normal((k, 50, 50))).astype(np.float32)
    modeval = (0.01 * rng.standard_normal(k)).astype(np.float32)
    ones = np.ones(k)
    out = np.zeros((50, 50), np.float32)
    li = LeakyIntegrator(k)
    li.step(modeval, 0.2, 0.99, ones, ones, dmmodes, 1.0, out)  # compile / load the cache
    cmd = np.zeros(k)
    flat = dmmodes.reshape(k, -1)

    def numpy_step():
        np.multiply(cmd, 0.99 * ones, out=cmd)
        cmd[:] -= 0.2 * ones * modeval
        np.clip((cmd @ flat).reshape(50, 50), -1.0, 1.0, out=out)

    base = _times(numpy_step, args.frames)
    print(_line(f"numpy baseline ({k} modes, 50x50)", base, None))
    step = _times(lambda: li.step(modeval, 0.2, 0.99, ones, ones, dmmodes, 1.0, out), args.frames)
    print(_line("LeakyIntegrator.step", step, float(np.median(base))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
