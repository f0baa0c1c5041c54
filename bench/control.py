"""Benchmark of ctrl's per-frame math: ``python -m bench.control``.

Prints median / p99 / max per call (us) of ``LeakyIntegrator.step`` (guards, integration,
modes -> DM, stroke clip, fused in one numba call) for the paper's 12 modes on a 50x50 DM,
beside a baseline measured in the same run: the same arithmetic written in plain numpy
(no guards). Then each control law of `rtc.control.laws` (integrator, lqg, predictive of order
``--order`` per mode and across modes) through ``law_control_step``, the guarded call ctrl makes,
timed inside a compiled loop (CLOCK_MONOTONIC around each call: no Python call overhead).
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from rtc.control import laws
from rtc.control.integrator import LeakyIntegrator
from rtc.fast.prims import now_ns


@numba.njit(nogil=True, cache=True)
def _time_law(st, trial, modevals, dmmodes, out, times):
    ts = np.zeros(2, np.int64)
    for k in range(times.shape[0]):
        y = modevals[k % modevals.shape[0]]
        t0 = now_ns(ts)
        laws.law_control_step(st, trial, y, dmmodes, 1.0, 1e9, out)
        times[k] = now_ns(ts) - t0


def law_times(k: int, frames: int, order: int, dmmodes: np.ndarray) -> dict[str, np.ndarray]:
    """us per guarded step of each law (12 modes by default) on a 50x50 DM."""
    rng = np.random.default_rng(1)
    modevals = (0.01 * rng.standard_normal((1000, k))).astype(np.float32)
    out = np.zeros((50, 50), np.float32)
    res = {}
    for name, across in (("integrator", False), ("lqg", False), ("predictive", False), ("predictive", True)):
        st = laws.make_law(k, 3, order=order, law=name, ramp=0)
        a = np.zeros((k, 2, 2))
        a[:, 0, 0], a[:, 1, 0] = 0.999, 1.0
        laws.load_lqg(st, a, np.full((k, 2), 0.2), np.full((k, 2), 0.99))
        coef = 0.01 * rng.standard_normal((k, order, k))
        if not across:
            coef *= np.eye(k)[:, None, :]
        laws.load_predictor(st, coef)
        times = np.zeros(frames, np.int64)
        _time_law(st, np.zeros(k), modevals, dmmodes, out, times)
        res[name + (f" P={order} across" if across else f" P={order}" if name == "predictive" else "")] = times / 1e3
    return res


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
    ap.add_argument("--order", type=int, default=8, help="predictor order P")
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
    law_times(k, 100, args.order, dmmodes)  # compile / load the cache
    for name, t in law_times(k, args.frames, args.order, dmmodes).items():
        print(_line(f"law_control_step {name}", t, float(np.median(step))))
    print("(laws: ratio to LeakyIntegrator.step's median, which includes a Python call)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
