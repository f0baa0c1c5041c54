"""Loop benchmark: latency, jitter, missed frames, CPU and headroom of the real processes.

Runs the loop's five RT processes on CONF with the loop closed, and reads everything off the
streams' source stamps (no instrumentation inside the processes):

- end-to-end latency: camsim writes frame k -> dmcomb writes the DM map derived from frame k
  (``dm{NN}disp`` write time minus its source time), median, p99, p99.9, max;
- per hop (wfsim -> wfssig -> modeval -> dm{NN}disp01 -> dm{NN}disp), joined on the camera
  frame counter each stream carries;
- with ImageStreamIO edges (conf/cacao.yaml: `hop_streams`), the same definition on the streams a
  CACAO camera and DM driver see: the camera hop is the ImageStreamIO ``camera.stream`` (its
  ``writetime``, its ``cnt0``) and the DM hop the ImageStreamIO ``dm{NN}disp`` (its ``writetime``
  minus its ``atime``, the camera frame's write time; its trace entry names that frame's ``cnt0``);
- the C relay of the same number of hops at the same rate, before and after, and the ratios;
- camsim's frame-period jitter (deviation of the wfsim write times from the frame grid);
- missed frames per process; CPU per process (from /proc) and in total;
- the highest camera rate the loop sustains for 10 s with no missed frame (a search).

A recorder process (this one, at a lower real-time priority than the loop) holds one semaphore
on the project's streams (one thread) and one of each ImageStreamIO stream (a thread each) and
keeps each frame's stamps. Run it through scripts/bench.sh.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

import streams
from bench.bench_streams import run_c
from bench.memory import smaps
from rtc import config, edges
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output, stream_name
from streams import isio
from streams import layout as L
from streams.isio_admin import PREFIX as ISIO

RT = ("camsim", "wfsproc", "mvm", "ctrl", "dmcomb")
_SEQ, _WT, _SC, _ST = L.WORD_SEQ, L.WORD_WRITE_TIME, L.WORD_SOURCE_CNT, L.WORD_SOURCE_TIME
HOPS = ("wfsim", "wfssig", "modeval", "loopch", "dm")


def pct(x_us: np.ndarray) -> dict:
    """Median, p99, p99.9, max of a sample (us)."""
    if x_us.size == 0:
        return {"n": 0, "median_us": float("nan"), "p99_us": float("nan"), "p999_us": float("nan"),
                "max_us": float("nan")}
    return {"n": int(x_us.size), "median_us": float(np.median(x_us)), "p99_us": float(np.percentile(x_us, 99)),
            "p999_us": float(np.percentile(x_us, 99.9)), "max_us": float(x_us.max())}


def hop_streams(conf) -> dict[str, str]:
    """The stream each hop of HOPS is read off; ``isio:NAME`` for an ImageStreamIO edge of the conf."""
    cam, dm = edges.camera_isio(conf), dm_output(conf)
    return {"wfsim": ISIO + cam if cam else stream_name(conf, "wfsim"), "wfssig": stream_name(conf, "wfssig"),
            "modeval": stream_name(conf, "modeval"), "loopch": dm_channel(conf, 1),
            "dm": ISIO + dm if edges.dm_isio(conf) else dm}


class StampRecorder:
    """Keeps (source_cnt, write_time_ns, source_time_ns) of every frame of several streams.

    ``names``: hop -> stream name, ``isio:NAME`` for an ImageStreamIO stream. The project's streams
    are waited on together (one semaphore, `streams.Reader`); each ImageStreamIO stream on one of
    its own semaphores, in a thread of its own.
    """

    def __init__(self, names: dict[str, str], capacity: int):
        self.handles = {k: streams.open(n) for k, n in names.items() if not n.startswith(ISIO)}
        self.isio = {k: isio.open(n[len(ISIO):]) for k, n in names.items() if n.startswith(ISIO)}
        self.rec = {k: np.zeros((capacity, 3), np.int64) for k in names}
        self.n = {k: 0 for k in names}
        self.lost = {k: 0 for k in names}
        self.stop = threading.Event()
        self.ready = threading.Event()  # set once every stream's reader is registered: later frames are kept or counted lost
        self.reader = streams.Reader(list(self.handles.values())) if self.handles else None
        self._key = {id(s): k for k, s in self.handles.items()}

    def _keep(self, k: str, stamp) -> None:
        i = self.n[k]
        if i < self.rec[k].shape[0]:
            self.rec[k][i] = stamp
            self.n[k] = i + 1

    def run(self, prio: int = 0) -> None:
        if prio:  # below the loop's priority: it never delays the loop, and keeps up with it
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        readers = {k: s.reader() for k, s in self.isio.items()}  # held from now: registered before `ready`
        threads = [threading.Thread(target=self._run_isio, args=(k, rd, prio), daemon=True) for k, rd in readers.items()]
        for t in threads:
            t.start()
        self.ready.set()
        while self.reader is not None and not self.stop.is_set():
            res = self.reader.wait(0.2)
            if res.status != streams.OK:
                continue
            for s in res.stream:
                k = self._key[id(s)]
                h = s._h
                seq = h[_SEQ]
                stamp = (h[_SC], h[_WT], h[_ST])
                if seq & 1 or h[_SEQ] != seq:  # written again while we read its header: count it lost
                    self.lost[k] += 1
                    continue
                self._keep(k, stamp)
            if res.missed:
                self.lost["missed_by_recorder"] = self.lost.get("missed_by_recorder", 0) + res.missed
        for t in threads:
            t.join()

    def _run_isio(self, k: str, rd, prio: int) -> None:
        if prio:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        s = self.isio[k]
        buf = np.empty(s.shape, s.dtype)
        with rd:
            while not self.stop.is_set():
                if rd.wait(0.2) is not isio.OK:
                    continue
                st = s.read_into(buf)  # never torn; times on CLOCK_MONOTONIC, as the project's stamps
                # frames written between two reads (before this wake, or during this copy) left no stamps here
                self.lost[k] += rd.missed + st.cnt - rd.last
                rd.last = st.cnt
                self._keep(k, (st.source_cnt, st.write_time_ns, st.source_time_ns))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: v[: self.n[k]] for k, v in self.rec.items()}

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
        for s in (*self.handles.values(), *self.isio.values()):
            s.close()


def cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def hop_latencies(rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-hop latency (us), joined on the camera frame counter carried by every stream."""
    t = {}
    for k, a in rec.items():
        t[k] = dict(zip(a[:, 0].tolist(), a[:, 1].tolist()))
    out = {}
    for a, b in zip(HOPS[:-1], HOPS[1:]):
        common = sorted(set(t[a]) & set(t[b]))
        out[f"{a}->{b}"] = np.array([t[b][c] - t[a][c] for c in common], np.float64) / 1e3
    return out


