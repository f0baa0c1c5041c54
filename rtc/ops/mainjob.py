"""The main job (scripts/run.sh): start the loop, calibrate, inject, close, watch, stop.

1. start every process of the conf (the optical model is built first if this conf has none);
2. calibrate: the measured products in the conf's calib_dir if they fit this conf, otherwise the
   synthetic calibration from the optical model;
3. inject a static aberration through DM channel 02 (``--inject``, Noll:rad, default tilt and
   defocus, 0.3 rad RMS together) and measure the residual with the loop open;
4. close the loop and show a live status table (rate, iteration time, missed frames, latency per
   process; residual before and now) until Ctrl-C or ``--seconds``;
5. stop everything, leaving no process, segment or semaphore behind.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np

import streams
from rtc import config
from rtc.errors import CalibrationError, RTCError
from rtc.ops.smoke import leftovers
from rtc.params import ParamBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

__all__ = ["main"]


def _calibrate(conf, model) -> str:
    from rtc.calib.products import load_into_loop, read_products
    from rtc.calib.synthetic import synthetic_calibration

    try:
        cal = read_products(conf.loop.calib_dir, conf)
        load_into_loop(conf, cal)
        return f"measured calibration from {conf.loop.calib_dir}"
    except CalibrationError as exc:
        load_into_loop(conf, synthetic_calibration(conf, model))
        return f"synthetic calibration from the optical model ({exc})"


def _panel(conf, before: float, now: float, rows, t_closed: float, width: int | None):
    from rtc.ops.statusview import records_from_rows, renderable

    frac = now / before if before > 0 else float("nan")
    expect = 1 - conf.control.gain / (1 - conf.control.leak + conf.control.gain)
    footer = (f"loop closed for {time.monotonic() - t_closed:5.1f} s; residual (pupil phase RMS on the DM): "
              f"open {before:.4f} rad -> closed {now:.4f} rad = {100 * frac:.1f}% (gain {conf.control.gain}, "
              f"leak {conf.control.leak} predict {100 * expect:.1f}%); Ctrl-C stops")
    return renderable(records_from_rows(rows), width, runctl.status_title(conf), footer)


def run(conf, seconds: float | None, inject: str, dashboard: bool = False) -> int:
    from rich.console import Console
    from rich.live import Live

    from rtc import optics
    from rtc.control.inject import modal_surface, parse_modes, write_channel
    from rtc.ops.statusview import terminal_width

    width = terminal_width()
    console = Console(highlight=False, width=width or 10_000)
    amps = parse_modes(inject)
    console.print(f"starting loop {conf.loop.name} ({conf.path}) ...")
    runctl.start(conf)
    dash = None
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *a: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *a: stop.update(now=True))
    try:
        if dashboard:  # the live page (docs/dashboard.md), a zenoh client of the gateway just started
            from rtc.dashboard import launch

            dash, url = launch.start(conf)
            console.print(f"dashboard at {url}")
        model = optics.load_model(conf)
        console.print(_calibrate(conf, model))
        zern = optics.modes.zernike(model, max(amps) - 1)
        write_channel(conf, 2, modal_surface(zern, amps, first_index=2))
        console.print(f"injected Zernike (Noll:rad) {inject} on channel 02")
        dm = streams.open(dm_output(conf))
        time.sleep(0.5)
        before = model.phase_rms(dm.read().data)
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        t_closed = time.monotonic()
        with Live(console=console, refresh_per_second=4) as live:
            while not stop["now"] and (seconds is None or time.monotonic() - t_closed < seconds):
                now = model.phase_rms(dm.read().data)
                live.update(_panel(conf, before, now, runctl.status_rows(conf), t_closed, width))
                time.sleep(0.25)
        if width is None:  # piped: rich leaves the last table without its line end
            console.print()
        ctrl.close()
        dm.close()
    finally:
        console.print("stopping ...")
        if dash is not None:
            from rtc.dashboard import launch

            launch.stop(dash)
        runctl.stop(conf, quiet=True)
    left = leftovers(conf)
    if left:
        console.print(f"loop {conf.loop.name} stopped, but left behind: {', '.join(left)}")
        return 1
    console.print(f"loop {conf.loop.name} stopped; nothing left behind")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/run.sh", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    ap.add_argument("--inject", default=f"2:{0.3 / np.sqrt(2):.4f},4:{0.3 / np.sqrt(2):.4f}",
                    help="static Zernike injection on channel 02, NOLL:RAD,... (default tilt + defocus)")
    ap.add_argument("--dashboard", action="store_true", help="also serve the live dashboard (docs/dashboard.md)")
    args = ap.parse_args(argv)
    try:
        return run(config.load(args.conf), args.seconds, args.inject, dashboard=args.dashboard)
    except (RTCError, ValueError) as exc:
        print(f"run: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
