"""Benchmark of mvm's reconstructors: per-frame time of the linear cmat @ s beside the nonlinear
Gauss-Newton solve (rtc.optics.nonlinear.reconstruct), in the same run.

    .venv/bin/python bench/bench_recon.py [--conf FILE] [--frames N] [--iterations I] [--json OUT]

The signals come from the model for a slowly varying aberration of the controlled Zernikes (a
random walk reaching ~1 rad), so the nonlinear solve does its real work (warm start, library,
iterations). Prints median, p99 and max (us, wall clock and thread CPU time) and the 150 us target.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench.bench_kernel import _stats  # noqa: E402
from rtc import config, optics  # noqa: E402
from rtc.control.cmat import tikhonov_pinv  # noqa: E402
from rtc.optics import nonlinear  # noqa: E402

TARGET_US = 150.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--conf", default=None)
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    conf = config.load(args.conf)
    model = optics.load_model(conf, build=True)
    z = optics.modes.zernike(model, conf.control.nmodes)
    gm, st = nonlinear.build_gn(model, z, iterations=args.iterations)
    cmat = tikhonov_pinv(model.jacobian(z), conf.control.regularisation).astype(np.float32)
    rng = np.random.default_rng(conf.loop.seed)
    walk = np.cumsum(rng.standard_normal((args.frames, z.shape[0])) * 0.03, axis=0)
    walk = np.clip(walk, -1.0, 1.0)
    sigs = np.array([(nonlinear.forward(gm, a) - gm.f0) for a in walk], dtype=np.float32)
    out = np.zeros(z.shape[0])
    res = {"frames": args.frames, "iterations": args.iterations, "modes": int(z.shape[0]),
           "blocks": int(gm.mr.shape[1]), "library": int(st.lib_a.shape[0]), "load_average": list(os.getloadavg())}
    for name, kind in (("linear", nonlinear.LINEAR), ("nonlinear", nonlinear.NONLINEAR)):
        nonlinear.reconstruct(kind, cmat, gm, st, sigs[0], out)
        wall, cpu = np.empty(args.frames), np.empty(args.frames)
        for i, s in enumerate(sigs):
            c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
            nonlinear.reconstruct(kind, cmat, gm, st, s, out)
            wall[i], cpu[i] = time.perf_counter_ns() - t0, time.thread_time_ns() - c0
        res[name] = {"wall": _stats(wall / 1e3), "cpu": _stats(cpu / 1e3)}
    print(f"reconstructors, {args.frames} frames, {res['modes']} modes, {res['blocks']} pupil blocks, library "
          f"{res['library']}, {args.iterations} iterations; load average {res['load_average'][0]:.2f} on "
          f"{os.cpu_count()} CPUs")
    print(f"{'':10s} {'wall med':>9s} {'p99':>8s} {'max':>8s} {'CPU med':>9s} {'p99':>8s}   (us per frame)")
    for name in ("linear", "nonlinear"):
        w, c = res[name]["wall"], res[name]["cpu"]
        print(f"{name:10s} {w['median_us']:9.1f} {w['p99_us']:8.1f} {w['max_us']:8.1f} {c['median_us']:9.1f} "
              f"{c['p99_us']:8.1f}")
    print(f"nonlinear / linear (CPU median) {res['nonlinear']['cpu']['median_us'] / res['linear']['cpu']['median_us']:.0f}x;"
          f" target {TARGET_US:g} us (CPU median): {'met' if res['nonlinear']['cpu']['median_us'] <= TARGET_US else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
