"""Benchmark of the camera kernel: per-frame time of CameraKernel.render beside a plain-numpy
version of the same computation (rtc.optics.reference.NumpyCamera), in the same run.

    .venv/bin/python bench/bench_kernel.py [--conf FILE] [--frames N] [--json OUT]

Prints median, p99 and max per frame (us) for both, wall clock and thread CPU time (the CPU
time is what the frame costs, whatever else the machine runs), the ratios numpy/kernel, and the
150 us target. The DM surface changes every frame (a slow random walk of 20 Zernikes), as in the loop.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as in the running processes
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from rtc import config, optics  # noqa: E402
from rtc.optics.reference import NumpyCamera  # noqa: E402

TARGET_US = 150.0


def _surfaces(model, n: int, seed: int) -> np.ndarray:
    z = optics.modes.zernike(model, 20).reshape(20, -1)
    rng = np.random.default_rng(seed)
    coeffs = np.cumsum(rng.standard_normal((n, 20)) * 0.01, axis=0)  # rad, a random walk
    return (coeffs @ z).reshape(n, *model.dm_shape).astype(np.float32)


def _time(render, surfaces, out) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and thread-CPU time per frame, us (CPU time excludes preemption by other processes)."""
    wall = np.empty(len(surfaces))
    cpu = np.empty(len(surfaces))
    for i, s in enumerate(surfaces):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        render(s, out)
        wall[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
    return wall / 1e3, cpu / 1e3


def _stats(ts: np.ndarray) -> dict:
    return {"median_us": float(np.median(ts)), "p99_us": float(np.percentile(ts, 99)), "max_us": float(ts.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--conf", default=None)
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--json", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    conf = config.load(args.conf)
    model = optics.load_model(conf, build=True)
    kern = optics.CameraKernel(model, conf)
    ref = NumpyCamera(model, conf)
    kern.warmup()
    surfaces = _surfaces(model, args.frames, conf.loop.seed)
    out = np.empty(kern.shape, kern.dtype)
    _time(kern.render, surfaces[:200], out)
    _time(ref.render, surfaces[:200], out)
    # interleave blocks so both see the same machine load
    tk, tn, ck, cn = [], [], [], []
    for block in np.array_split(np.arange(args.frames), 10):
        w, c = _time(kern.render, surfaces[block], out)
        tk.append(w)
        ck.append(c)
        w, c = _time(ref.render, surfaces[block], out)
        tn.append(w)
        cn.append(c)
    tk, tn, ck, cn = (np.concatenate(x) for x in (tk, tn, ck, cn))
    res = {"frames": args.frames, "kernel": _stats(tk), "numpy": _stats(tn),
           "kernel_cpu": _stats(ck), "numpy_cpu": _stats(cn),
           "ratio_numpy_over_kernel_median": float(np.median(tn) / np.median(tk)),
           "ratio_numpy_over_kernel_cpu_median": float(np.median(cn) / np.median(ck)),
           "target_us": TARGET_US, "pupil_pixels": int(model.pupil_index.size),
           "detector_shape": list(kern.shape), "cpu_count": os.cpu_count(),
           "load_average": list(os.getloadavg())}
    print(f"camera kernel, {args.frames} frames, pupil {model.pupil_samples}^2 ({res['pupil_pixels']} pupil px), "
          f"detector {kern.shape[0]}x{kern.shape[1]}, load average {res['load_average'][0]:.2f} "
          f"on {os.cpu_count()} CPUs")
    print(f"{'':12s} {'median':>9s} {'p99':>9s} {'max':>9s}   (us per frame)")
    for name, label in (("kernel", "kernel wall"), ("numpy", "numpy wall"), ("kernel_cpu", "kernel CPU"),
                        ("numpy_cpu", "numpy CPU")):
        s = res[name]
        print(f"{label:12s} {s['median_us']:9.1f} {s['p99_us']:9.1f} {s['max_us']:9.1f}")
    ok = res["kernel"]["median_us"] <= TARGET_US
    print(f"numpy / kernel (median): wall {res['ratio_numpy_over_kernel_median']:.1f}x, CPU "
          f"{res['ratio_numpy_over_kernel_cpu_median']:.1f}x;  target {TARGET_US:g} us (wall median): "
          f"{'met' if ok else 'NOT met'}" + ("" if res["load_average"][0] < os.cpu_count() else
                                               "  [machine overloaded: wall times include preemption]"))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
