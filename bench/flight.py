"""Flight-recorder benchmark: codecs on the loop's own frames, and the loop with and without the recorder.

    python -m bench.flight --c-relay EXE [--seconds 60] [--codec-seconds 5]

On a private copy of the conf (its own loop name, DM, run folder and zenoh port: never the
default loop), it runs the closed loop with the disturbance on, then:

1. records ``logger.flight_streams`` for ``--codec-seconds`` in memory and compresses them in
   chunks of ``logger.chunk_frames`` with every codec of `rtc.flight.codec`: bytes per second and
   ratio per stream, and the compression speed (MB/s of raw data, one core);
2. measures the loop's latency (`bench.bench_loop.measure`) for ``--seconds`` without the logger,
   then starts the logger (flight recorder on, the conf's codec) and measures again: latency, missed
   frames, the logger's CPU, its frames, bytes, ratio and frames lost; the C relay of the same hops
   before and after, in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench.bench_loop import RT, c_relay, cpu_ticks, measure, row
from rtc import config
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.flight import codec as codecs
from rtc.flight.recorder import flight_streams
from rtc.ops import record as rec
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl


def private_conf(base: str | None, folder: Path, port: int) -> config.Section:
    data = config.raw(base)
    data["loop"].update(name="flbench", dm_index=87, run_dir=str(folder / "run"), calib_dir=str(folder / "run/calib"))
    data["zenoh"]["listen"] = f"tcp/127.0.0.1:{port}"
    path = folder / "flbench.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def codec_table(conf, seconds: float) -> dict:
    """Each codec on `seconds` of the flight streams, in chunks of logger.chunk_frames."""
    recs = rec.record(conf, flight_streams(conf), seconds=seconds)
    k = conf.logger.chunk_frames
    out = {}
    for name, r in recs.items():
        raw_s = (r.write_time_ns[-1] - r.write_time_ns[0]) * 1e-9
        row_ = {"frames": len(r), "raw_bytes_per_s": (r.data.nbytes + r.stamps.nbytes) / raw_s, "codecs": {}}
        for c in codecs.CODECS[1:]:
            cid, comp, cpu = codecs.codec_id(c), 0, 0
            for i in range(0, len(r), k):
                blob = np.ascontiguousarray(r.stamps[i:i + k]).tobytes() + np.ascontiguousarray(r.data[i:i + k]).tobytes()
                t0 = time.thread_time_ns()
                comp += len(codecs.compress(cid, blob, conf.logger.level, r.data.dtype.itemsize))
                cpu += time.thread_time_ns() - t0
            raw = r.data.nbytes + r.stamps.nbytes
            row_["codecs"][c] = {"ratio": raw / comp, "bytes_per_s": comp / raw_s, "mb_per_cpu_s": raw / 1e6 / (cpu * 1e-9)}
        out[name] = row_
    return out


def _logger_figures(conf, pid: int, c0: int, t0: float) -> dict:
    st = StatusBlock.open(conf.loop.name, "logger").snapshot()
    ex = st["extra"]
    return {"cpu_percent": 100.0 * (cpu_ticks(pid) - c0) / os.sysconf("SC_CLK_TCK") / (time.monotonic() - t0),
            **{k: ex.get(k) for k in ("flight_frames", "flight_mb", "flight_ratio", "flight_lost", "flight_paused")}}


def run(conf, seconds: float, codec_seconds: float) -> dict:
    runctl.start(conf, (*RT, "disturb"), timeout=300.0)
    try:
        load_into_loop(conf, synthetic_calibration(conf))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        ctrl.close()
        time.sleep(2.0)
        print(f"codecs on {codec_seconds:g} s of {', '.join(flight_streams(conf))} ...", flush=True)
        table = codec_table(conf, codec_seconds)
        print(f"loop without the recorder, {seconds:g} s ...", flush=True)
        without = measure(conf, seconds)
        pid = runctl.start(conf, ("logger",), timeout=120.0)["logger"]
        time.sleep(3.0)  # the recorder past its start
        c0, t0 = cpu_ticks(pid), time.monotonic()
        print(f"loop with the recorder ({conf.logger.codec}), {seconds:g} s ...", flush=True)
        with_ = measure(conf, seconds)
        logger = _logger_figures(conf, pid, c0, t0)
    finally:
        runctl.stop(conf, quiet=True)
    return {"codecs": table, "without": without, "with": with_, "logger": logger}


def report(res: dict, c_before: dict, c_after: dict, conf) -> None:
    print(f"\ncodecs, chunks of {conf.logger.chunk_frames} frames, level {conf.logger.level}:")
    print(f"  {'stream':16s} {'raw kB/s':>10s} " + " ".join(f"{c + ' ratio':>12s} {c + ' kB/s':>11s} {'MB/cpu-s':>9s}"
                                                         for c in codecs.CODECS[1:]))
    for name, r in res["codecs"].items():
        cells = " ".join(f"{v['ratio']:12.2f} {v['bytes_per_s'] / 1e3:11.1f} {v['mb_per_cpu_s']:9.0f}"
                         for v in r["codecs"].values())
        print(f"  {name:16s} {r['raw_bytes_per_s'] / 1e3:10.1f} {cells}")
    print("\nlatency                      median       p99     p99.9       max   (us)")
    print(row("C relay, before", c_before))
    print(row("C relay, after", c_after))
    for k in ("without", "with"):
        r = res[k]
        print(row(f"loop {k} the recorder", r["e2e"]) + f"   missed {sum(r['missed'].values())}, "
              f"loop CPU {sum(r['cpu_percent'].values()):.0f} %")
    lg = res["logger"]
    print(f"\nlogger: CPU {lg['cpu_percent']:.1f} %, {lg['flight_frames']:.0f} frames, {lg['flight_mb']:.1f} MB, "
          f"ratio {lg['flight_ratio']:.2f}, frames lost {lg['flight_lost']:.0f}, paused {lg['flight_paused']:.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.flight", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=None, help="conf copied (default conf/plwfs.yaml)")
    ap.add_argument("--c-relay", required=True, help="the C relay (scripts/bench.sh builds it: bench/c_relay.c)")
    ap.add_argument("--seconds", type=float, default=60.0, help="s of each latency run (with, without)")
    ap.add_argument("--codec-seconds", type=float, default=5.0)
    ap.add_argument("--port", type=int, default=17917, help="the private loop's zenoh port")
    ap.add_argument("--out", default=None, help="JSON of every figure")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="flbench") as tmp:
        conf = private_conf(a.conf, Path(tmp), a.port)
        runctl.prepare(conf)
        rate, frames, prio = conf.loop.rate_hz, int(conf.loop.rate_hz * min(a.seconds, 20.0)), conf.loop.rt_priority
        c_before = c_relay(a.c_relay, rate, frames, prio)
        res = run(conf, a.seconds, a.codec_seconds)
        c_after = c_relay(a.c_relay, rate, frames, prio)
        report(res, c_before, c_after, conf)
    res.update(c_relay_before=c_before, c_relay_after=c_after, loadavg=os.getloadavg(),
               time=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1, default=float) + "\n")
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