def jitter_us(wfsim: np.ndarray, rate_hz: float) -> np.ndarray:
    """Deviation of camsim's frame write times from the 1/rate grid (us), signed.

    The grid's phase is the median phase of the run: a frame on time has deviation ~0 whatever
    frames were skipped before it (a skipped slot does not move the grid).
    """
    period = 1e9 / rate_hz
    t = wfsim[:, 1].astype(np.float64)
    if t.size == 0:
        return t
    phase = np.mod(t - t[0], period)
    ref = np.median(phase)
    return (np.mod(phase - ref + period / 2, period) - period / 2) / 1e3


def miss_causes(rec: dict[str, np.ndarray], rate_hz: float) -> dict:
    """Where wfsproc's missed frames come from: wfsim frames that never reached wfssig, split by
    whether camsim wrote the next frame within a quarter period (a back-to-back release after a
    late camsim wake: no reader can keep up with that) or later (wfsproc itself woke too late)."""
    wfsim, sig = rec["wfsim"], rec["wfssig"]
    if wfsim.shape[0] < 2:
        return {"lost": 0, "back_to_back": 0, "reader_late": 0}
    seen = set(sig[:, 0].tolist())
    cnt, t = wfsim[:, 0], wfsim[:, 1]
    lo, hi = (sig[0, 0], sig[-1, 0]) if sig.shape[0] else (0, -1)
    lost = [i for i in range(cnt.size - 1) if lo <= cnt[i] <= hi and cnt[i] not in seen]
    b2b = sum(1 for i in lost if t[i + 1] - t[i] < 0.25e9 / rate_hz)
    return {"lost": len(lost), "back_to_back": b2b, "reader_late": len(lost) - b2b}


