"""The headless smoke loop (scripts/smoke.sh): the whole loop at 1 kHz, closed on a static aberration.

It starts every process on the conf, loads the synthetic calibration, injects a static 0.3 rad RMS
mix of tilt and defocus through DM channel 02, closes the loop, runs for ``--seconds`` and fails
(exit 1) unless

- the camera ran within 1% of the conf's rate,
- every process kept up: missed frames after the warm-up under 0.5% of the frames,
- the true residual (pupil phase RMS of ``dm{NN}disp``) fell under 10% of the injection,
- stopping left no process, segment or semaphore of the loop behind.

It prints each figure and writes them as JSON to ``{run_dir}/smoke.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.params import ParamBlock, StatusBlock, list_processes
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

__all__ = ["main", "run_smoke", "save_figures"]

RT_PROCS = ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb")


def _snap(conf) -> dict[str, dict]:
    return {p: StatusBlock.open(conf.loop.name, p).snapshot() for p in RT_PROCS}


def leftovers(conf) -> list[str]:
    """What of the loop is still in /dev/shm or running (should be nothing after a stop)."""
    left = [f"stream {n}" for n in runctl.loop_streams(conf)]
    left += [f"blocks {conf.loop.name}.{p}" for p in list_processes(conf.loop.name)]
    left += [f"process {p} pid {pid}" for p, pid in runctl.loop_pids(conf).items()]
    return left


def run_smoke(conf, seconds: float = 20.0, warmup: float = 3.0, amplitude: float = 0.3) -> dict:
    """Run the smoke loop and return its figures (``passed`` says whether every check held)."""
    from rtc import optics
    from rtc.calib.products import load_into_loop
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.control.inject import modal_surface, write_channel

    procs = tuple(p for p in runctl.LOOP_PROCS if p != "gateway")
    runctl.start(conf, procs)
    try:
        model = optics.load_model(conf)
        load_into_loop(conf, synthetic_calibration(conf, model))
        zern = optics.modes.zernike(model, 3)  # Noll 2, 3, 4: tilt, tip, defocus
        inj = {2: amplitude / np.sqrt(2), 4: amplitude / np.sqrt(2)}
        write_channel(conf, 2, modal_surface(zern, inj, first_index=2))
        dm = streams.open(dm_output(conf))
        time.sleep(0.5)
        injected = model.phase_rms(dm.read().data)
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        time.sleep(warmup)
        s0, t0 = _snap(conf), time.monotonic()
        resid = []
        while time.monotonic() - t0 < seconds:
            time.sleep(0.1)
            if time.monotonic() - t0 > seconds - 2.0:
                resid.append(model.phase_rms(dm.read().data))
        s1, t1 = _snap(conf), time.monotonic()
        dm.close()
        ctrl.close()
    finally:
        runctl.stop(conf, quiet=True)
    left = leftovers(conf)

    frames = s1["camsim"]["loop_count"] - s0["camsim"]["loop_count"]
    rate = frames / (t1 - t0)
    missed = {p: s1[p]["missed_frames"] - s0[p]["missed_frames"] for p in RT_PROCS}
    counts = {p: s1[p]["loop_count"] - s0[p]["loop_count"] for p in RT_PROCS}
    residual = float(np.mean(resid)) if resid else float("nan")
    out = {
        "seconds": t1 - t0,
        "rate_hz": rate,
        "rate_target_hz": conf.loop.rate_hz,
        "rate_error": abs(rate / conf.loop.rate_hz - 1.0),
        "frames": counts,
        "missed": missed,
        "missed_fraction": {p: missed[p] / max(frames, 1) for p in RT_PROCS},
        "injected_rad": injected,
        "residual_rad": residual,
        "residual_fraction": residual / injected if injected > 0 else float("nan"),
        "expected_fraction": 1 - conf.control.gain / (1 - conf.control.leak + conf.control.gain),
        "iter_us_p99": {p: s1[p]["iter_us_p99"] for p in RT_PROCS},
        "leftovers": left,
    }
    out["checks"] = {
        "rate within 1%": out["rate_error"] < 0.01,
        "missed under 0.5%": all(v < 0.005 for v in out["missed_fraction"].values()),
        "residual under 10%": out["residual_fraction"] < 0.10,
        "nothing left behind": not left,
    }
    out["passed"] = all(out["checks"].values())
    return out


def _report(res: dict) -> None:
    print(f"camera rate   {res['rate_hz']:.2f} Hz (target {res['rate_target_hz']:.0f}, error {100 * res['rate_error']:.3f}%)")
    for p in RT_PROCS:
        print(f"{p:8s} frames {res['frames'][p]:7d}  missed {res['missed'][p]:5d} "
              f"({100 * res['missed_fraction'][p]:.3f}%)  iter p99 {res['iter_us_p99'][p]:.0f} us")
    print(f"injected      {res['injected_rad']:.4f} rad RMS")
    print(f"residual      {res['residual_rad']:.4f} rad RMS = {100 * res['residual_fraction']:.2f}% "
          f"of the injection (gain/leak predict {100 * res['expected_fraction']:.2f}%)")
    print(f"left behind   {', '.join(res['leftovers']) or 'nothing'}")
    for name, ok in res["checks"].items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")


def save_figures(res: dict, json_path: str | None, default: Path) -> int:
    """Write a run's figures as JSON (to `json_path`, else `default`), say where; the exit code."""
    path = Path(json_path) if json_path else default
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1, default=float))
    print(f"figures in {path}")
    return 0 if res["passed"] else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/smoke.sh", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", help="write the figures here (default {run_dir}/smoke.json)")
    args = ap.parse_args(argv)
    try:
        conf = config.load(args.conf)
        res = run_smoke(conf, args.seconds)
    except RTCError as exc:
        print(f"smoke: error: {exc}", file=sys.stderr)
        return 2
    _report(res)
    return save_figures(res, args.json, Path(conf.loop.run_dir) / "smoke.json")


if __name__ == "__main__":
    raise SystemExit(main())
