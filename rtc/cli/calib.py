"""``rtc calib ...``: calibration products of a loop.

``synthetic`` computes them from the optical model; ``load DIR`` puts a folder of FITS products
into the running loop after checking every file against the conf (nothing is loaded if one is bad);
``current`` says which generation of the calibration the loop has (``{loop}_calgen``).
``ports`` measures the port map on the camera (rtc.calib.portmap: positions, widths, masks, bad
pixels), ``dark``, ``ref``, ``rm``, ``cm`` measure the rest on the running loop (rtc.calib.measured);
``all`` runs them in order (scripts/calibrate.sh): dark, ref, rm, cm, with ports after the dark where
the conf has no optical model (``camera.simulate: false``) or with ``--ports``. An interrupted step (Ctrl-C, SIGTERM) leaves the
probe channel flat, the parameters it changed restored and the loop's calibration as it was
(exit code 130).
"""

from __future__ import annotations

import argparse
import sys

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
    print(f"loaded into {', '.join(written)} (generation {cal.meta['generation']}, synthetic)")
    return 0


def loop_running(conf) -> bool:
    """True if the loop's reconstructor (mvm) is alive: there is a loop to load into."""
    from rtc.runtime.runctl import loop_pids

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
    print(f"loaded {', '.join(cal.meta['files'])} ({cal.meta['kind']}) into {', '.join(written)} "
          f"(generation {cal.meta['generation']})")
    return 0


def _current(args: argparse.Namespace) -> int:
    import time

    from rtc import config
    from rtc.calib.products import current

    conf = config.load(args.conf)
    g, _ = current(conf)
    age = (time.monotonic_ns() - g.loaded_ns) * 1e-9
    print(f"loop {conf.loop.name}: calibration generation {g.gen}, {g.kind}, {g.nmodes} modes, loaded {age:.0f} s ago; "
          + ", ".join(f"{k} frame {g.cnt[k]}" for k in g.cnt if g.ids[k]))
    return 0


def _settings(conf, args):
    from rtc.calib.acquire import Settings

    return Settings.from_conf(conf, amplitude_rad=args.amplitude, cycles=args.cycles,
                              settle_frames=args.settle, average_frames=args.frames)


def _quiet(args) -> bool:
    return args.quiet or not sys.stderr.isatty()


def _interrupted(step: str, exc: BaseException) -> int:
    print(f"rtc calib {step}: {exc or 'interrupted'}; probe channel flat, loop parameters restored, "
          "the loop's calibration unchanged", file=sys.stderr)
    return 130


def _step(name: str, body):
    """Run one measured step; turn an interruption into one line and exit code 130."""
    def run(args: argparse.Namespace) -> int:
        from rtc import config
        from rtc.calib.session import Interrupted

        conf = config.load(args.conf)
        try:
            return body(conf, args)
        except (Interrupted, KeyboardInterrupt) as exc:
            return _interrupted(name, exc)
    return run


def _dark(conf, args) -> int:
    from rtc.calib.measured import run_dark
    from rtc.errors import CalibrationError

    if not conf.camera.simulate and not getattr(args, "source_off_confirmed", False):
        raise CalibrationError(f"dark: loop {conf.loop.name} has no camera simulator, so the RTC cannot turn the "
                               "source off; turn it off (or cover the lantern), then run rtc calib dark "
                               "--source-off-confirmed")
    cal = run_dark(conf, args.dir, args.frames)
    d = cal.dark
    print(f"dark: {cal.meta['nframes']} frames in {cal.meta['seconds']:.2f} s, mean {d.mean():.3f} ADU, "
          f"range {d.min():.3f}..{d.max():.3f}; loaded into {conf.loop.name}_wfsdark")
    return 0


def _ref(conf, args) -> int:
    from rtc.calib.measured import run_ref

    cal = run_ref(conf, args.dir, args.frames)
    print(f"reference: {cal.meta['nframes']} frames in {cal.meta['seconds']:.2f} s, sum {cal.ref.sum():.4f}, "
          f"ports {cal.ref.min():.4f}..{cal.ref.max():.4f}; loaded into {conf.loop.name}_wfsref")
    return 0


def _rm(conf, args) -> int:
    from rtc.calib.measured import run_rm

    st = _settings(conf, args)
    cal = run_rm(conf, st, args.dir, quiet=_quiet(args))
    sv = cal.sv
    print(f"response matrix: {conf.control.basis} {cal.rm.shape[1]} modes, +-{st.amplitude_rad} rad, "
          f"{st.cycles} cycles x {st.average_frames} frames (settle {st.settle_frames}), "
          f"{cal.meta['seconds']:.2f} s; singular values {sv.max():.3g}..{sv.min():.3g}")
    return 0


def _cm(conf, args) -> int:
    from rtc.calib.measured import run_cm

    running = loop_running(conf)
    cal = run_cm(conf, args.dir, load=running)
    c = conf.control
    how = f"{c.svd_modes} SVD control modes" if c.svd_modes else f"Tikhonov {c.regularisation} (relative)"
    where = (f"loaded into {conf.loop.name}_cmat, {conf.loop.name}_dmmodes" if running
             else "loop not running: nothing loaded")
    sv = cal.sv
    print(f"control matrix: {cal.cmat.shape[0]} modes of {c.basis} {c.nmodes}, {how}; singular values "
          f"{sv.max():.3g}..{sv.min():.3g}, {int((sv >= 0.1 * sv.max()).sum())} above 0.1 of the largest; {where}")
    return 0


