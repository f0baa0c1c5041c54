"""``rtc model build --conf FILE``: build the optical-model cache of a conf (uses hcipy).

Also runnable as ``python -m rtc.optics build --conf FILE``. `main(argv)` parses the words after
``model``; the rtc console script hands them over.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

__all__ = ["main"]


def _build(args: argparse.Namespace) -> int:
    from rtc import config
    from rtc.optics import ModelCacheError, build_model, cache_path, load_model

    conf = config.load(args.conf)
    path = cache_path(conf, args.cache_dir)
    with_band = args.band or conf.optics.camera == "band"  # camsim's band camera needs it
    if path.is_file() and not args.force and not with_band:
        try:
            model = load_model(conf, cache_dir=args.cache_dir)
            print(f"up to date: {path}  ({model})")
            return 0
        except ModelCacheError:
            pass
    t0 = time.perf_counter()
    if conf.optics.lantern.model == "realistic":  # the taper's stations (minutes, cached apart): show progress
        from rtc.optics import taper

        _, tm = taper.load_stations(conf, cache_dir=args.cache_dir, log=print)
        print(f"realistic lantern: {tm['stations']} stations x 4 parity classes x {tm['modes_per_class']} modes on "
              f"{tm['cells_per_class']} cells per class, solved in {tm['build_s']:.0f} s "
              f"({taper.taper_path(conf, args.cache_dir)})")
    model = build_model(conf, cache_dir=args.cache_dir)
    m = model.meta
    print(f"built {path} in {time.perf_counter() - t0:.1f} s")
    if model.lossy:
        import numpy as np

        sv = np.linalg.svd(model.transfer, compute_uv=False)
        print(f"  transfer singular values {sv.max():.3f} .. {sv.min():.3f} (L = "
              f"{conf.optics.lantern.taper.length_mm:g} mm; 1 = lossless)")
    print(f"  lantern: V = {m['v_number']:.3f} (19 LP modes for {m['v_interval'][0]:.3f} < V < "
          f"{m['v_interval'][1]:.3f}), core radius {m['core_radius_um']:.2f} um = "
          f"{m['core_radius_um'] / m['lambda_over_d_um']:.2f} lambda/D at F/{m['f_number']:g}")
    print(f"  flat-wavefront coupling efficiency: {model.coupling_efficiency:.4f}")
    if with_band:
        from rtc.optics import broadband

        t1 = time.perf_counter()
        band = broadband.build_band(conf, args.cache_dir, mono=model)
        print(f"built {broadband.band_path(conf, args.cache_dir)} in {time.perf_counter() - t1:.1f} s: "
              f"{band.nbands} sub-bands {band.wavelengths_um.tolist()} um, guided modes {band.meta['guided']}, "
              f"L = {band.length_mm:g} mm, coupling {band.coupling_efficiency:.4f}")
    if args.json:
        print(json.dumps({"path": str(path), "coupling_efficiency": model.coupling_efficiency, **m}))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``build --conf FILE [--cache-dir DIR] [--force] [--json]``."""
    parser = argparse.ArgumentParser(prog="rtc model", description="the optical model's cache")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build the optical-model cache of a conf (hcipy)")
    b.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    b.add_argument("--cache-dir", default=None, help="override loop.cache_dir")
    b.add_argument("--force", action="store_true", help="rebuild even if the cache is up to date")
    b.add_argument("--json", action="store_true", help="also print the model's parameters as JSON")
    b.add_argument("--band", action="store_true",
                   help="also build the band model (optics.band_um, rtc.optics.broadband; "
                        "always when optics.camera is band)")
    b.set_defaults(func=_build)
    f = sub.add_parser("figures", help="draw the figures of docs/model.md and print its numbers")
    f.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    f.add_argument("--out", default="docs/figures", help="folder for the PNG files")
    f.set_defaults(func=lambda a: __import__("rtc.optics.figures", fromlist=["main"]).main(a.conf, a.out))
    args = parser.parse_args(argv)
    from rtc.errors import RTCError

    try:
        return args.func(args)
    except (RTCError, ValueError) as exc:
        print(f"rtc model {args.command}: {exc}", file=sys.stderr)
        return 2