def measure(conf, seconds: float, rate_hz: float | None = None) -> dict:
    """One run of the closed loop: stamps, missed frames and CPU over `seconds`."""
    names = hop_streams(conf)
    pids = runctl.loop_pids(conf)
    if rate_hz is not None:
        cam = ParamBlock.open(conf.loop.name, "camsim")
        cam.set("rate_hz", rate_hz)
        cam.close()
        time.sleep(1.0)
    rate = rate_hz or conf.loop.rate_hz
    rec = StampRecorder(names, int(rate * seconds * 1.2) + 1000)
    th = threading.Thread(target=rec.run, args=(max(conf.loop.rt_priority - 5, 0),), daemon=True)
    s0 = {p: StatusBlock.open(conf.loop.name, p).snapshot() for p in RT}
    c0 = {p: cpu_ticks(pids[p]) for p in RT}
    t0 = time.monotonic()
    th.start()
    time.sleep(seconds)
    rec.stop.set()
    th.join()
    dt = time.monotonic() - t0
    c1 = {p: cpu_ticks(pids[p]) for p in RT}
    s1 = {p: StatusBlock.open(conf.loop.name, p).snapshot() for p in RT}
    arr = rec.arrays()
    rec.close()
    hz = os.sysconf("SC_CLK_TCK")
    dm = arr["dm"]
    e2e = (dm[:, 1] - dm[:, 2]) / 1e3
    return {
        "rate_hz": rate,
        "seconds": dt,
        "frames": int(s1["camsim"]["loop_count"] - s0["camsim"]["loop_count"]),
        "processed": {p: int(s1[p]["loop_count"] - s0[p]["loop_count"]) for p in RT},
        "missed": {p: int(s1[p]["missed_frames"] - s0[p]["missed_frames"]) for p in RT},
        "iter_us": {p: {k: s1[p][f"iter_us_{k}"] for k in ("median", "p99", "max")} for p in RT},
        "cpu_percent": {p: 100.0 * (c1[p] - c0[p]) / hz / dt for p in RT},
        "memory_mb": {p: smaps(pids[p]) for p in RT},
        "e2e": pct(e2e),
        "hops": {k: pct(v) for k, v in hop_latencies(arr).items()},
        "jitter": pct(np.abs(jitter_us(arr["wfsim"], rate))),
        "period_jitter": pct(np.abs(np.diff(arr["wfsim"][:, 1]).astype(np.float64)[np.diff(arr["wfsim"][:, 0]) == 1]
                                    - 1e9 / rate) / 1e3),
        "wfsproc_misses": miss_causes(arr, rate),
        "recorded": {k: int(v.shape[0]) for k, v in arr.items()},
        "recorder_lost": dict(rec.lost),
    }


SWEEP_HZ = (1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 6000.0, 8000.0, 10000.0)


def max_rate(conf, seconds: float, rates=SWEEP_HZ) -> dict:
    """Highest camera rate with no missed frame over `seconds`, by a sweep of `rates`.

    A sweep rather than a bisection: on a shared machine a rate can miss a frame by bad luck
    while a higher one does not, and the sweep shows it. Also reported: the highest rate whose
    missed fraction (all processes) stays under 0.1 %, and whether the loop kept up at all
    (dmcomb summed >= 99 % of camsim's frames, camsim made >= 98 % of its rate). The sweep stops
    after two rates that did not keep up.
    """
    tried = []
    behind = 0
    for rate in rates:
        r = measure(conf, seconds, rate)
        missed = sum(r["missed"].values())
        frames = max(r["frames"], 1)
        kept_up = r["processed"]["dmcomb"] >= 0.99 * r["frames"] and r["frames"] >= 0.98 * rate * r["seconds"]
        tried.append({"rate_hz": rate, "clean": missed == 0 and kept_up, "missed": r["missed"],
                      "missed_fraction": missed / frames, "frames": r["frames"], "kept_up": kept_up,
                      "e2e": r["e2e"], "cpu_total_percent": sum(r["cpu_percent"].values())})
        print(f"  {rate:7.0f} Hz: missed {missed:5d} ({100 * missed / frames:.3f} %), "
              f"e2e median {r['e2e']['median_us']:.0f} us, {'kept up' if kept_up else 'fell behind'}", flush=True)
        behind = 0 if kept_up else behind + 1
        if behind >= 2:
            break
    clean = [t["rate_hz"] for t in tried if t["clean"]]
    low = [t["rate_hz"] for t in tried if t["kept_up"] and t["missed_fraction"] < 1e-3]
    return {"max_clean_rate_hz": max(clean, default=0.0), "max_rate_missed_under_0.1pct_hz": max(low, default=0.0),
            "tried": tried}


