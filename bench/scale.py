"""Cost against size: the real chain at 1 kHz as the system grows, beside the machine's bounds.

    scripts/bench.sh --scale [CONF] [--quick] [--seconds S] [--rate 1000]

Each point is CONF with one size changed, run as bench/chain.py runs it (a C camera on the real
libImageStreamIO, wfsproc -> mvm -> ctrl -> dmcomb of a private loop, no camsim):

- WFS signals 19 / 38 / 57 / 133: the conf's schema fixes ``optics.lantern.ports`` at 19, so the
  signal vector (ports x ``optics.detector.spectral_channels``: 1, 2, 3, 7) stands in for lanterns
  of 19 / 37 / 61 / 127 ports, the spot pitch raised to keep the spectra apart and the camera
  window grown to fit them;
- controlled modes 5 / 20 / 100 / 500 (``control.nmodes``);
- DM 50x50 / 64x64 / 96x96 / 128x128 (``optics.dm.actuators``, the pupil's share of it kept).

Per point: each stage's iteration time (its status block: median, p99), CPU, the end-to-end latency,
frames carried of written, and each stage's bound: the bytes it must move over the bandwidth of a
STREAM-like copy, and its flops over the rate of a GEMV, both measured in this run, before and
after the sweep (the better of the two is the machine's: another program's load only lowers it). A
point whose conf does not load or whose loop does not start is recorded with its error.
``--quick``: the smallest and largest of each axis, 2 s each. Writes {run_dir}/bench/scale.json and
{run_dir}/bench/scale.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.chain import CHAIN, chain_loop, milk_dir, one_rate, warm_up
from bench.isio_build import build
from rtc import config
from rtc.config import controlled_modes, wfs_signals
from rtc.optics.detector import FOOTPRINT_SIGMAS

F32 = 4
AXES = {
    "signals": ("optics.detector.spectral_channels", (1, 2, 3, 7)),
    "modes": ("control.nmodes", (5, 20, 100, 500)),
    "dm": ("optics.dm.actuators", (50, 64, 96, 128)),
}


def stream_copy_gbs(mb: int = 64, repeats: int = 10) -> float:
    """Best bandwidth (GB/s, read + write bytes) of a STREAM-like copy of `mb` MB of float64."""
    a = np.ones(mb * 2**20 // 8)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return 2 * a.nbytes / best / 1e9


def gemv_gflops(rows: int = 512, cols: int = 512, calls: int = 2000) -> float:
    """GFLOP/s of a float32 GEMV (numpy's BLAS) on a matrix that fits in cache: the median call."""
    rng = np.random.default_rng(7)
    m = rng.normal(size=(rows, cols)).astype(np.float32)
    x, y = rng.normal(size=cols).astype(np.float32), np.empty(rows, np.float32)
    t = np.empty(calls)
    for i in range(calls):
        a = time.perf_counter_ns()
        np.dot(m, x, out=y)
        t[i] = time.perf_counter_ns() - a
    return 2 * rows * cols / float(np.median(t))


def stage_work(conf) -> dict[str, tuple[float, float]]:
    """(bytes, flops) each stage must move and compute per frame (float32)."""
    npix = int(np.prod(conf.optics.detector.shape))
    m, n, a = wfs_signals(conf), controlled_modes(conf), conf.optics.dm.actuators ** 2
    return {
        "wfsproc": (F32 * (3 * npix + m), 3.0 * npix),  # frame, dark, spot weights in; signals out
        "mvm": (F32 * (n * m + m + n), 2.0 * n * m),    # the control matrix, signals in, modes out
        "ctrl": (F32 * (n * a + a), 2.0 * n * a),       # the modes' DM shapes, the loop channel out
        "dmcomb": (F32 * (8 * a + a), 8.0 * a),         # eight channels in, the DM map out
    }


def bounds_us(conf, gbs: float, gflops: float) -> dict[str, dict]:
    """Each stage's bound (us): the larger of its bytes over `gbs` and its flops over `gflops`."""
    out = {}
    for p, (nbytes, flops) in stage_work(conf).items():
        mem, fl = nbytes / gbs / 1e3, flops / gflops / 1e3
        out[p] = {"bytes": nbytes, "flops": flops, "memory_us": mem, "flops_us": fl, "bound_us": max(mem, fl)}
    return out


def rebound(rows: list[dict], gbs: float, gflops: float) -> None:
    """Each point's stage bounds and ratios again, on `gbs` and `gflops`."""
    for r in rows:
        for st in r.get("stages", {}).values():
            st["memory_us"], st["flops_us"] = st["bytes"] / gbs / 1e3, st["flops"] / gflops / 1e3
            st["bound_us"] = max(st["memory_us"], st["flops_us"])
            st["over_bound"] = (st["iter_median_us"] or 0) / st["bound_us"]


def points(quick: bool) -> list[tuple[str, int]]:
    return [(axis, v) for axis, (_, values) in AXES.items() for v in ((values[0], values[-1]) if quick else values)]


def overrides(base_conf, axis: str, value: int) -> dict:
    key = AXES[axis][0]
    out = {key: value}
    if axis == "signals" and value > 1:  # channels apart from the next port's, the window to fit the spots
        det = base_conf.optics.detector
        pitch = max(float(det.spot_pitch_px), value * float(det.channel_pitch_px) + 3 * float(det.spot_sigma_px))
        half = math.ceil(FOOTPRINT_SIGMAS * float(det.spot_sigma_px) + 0.5)
        side = math.ceil(4 * pitch + (value - 1) * float(det.channel_pitch_px) + 2 * half + 3)
        out.update({"optics.detector.spot_pitch_px": pitch, "optics.detector.shape": [side, side]})
    if axis == "dm":  # the pupil keeps its share of the grid
        d = base_conf.optics.dm
        out["optics.dm.actuators_across_pupil"] = round(d.actuators_across_pupil * value / d.actuators, 1)
    return out


def run_point(base: str, peer: str, axis: str, value: int, rate: float, seconds: float, folder: Path,
              gbs: float, gflops: float) -> dict:
    rec = {"axis": axis, "value": value}
    try:
        with chain_loop(base, folder / f"{axis}{value}", overrides(config.load(base), axis, value)) as (conf, pids):
            warm_up(conf, peer)
            r = one_rate(conf, peer, rate, seconds, pids)
            b = bounds_us(conf, gbs, gflops)
            rec.update(signals=wfs_signals(conf), modes=controlled_modes(conf), dm=conf.optics.dm.actuators,
                       window=list(conf.optics.detector.shape), **r,
                       stages={p: {**b[p], "iter_median_us": r["iter_us"][p]["median"],
                                   "iter_p99_us": r["iter_us"][p]["p99"], "cpu_percent": r["cpu_percent"][p],
                                   "over_bound": (r["iter_us"][p]["median"] or 0) / b[p]["bound_us"]}
                               for p in CHAIN})
    except Exception as exc:  # a size the conf refuses or the loop cannot run: recorded, the sweep goes on
        rec["error"] = f"{type(exc).__name__}: {exc}"
    return rec


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(AXES), figsize=(4.2 * len(AXES), 3.6), sharey=True)
    for ax, axis in zip(axs, AXES):
        got = [r for r in rows if r["axis"] == axis and "error" not in r]
        x = [r[axis] for r in got]
        for k, p in enumerate(CHAIN):
            c = f"C{k}"
            ax.loglog(x, [r["stages"][p]["iter_median_us"] or np.nan for r in got], "o-", color=c, label=p)
            ax.loglog(x, [r["stages"][p]["bound_us"] for r in got], ":", color=c)
        ax.loglog(x, [r["e2e_median_us"] for r in got], "ks-", label="end to end")
        ax.set_xlabel({"signals": "WFS signals", "modes": "controlled modes", "dm": "DM actuators across"}[axis])
        ax.grid(True, which="both", alpha=0.3)
    axs[0].set_ylabel("us per frame (median; dotted: bound)")
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--c-relay", default=None, help="unused (scripts/bench.sh passes it)")
    ap.add_argument("--quick", action="store_true", help="the ends of each axis, 2 s each")
    ap.add_argument("--seconds", type=float, default=None, help="s per point (default 10, --quick 2)")
    ap.add_argument("--rate", type=float, default=1000.0, help="camera rate, Hz")
    ap.add_argument("--only", default="", help="axes to sweep (comma-separated of signals, modes, dm; default all)")
    ap.add_argument("--out", default=None, help="JSON (default {run_dir}/bench/scale.json of CONF)")
    a = ap.parse_args(argv)
    only = [x for x in a.only.split(",") if x]
    if any(x not in AXES for x in only):
        ap.error(f"--only {a.only!r}: axes are {', '.join(AXES)}")
    if not 10.0 <= a.rate <= 100000.0:
        ap.error(f"--rate {a.rate}: want 10..100000 Hz")
    seconds = a.seconds or (2.0 if a.quick else 10.0)
    conf = config.load(a.conf)
    out = Path(a.out) if a.out else Path(conf.loop.run_dir) / "bench" / "scale.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    gbs, gflops = stream_copy_gbs(), gemv_gflops()
    print(f"bounds: copy {gbs:.1f} GB/s, GEMV {gflops:.1f} GFLOP/s", flush=True)
    rows = []
    with milk_dir(), tempfile.TemporaryDirectory(prefix="plwfs-scale-") as tmp:
        peer = build(Path(tmp) / "isio").peer
        for axis, value in points(a.quick):
            if only and axis not in only:
                continue
            print(f"{axis} {value}: {seconds:.0f} s at {a.rate:.0f} Hz ...", flush=True)
            rows.append(run_point(a.conf, peer, axis, value, a.rate, seconds, Path(tmp), gbs, gflops))
            if "error" in rows[-1]:
                print(f"  {rows[-1]['error']}", flush=True)
    gbs_after, gflops_after = stream_copy_gbs(), gemv_gflops()
    rebound(rows, max(gbs, gbs_after), max(gflops, gflops_after))  # the machine's best of the two measurements
    print(f"\n{'point':14s} {'carried':>8s} {'e2e med':>8s}" + "".join(f" {p + ' it/bound us':>22s}" for p in CHAIN))
    for r in rows:
        if "error" in r:
            print(f"{r['axis']} {r['value']:<8d} {r['error']}")
            continue
        cells = "".join(f" {r['stages'][p]['iter_median_us'] or 0:10.1f}/{r['stages'][p]['bound_us']:<8.2f}"
                        f"{r['cpu_percent'][p]:3.0f}%" for p in CHAIN)
        print(f"{r['axis']:7s} {r['value']:<6d} {r['processed_fraction']:8.4f} {r['e2e_median_us']:8.1f}{cells}")
    load = os.getloadavg()
    print(f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(), "cpus": os.cpu_count(),
              "loadavg": list(load), "rate_hz": a.rate, "seconds": seconds, "conf": str(conf.path),
              "copy_gbs": [gbs, gbs_after], "gemv_gflops": [gflops, gflops_after], "points": rows}
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out}")
    if any("error" not in r for r in rows):
        figure(rows, out.with_suffix(".png"))
        print(f"wrote {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
