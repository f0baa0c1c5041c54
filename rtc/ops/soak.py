"""The soak (scripts/soak.sh): the loop closed for a long time, watched every minute.

Starts the loop with the gateway (telemetry on) and the AR(1) disturbance (processes.disturb, the
conf's disturb section), loads the synthetic calibration, closes the loop, and every
``--every`` seconds samples per process: resident memory (VmRSS), missed frames, frames written by
its output stream. Beside the loop, for the whole run, a bare C sleeper (``bench/timer_probe.c``,
SCHED_FIFO at camsim's priority, the loop's period) measures the machine's own noise: the
periods it overslept are the frames any process of this machine would miss. It fails (exit 1)
if memory grows, a stream counter stops, or a process misses more than 0.1% of the frames *and*
more than twice the sleeper's fraction; figures go to ``{run_dir}/soak.json`` (docs/reliability.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import streams
from rtc import config
from rtc.runtime import runctl
from rtc.errors import RTCError
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import dm_channel, dm_output, stream_name
from rtc.ops.smoke import save_figures

__all__ = ["main", "run_soak"]

PROCS = ("dmcomb", "camsim", "wfsproc", "mvm", "ctrl", "gateway", "disturb")
RT = ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb", "disturb")


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def _outputs(conf) -> dict[str, str]:
    return {"camsim": stream_name(conf, "wfsim"), "wfsproc": stream_name(conf, "wfssig"),
            "mvm": stream_name(conf, "modeval"), "ctrl": stream_name(conf, "modecmd"),
            "dmcomb": dm_output(conf), "disturb": dm_channel(conf, 3)}


def sample(conf, pids: dict[str, int], outs: dict[str, streams.Stream]) -> dict:
    row = {"t": time.monotonic()}
    for p in PROCS:
        snap = StatusBlock.open(conf.loop.name, p).snapshot()
        row[p] = {"rss_kib": rss_kib(pids[p]), "missed": snap["missed_frames"],
                  "loop_count": snap["loop_count"], "alive": snap["alive"],
                  "written": outs[p].cnt if p in outs else None}
    return row


PROBE = Path(__file__).resolve().parents[2] / "build" / "timer_probe"
NOISE_FACTOR = 2.0  # a process may miss up to this many times the bare sleeper's fraction


def start_probe(conf, seconds: float, out: Path) -> subprocess.Popen | None:
    """The bare C sleeper for `seconds` at camsim's priority and the loop's period (None if not built)."""
    if not PROBE.exists():
        print(f"soak: {PROBE} not built (scripts/soak.sh builds it): no machine-noise figure", file=sys.stderr)
        return None
    cmd = [str(PROBE), f"{seconds:.0f}", f"{1e6 / conf.loop.rate_hz:.3f}", "0", str(out)]
    if conf.loop.rt_priority:
        cmd = ["chrt", "-f", str(min(conf.loop.rt_priority + 1, 99))] + cmd
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def probe_noise(path: Path, period_ns: int) -> dict:
    """Wakes, periods overslept ("missed") and lateness figures of a timer_probe record."""
    rec = np.fromfile(path, np.int64).reshape(-1, 3)
    late = rec[:, 1]
    missed = int(np.sum(np.maximum(late, 0) // period_ns))
    slots = len(late) + missed
    return {"wakes": int(len(late)), "missed": missed, "missed_fraction": missed / max(slots, 1),
            "late_us_median": float(np.median(late) / 1e3), "late_us_p99": float(np.percentile(late, 99) / 1e3),
            "late_us_max": float(late.max() / 1e3), "wakes_late_over_1_period": int(np.sum(late > period_ns))}


def run_soak(conf, minutes: float, every: float) -> dict:
    from rtc.calib.products import load_into_loop
    from rtc.calib.synthetic import synthetic_calibration

    runctl.start(conf, PROCS)
    rows = []
    try:
        load_into_loop(conf, synthetic_calibration(conf))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        ctrl.close()
        pids = runctl.loop_pids(conf)
        outs = {p: streams.open(n) for p, n in _outputs(conf).items()}
        time.sleep(min(every, 30.0))  # settle before the first sample
        t_end = time.monotonic() + minutes * 60
        probe_file = Path(conf.loop.run_dir) / "soak_probe.bin"
        probe = start_probe(conf, minutes * 60, probe_file)
        while True:
            rows.append(sample(conf, pids, outs))
            r = rows[-1]
            print(f"{(r['t'] - rows[0]['t']) / 60:6.1f} min  " + "  ".join(
                f"{p} {r[p]['rss_kib'] / 1024:.0f}MiB m{r[p]['missed']}" for p in PROCS), flush=True)
            if time.monotonic() >= t_end:
                break
            time.sleep(min(every, max(t_end - time.monotonic(), 0.0)))
        for s in outs.values():
            s.close()
        noise = None
        if probe is not None:
            try:
                _, err = probe.communicate(timeout=every + 120)  # it ends once it has made its wakes
                noise = probe_noise(probe_file, int(round(1e9 / conf.loop.rate_hz))) if probe.returncode == 0 else None
                if noise is None:
                    print(f"soak: timer_probe failed: {err.strip()}", file=sys.stderr)
            except subprocess.TimeoutExpired:
                probe.kill()
                print("soak: timer_probe did not end: no machine-noise figure", file=sys.stderr)
    finally:
        runctl.stop(conf, quiet=True)
    return summarise(conf, rows, minutes, noise)


def summarise(conf, rows: list[dict], minutes: float, noise: dict | None = None) -> dict:
    first, last = rows[0], rows[-1]
    dt = last["t"] - first["t"]
    frames = max(last["camsim"]["loop_count"] - first["camsim"]["loop_count"], 1)
    out = {"minutes": dt / 60, "rate_hz": frames / dt if dt > 0 else 0.0, "samples": len(rows), "per_process": {}}
    ok_mem = ok_count = ok_missed = True
    allowed = max(1e-3, NOISE_FACTOR * noise["missed_fraction"]) if noise else 1e-3
    out["machine_noise"] = noise
    for p in PROCS:
        rss = np.array([r[p]["rss_kib"] for r in rows], float)
        growth = (rss[-1] - rss[min(1, len(rss) - 1)]) / 1024  # after the first minute's warm-up
        missed = last[p]["missed"] - first[p]["missed"]
        stalled = [i for i in range(1, len(rows))
                   if rows[i][p]["written"] is not None and rows[i][p]["written"] == rows[i - 1][p]["written"]]
        out["per_process"][p] = {"rss_mib_first": rss[0] / 1024, "rss_mib_last": rss[-1] / 1024,
                                 "rss_growth_mib": growth, "missed": missed,
                                 "missed_fraction": missed / frames if p in RT else None,
                                 "stalled_samples": stalled, "alive": last[p]["alive"]}
        ok_mem &= growth < 5.0
        ok_count &= not stalled and last[p]["alive"]
        if p in RT:
            ok_missed &= missed / frames < allowed
    label = (f"missed frames < {100 * allowed:.3f}% (0.1%, or {NOISE_FACTOR:g}x the bare sleeper's "
             f"{100 * noise['missed_fraction']:.3f}%)" if noise else "missed frames < 0.1%")
    out["checks"] = {"no memory growth (< 5 MiB)": bool(ok_mem), "no stream counter stopped": bool(ok_count),
                     label: bool(ok_missed)}
    out["passed"] = all(out["checks"].values())
    out["rows"] = rows
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/soak.sh", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--every", type=float, default=60.0, help="s between samples")
    ap.add_argument("--json", default=None, help="default {run_dir}/soak.json")
    a = ap.parse_args(argv)
    try:
        conf = config.load(a.conf)
        res = run_soak(conf, a.minutes, a.every)
    except RTCError as exc:
        print(f"soak: error: {exc}", file=sys.stderr)
        return 2
    print(f"\n{res['minutes']:.1f} min at {res['rate_hz']:.1f} Hz, {res['samples']} samples")
    for p, v in res["per_process"].items():
        frac = f" ({100 * v['missed_fraction']:.4f}%)" if v["missed_fraction"] is not None else ""
        print(f"  {p:8s} RSS {v['rss_mib_first']:6.1f} -> {v['rss_mib_last']:6.1f} MiB (growth "
              f"{v['rss_growth_mib']:+.2f}), missed {v['missed']}{frac}, stalled samples {len(v['stalled_samples'])}")
    if res["machine_noise"]:
        n = res["machine_noise"]
        print(f"  machine (bare C sleeper, {n['wakes']} wakes): missed {n['missed']} "
              f"({100 * n['missed_fraction']:.4f}%), late median {n['late_us_median']:.0f} us, "
              f"p99 {n['late_us_p99']:.0f} us, max {n['late_us_max']:.0f} us")
    for name, ok in res["checks"].items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return save_figures(res, a.json, Path(conf.loop.run_dir) / "soak.json")


if __name__ == "__main__":
    raise SystemExit(main())