def c_relay(exe: str, rate: float, frames: int, fifo: int) -> dict:
    lat = run_c(exe, 4, 19, frames, rate) if not fifo else _run_c_fifo(exe, rate, frames, fifo)
    got = lat[200:]
    return {**pct(got[got >= 0] / 1e3), "missed": int((got < 0).sum())}


def _run_c_fifo(exe: str, rate: float, frames: int, prio: int) -> np.ndarray:
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "lat.bin")
        subprocess.run(["chrt", "-f", str(prio), exe, "4", "19", str(frames), str(rate), out], check=True,
                       timeout=60 + frames / 100)
        return np.fromfile(out, np.int64)


def row(label: str, s: dict) -> str:
    return f"  {label:24s} {s['median_us']:9.1f} {s['p99_us']:9.1f} {s['p999_us']:9.1f} {s['max_us']:9.1f}"


def parse_pin(text: str) -> dict[str, int]:
    """``camsim=0,wfsproc=1`` -> {process: cpu}; names must be loop processes, cpus online ones."""
    pins = {}
    for item in filter(None, text.split(",")):
        proc, _, cpu = item.partition("=")
        if proc not in RT or not cpu.isdigit() or int(cpu) >= (os.cpu_count() or 1):
            raise ValueError(f"--pin {item!r}: want PROC=CPU, PROC one of {', '.join(RT)}, "
                             f"CPU 0..{(os.cpu_count() or 1) - 1}")
        pins[proc] = int(cpu)
    return pins


def pin(conf, pins: dict[str, int]) -> None:
    """Bind every thread of each named process to one CPU (sched_setaffinity)."""
    pids = runctl.loop_pids(conf)
    for proc, cpu in pins.items():
        for tid in os.listdir(f"/proc/{pids[proc]}/task"):
            os.sched_setaffinity(int(tid), {cpu})


