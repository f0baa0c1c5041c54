"""``rtc calib ...``: calibration products of a loop.

``synthetic`` computes them from the optical model; ``load DIR`` puts a folder of FITS products
into the running loop after checking every file against the conf (nothing is loaded if one is bad).
"""

from __future__ import annotations

import argparse

__all__ = ["register"]


def _synthetic(args: argparse.Namespace) -> int:
    from rtc import config
    from rtc.calib.products import load_into_loop, write_products
    from rtc.calib.synthetic import synthetic_calibration

    conf = config.load(args.conf)
    cal = synthetic_calibration(conf)
    folder = write_products(conf, cal, args.out)
    print(f"synthetic calibration: {cal.cmat.shape[0]} modes of {conf.control.basis}, "
          f"singular values {cal.sv.max():.3g}..{cal.sv.min():.3g}; FITS in {folder}")
    if args.no_load:
        return 0
    if not loop_running(conf):
        print(f"loop {conf.loop.name} is not running: nothing loaded (start it, then: rtc calib load {folder})")
        return 0
    written = load_into_loop(conf, cal)
    print(f"loaded into {', '.join(written)}")
    return 0


def loop_running(conf) -> bool:
    """True if the loop's reconstructor (mvm) is alive: there is a loop to load into."""
    from rtc.runctl import loop_pids

    return "mvm" in loop_pids(conf)


def _load(args: argparse.Namespace) -> int:
    from rtc import config
    from rtc.calib.products import load_into_loop, read_products
    from rtc.errors import CalibrationError

    conf = config.load(args.conf)
    cal = read_products(args.folder, conf)
    if not loop_running(conf):
        raise CalibrationError(f"loop {conf.loop.name} is not running: start it first (scripts/start.sh)")
    written = load_into_loop(conf, cal)
    print(f"loaded {', '.join(cal.meta['files'])} into {', '.join(written)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc calib synthetic|load``."""
    p = sub.add_parser("calib", help="calibration: synthetic, load (and the measured steps)")
    csub = p.add_subparsers(dest="calib_command", metavar="STEP")
    s = csub.add_parser("synthetic", help="calibration from the optical model's Jacobian")
    s.add_argument("--conf", default=None)
    s.add_argument("--out", default=None, help="folder for the FITS files (default the conf's calib_dir)")
    s.add_argument("--no-load", action="store_true", help="write the files only, do not load them")
    s.set_defaults(func=_synthetic)
    ld = csub.add_parser("load", help="load a folder of FITS products into the running loop")
    ld.add_argument("folder")
    ld.add_argument("--conf", default=None)
    ld.set_defaults(func=_load)
