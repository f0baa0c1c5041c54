"""Benchmark of the band camera (rtc.optics.bandkernel): per-frame cost over the band, the exposure
and the spectral channels, beside the monochromatic CameraKernel in the same run (the baseline).

    .venv/bin/python bench/bench_band.py [--conf FILE] [--frames N] [--json OUT]

Prints median, p99 and max per frame (us, wall clock and thread CPU time) of: the monochromatic
kernel; the band kernel over the conf's sub-bands with one DM state per frame, on its general path
(the full complex products, as before the symmetric path) and on its symmetric path (the default);
with two DM states per frame (the DM written once within the exposure, the exposure integration's
usual case: frame i integrates DM states i and i + 1, so the first is kept from the frame before);
and dispersed into as many channels as sub-bands. The DM changes every frame.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from bench.bench_kernel import _stats, _surfaces, _time  # noqa: E402
from rtc import config, optics  # noqa: E402
from rtc.optics import broadband  # noqa: E402
from rtc.optics.bandkernel import BandCamera  # noqa: E402


def _dispersed(conf_path, nbands: int):
    raw = config.raw(conf_path)
    det = raw["optics"]["detector"]
    det.update(spectral_channels=nbands, spot_pitch_px=3.0 * nbands + 3, shape=[80, 100])
    return config.loads(yaml.safe_dump(raw))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--conf", default=None)
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    conf = config.load(args.conf)
    mono = optics.load_model(conf, build=True)
    band = broadband.load_band(conf, build=True, mono=mono)
    kern = optics.CameraKernel(mono, conf)
    cam = BandCamera(band, conf)
    cam_g = BandCamera(band, conf, symmetric=False)
    cam_k = BandCamera(band, _dispersed(args.conf, band.nbands))
    if not cam.symmetric:
        print(f"the symmetric path is off: {cam.sym_reason}")
    surfaces = _surfaces(mono, args.frames + 1, conf.loop.seed)

    def two_states(s, out, _prev=[surfaces[-1]]):  # noqa: B006 (the frame before's DM, kept across calls)
        cam.surfaces[0] = _prev[0]  # the DM written once within the exposure: before, then s
        cam.surfaces[1] = s
        _prev[0] = s
        cam.tweights[:2] = 0.5
        cam.render_states(2, out)

    runs = {"mono kernel": (kern.render, kern), f"band {band.nbands}, general path": (cam_g.render, cam_g),
            f"band {band.nbands}": (cam.render, cam),
            f"band {band.nbands}, 2 DM states": (two_states, cam),
            f"band {band.nbands}, {band.nbands} channels": (cam_k.render, cam_k)}
    outs = {name: np.empty(c.shape, c.dtype) for name, (_, c) in runs.items()}
    for name, (f, _) in runs.items():
        f(surfaces[0], outs[name])  # compile / warm
        _time(f, surfaces[:100], outs[name])
    wall = {n: [] for n in runs}
    cpu = {n: [] for n in runs}
    for block in np.array_split(np.arange(args.frames), 10):  # interleaved: the same load for all
        for name, (f, _) in runs.items():
            w, c = _time(f, surfaces[block], outs[name])
            wall[name].append(w)
            cpu[name].append(c)
    res = {"frames": args.frames, "bands": list(band.wavelengths_um), "load_average": list(os.getloadavg()),
           "runs": {n: {"wall": _stats(np.concatenate(wall[n])), "cpu": _stats(np.concatenate(cpu[n]))} for n in runs}}
    base = res["runs"]["mono kernel"]["cpu"]["median_us"]
    print(f"band camera, {args.frames} frames, {band.nbands} sub-bands {list(band.wavelengths_um)}, "
          f"load average {res['load_average'][0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'':34s} {'wall med':>9s} {'p99':>8s} {'max':>8s} {'CPU med':>9s} {'p99':>8s}  x mono (CPU)")
    for n, r in res["runs"].items():
        w, c = r["wall"], r["cpu"]
        print(f"{n:34s} {w['median_us']:9.1f} {w['p99_us']:8.1f} {w['max_us']:8.1f} {c['median_us']:9.1f} "
              f"{c['p99_us']:8.1f}  {c['median_us'] / base:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