def run_path(conf, seconds: float, search: bool, search_seconds: float, pins=None) -> dict:
    """Start the loop on `conf`, close it, measure at the conf rate, optionally search the rate, stop."""
    runctl.start(conf, RT, timeout=300.0)
    try:
        pin(conf, pins or {})
        load_into_loop(conf, synthetic_calibration(conf))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        ctrl.close()
        time.sleep(2.0)  # past warm-up
        print(f"loop {Path(conf.path).name}, closed, {seconds:.0f} s at {conf.loop.rate_hz:.0f} Hz ...", flush=True)
        res = measure(conf, seconds)
        if search:
            print("max-rate search:", flush=True)
            res["max_rate"] = max_rate(conf, search_seconds)
    finally:
        runctl.stop(conf, quiet=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--c-relay", required=True)
    ap.add_argument("--seconds", type=float, default=60.0, help="s of the 1 kHz measurement")
    ap.add_argument("--search-seconds", type=float, default=10.0, help="s per rate in the max-rate search")
    ap.add_argument("--no-search", action="store_true")
    ap.add_argument("--also", default="", help="more confs measured in the same run, beside CONF "
                    "(comma-separated; e.g. the ISIO edges or another control law)")
    ap.add_argument("--out", default=None, help="JSON (default {run_dir}/bench/loop.json)")
    ap.add_argument("--pin", default="", help="bind processes to CPUs, e.g. camsim=0,wfsproc=1 (default: none)")
    a = ap.parse_args(argv)
    try:
        pins = parse_pin(a.pin)
    except ValueError as exc:
        ap.error(str(exc))
    conf = config.load(a.conf)
    confs = [conf] + [config.load(c) for c in a.also.split(",") if c]
    for c in confs:
        if not edges.runs_camsim(c):
            ap.error(f"{c.path}: camera.source {c.camera.source!r}, camera.simulate {c.camera.simulate}: no camsim runs, "
                     "and the bench needs it (the clock it measures against); bench conf/cacao.yaml, not conf/cacao-hw.yaml")
    prio = conf.loop.rt_priority
    rate = conf.loop.rate_hz
    frames = int(rate * min(a.seconds, 20.0))
    for c in confs:  # as start does: the optical model first (a fresh clone has none), then the kernels
        print(f"preparing the loop of {Path(c.path).name} (optical model, numba cache) ...", flush=True)
        runctl.prepare(c)
    print(f"C relay, 4 hops, {rate:.0f} Hz, {frames} frames (before) ...", flush=True)
    c_before = c_relay(a.c_relay, rate, frames, prio)
    runs = {}
    for k, c in enumerate(confs):
        runs[Path(c.path).stem] = run_path(c, a.seconds, not a.no_search and k == 0, a.search_seconds, pins)
    print("C relay (after) ...", flush=True)
    c_after = c_relay(a.c_relay, rate, frames, prio)
    c_mid = {k: (c_before[k] + c_after[k]) / 2 for k in ("median_us", "p99_us", "p999_us", "max_us")}
    ratios = {p: {"median": r["e2e"]["median_us"] / c_mid["median_us"], "p99": r["e2e"]["p99_us"] / c_mid["p99_us"]}
              for p, r in runs.items()}

    print(f"\nlatency at {rate:.0f} Hz           median       p99     p99.9       max   (us)")
    print(row("C relay, before", c_before))
    print(row("C relay, after", c_after))
    for path, r in runs.items():
        print(row(f"loop {path}: end to end", r["e2e"]))
        for k, v in r["hops"].items():
            print(row(f"  {k}", v))
        print(row("  camsim |t - grid|", r["jitter"]))
        print(row("  camsim |period - 1/rate|", r["period_jitter"]))
        print(f"  loop / C (mean of before, after) {ratios[path]['median']:6.2f} {ratios[path]['p99']:9.2f}")
        w = r["wfsproc_misses"]
        print(f"  wfsim frames wfssig never carried: {w['lost']} ({w['back_to_back']} released within a quarter "
              f"period of the next, {w['reader_late']} not)")
    for path, r in runs.items():
        print(f"\n{path}: process   missed    CPU %   iteration us: median    p99    max   "
              "private MB  locked MB  PSS MB")
        for proc in RT:
            it, m = r["iter_us"][proc], r["memory_mb"][proc]
            print(f"  {proc:16s} {r['missed'][proc]:8d} {r['cpu_percent'][proc]:8.1f} {it['median'] or 0:22.1f} "
                  f"{it['p99'] or 0:6.1f} {it['max'] or 0:6.1f} {m['private_dirty_mb']:12.1f} "
                  f"{m['locked_mb']:10.1f} {m['pss_mb']:7.1f}")
        print(f"  {'total':16s} {sum(r['missed'].values()):8d} {sum(r['cpu_percent'].values()):8.1f}")
    for path, r in runs.items():
        if r.get("max_rate"):
            m = r["max_rate"]
            print(f"\nhighest rate ({path}, {a.search_seconds:.0f} s per rate): no missed frame "
                  f"{m['max_clean_rate_hz']:.0f} Hz; under 0.1 % missed {m['max_rate_missed_under_0.1pct_hz']:.0f} Hz")
    record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(), "cpus": os.cpu_count(),
              "loadavg_1min": os.getloadavg()[0], "conf": str(conf.path), "rt_priority": prio,
              "confs": [str(c.path) for c in confs], "pins": pins, "c_relay_before": c_before, "c_relay_after": c_after,
              "loops": runs,
              "ratio_loop_over_c": ratios}
    out = Path(a.out) if a.out else Path(conf.loop.run_dir) / "bench" / "loop.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