def _ports(conf, args) -> int:
    from pathlib import Path

    from rtc.calib.portfig import draw_ports
    from rtc.calib.portmap import run_ports
    from rtc.calib.ports import MIN_SNR

    pm, mean, meta = run_ports(conf, args.dir, args.port_frames,
                               min_snr=args.min_snr if args.min_snr is not None else MIN_SNR)
    fig = draw_ports(pm, mean, Path(conf.loop.run_dir) / "ports.png")
    res = f", layout fit {pm.layout_residual_px:.2f} px RMS" if pm.layout_residual_px is not None else ""
    print(f"ports: {pm.nports} found in {meta['seconds']:.2f} s ({meta['nframes']} frames), sigma "
          f"{pm.sigmas.min():.2f}..{pm.sigmas.max():.2f} px, SNR {pm.snr.min():.0f}..{pm.snr.max():.0f} per frame, "
          f"{int(pm.bad.sum())} bad pixels{res}; ports.fits in {meta['folder']}, loaded into {conf.loop.name}_wfsmask; "
          f"figure {fig}")
    return 0


def _all(conf, args) -> int:
    import time

    t0 = time.monotonic()
    steps = [_dark_all, _ref_all, _rm, _cm]
    if args.ports or not conf.camera.simulate:
        steps.insert(1, _ports_all)
    if not conf.camera.simulate:
        steps.pop(0)  # a real bench: the RTC cannot turn the source off (rtc calib dark --source-off-confirmed)
        print("dark: not measured (on a camera with no simulator the source is yours to turn off: "
              "rtc calib dark --source-off-confirmed before rtc calib all); the one loaded is kept")
    for step in steps:
        step(conf, args)
    print(f"calibration of loop {conf.loop.name} done in {time.monotonic() - t0:.1f} s "
          f"(at {conf.loop.rate_hz:.0f} Hz); FITS in {args.dir or conf.loop.calib_dir}")
    return 0


def _dark_all(conf, args) -> int:
    return _dark(conf, argparse.Namespace(**{**vars(args), "frames": args.dark_frames}))


def _ports_all(conf, args) -> int:
    return _ports(conf, argparse.Namespace(**{**vars(args), "port_frames": args.port_frames}))


def _ref_all(conf, args) -> int:
    return _ref(conf, argparse.Namespace(**{**vars(args), "frames": args.ref_frames}))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--conf", default=None)
    p.add_argument("--dir", default=None, help="calibration folder (default the conf's calib_dir)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _pushpull_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--amplitude", type=float, default=None, help="rad RMS per probe (calibration.amplitude_rad)")
    p.add_argument("--cycles", type=int, default=None, help="push-pull cycles (calibration.cycles)")
    p.add_argument("--settle", type=int, default=None, help="frames dropped after each probe (calibration.settle_frames)")
    p.add_argument("--frames", type=int, default=None, help="frames averaged per push or pull (calibration.average_frames)")


def _ports_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port-frames", type=int, default=None, help="frames averaged (calibration.port_frames)")
    p.add_argument("--min-snr", type=float, default=None, help="smallest per-frame SNR of a port (default 5)")


def _register_measured(csub) -> None:
    d = csub.add_parser("dark", help="source off, average frames -> wfsdark, dark.fits")
    _common(d)
    d.add_argument("--frames", type=int, default=None, help="frames averaged (calibration.dark_frames)")
    d.add_argument("--source-off-confirmed", action="store_true",
                   help="on a camera with no simulator: the source is off (the RTC cannot turn it off)")
    d.set_defaults(func=_step("dark", _dark))
    pt = csub.add_parser("ports", help="find the ports on the camera: positions, widths, masks, bad pixels -> wfsmask, "
                                       "ports.fits")
    _common(pt)
    _ports_flags(pt)
    pt.set_defaults(func=_step("ports", _ports))
    r = csub.add_parser("ref", help="flat DM, loop open, average signals -> wfsref, ref.fits")
    _common(r)
    r.add_argument("--frames", type=int, default=None, help="frames averaged (calibration.ref_frames)")
    r.set_defaults(func=_step("ref", _ref))
    m = csub.add_parser("rm", help="push-pull response matrix of the conf's basis through dm{NN}disp04 -> rm.fits")
    _common(m)
    _pushpull_flags(m)
    m.set_defaults(func=_step("rm", _rm))
    c = csub.add_parser("cm", help="control matrix and modes from rm.fits -> cmat, dmmodes streams and FITS")
    _common(c)
    c.set_defaults(func=_step("cm", _cm))
    a = csub.add_parser("all", help="dark, ref, rm, cm in order on the running loop")
    _common(a)
    _pushpull_flags(a)
    a.add_argument("--dark-frames", type=int, default=None, help="frames for the dark (calibration.dark_frames)")
    a.add_argument("--ref-frames", type=int, default=None, help="frames for the reference (calibration.ref_frames)")
    a.add_argument("--ports", action="store_true", help="measure the ports too on a simulated bench")
    _ports_flags(a)
    a.set_defaults(func=_step("all", _all))


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc calib synthetic|load|current|dark|ref|rm|cm|all``."""
    p = sub.add_parser("calib", help="calibration: synthetic, load, current, dark, ref, rm, cm, all")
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
    cur = csub.add_parser("current", help="the loop's calibration generation in force ({loop}_calgen)")
    cur.add_argument("--conf", default=None)
    cur.set_defaults(func=_current)
    _register_measured(csub)
