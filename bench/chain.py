"""The chain alone at high rate: a C camera on the real libImageStreamIO drives wfsproc -> mvm -> ctrl -> dmcomb.

    scripts/bench.sh --chain [CONF] [--rates 1000,2000,5000,10000,20000] [--seconds S]

No camsim: the loop of CONF, made private (its own loop name, DM index, run folder and
$MILK_SHM_DIR), reads its camera from the ImageStreamIO stream that bench/isio_peer.c writes
with the real library (``camera``: ImageStreamIO_UpdateIm at RATE_HZ on a clock_nanosleep
grid, SCHED_FIFO at the loop's priority), the loop closed on a synthetic calibration. At each
rate, in the same run, the C relay of the same hops (bench/c_relay.c: a source and four
processes, 4 hops) is timed at that rate. Per rate: frames written by the camera from the first one
wfsproc took (it joins each new camera stream within its first frames), DM maps dmcomb wrote of
those (``processed_fraction``), frames processed and missed per process
(status blocks), the camera's late wakes, end to end (dm{NN}disp write time minus the camera
frame's write time) median / p99 / p99.9, the relay's, CPU and memory per process. Prints a
table; writes {run_dir}/bench/chain.json (a list, one object per rate).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from bench.bench_loop import StampRecorder, c_relay, cpu_ticks, hop_streams, pct
from bench.isio_build import build
from bench.memory import smaps
from rtc import config
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl

CHAIN = ("wfsproc", "mvm", "ctrl", "dmcomb")
RATES = (1000.0, 2000.0, 5000.0, 10000.0, 20000.0)


def free_dm_index() -> int:
    """A DM index (10..99) that no stream in /dev/shm uses, searched from one this process's id picks
    (two benchmarks started together do not both take the first free one)."""
    used = {f[2:4] for f in os.listdir("/dev/shm") if f.startswith("dm") and f[2:4].isdigit()}
    for k in range(90):
        i = 10 + (os.getpid() * 7 + k) % 90
        if f"{i:02d}" not in used:
            return i
    raise RuntimeError("every DM index 10..99 is in use in /dev/shm")


def private_conf(base: str | Path, folder: Path, overrides: dict | None = None) -> config.Section:
    """CONF with a private loop name, DM index and run folder (in `folder`), a library camera, native DM.

    `overrides` maps dotted keys to values (e.g. ``{"optics.lantern.ports": 37}``).
    """
    data = config.raw(base)
    name = f"bch{os.getpid() % 100000}"
    data["loop"].update(name=name, dm_index=free_dm_index(), run_dir=str(folder / name),
                        calib_dir=str(folder / name / "calib"))
    data["camera"] = {"source": "isio", "simulate": False, "stream": f"{name}cam"}
    data["dm"] = {"isio": False}
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = value
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def _snap(conf) -> dict:
    out = {}
    for p in CHAIN:
        st = StatusBlock.open(conf.loop.name, p)
        try:
            out[p] = st.snapshot()
        finally:
            st.close()
    return out


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench.chain: no {what} within {timeout} s")
        time.sleep(0.05)


class Camera:
    """bench/isio_peer.c's camera on the real library: N frames at RATE_HZ once `readers` semaphores are held."""

    def __init__(self, peer: str, conf, frames: int, rate: float, readers: int, prio: int):
        ny, nx = conf.optics.detector.shape
        kind = "u16" if conf.optics.detector.dtype == "uint16" else "f32"
        cmd = [peer, "camera", conf.camera.stream, kind, str(nx), str(ny), str(frames), str(rate), str(readers)]
        if prio and shutil.which("chrt"):
            cmd = ["chrt", "-f", str(prio), *cmd]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.p.stdout.readline()  # {"event": "created"} (the peer flushes it at once)
        if '"created"' not in line:
            self.p.kill()
            raise RuntimeError(f"bench.chain: the camera did not start: {line!r} {self.p.communicate()[1]}")

    def result(self, timeout: float) -> dict:
        out, err = self.p.communicate(timeout=timeout)
        if self.p.returncode != 0:
            raise RuntimeError(f"bench.chain: the camera failed (rc {self.p.returncode}): {err.strip()}")
        return json.loads(out.strip().splitlines()[-1])

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.communicate()


def warm_up(conf, peer: str) -> None:
    """A second of camera frames, not measured: wfsproc joins the camera stream and the chain runs hot."""
    cam = Camera(peer, conf, 1000, 1000.0, 1, conf.loop.rt_priority)
    try:
        cam.result(timeout=120)
    finally:
        cam.kill()
    _wait(lambda: _snap(conf)["dmcomb"]["loop_count"] > 0, 30, "DM map from the warm-up frames")


def one_rate(conf, peer: str, rate: float, seconds: float, pids: dict[str, int]) -> dict:
    """Drive the running chain with `rate` Hz for `seconds` s; frames, misses, latency, CPU, memory."""
    frames = max(int(rate * seconds), 100)
    names = hop_streams(conf)
    s0, c0 = _snap(conf), {p: cpu_ticks(pids[p]) for p in CHAIN}
    cam = Camera(peer, conf, frames, rate, 2, conf.loop.rt_priority)  # waits for wfsproc's and the recorder's semaphore
    try:
        # the camera starts once wfsproc (which follows a re-created stream) and the recorder hold a semaphore
        rec = StampRecorder(names, int(frames * 1.1) + 1000)
        th = threading.Thread(target=rec.run, args=(max(conf.loop.rt_priority - 5, 0),), daemon=True)
        th.start()
        done = cam.result(timeout=120 + 3 * seconds)
        # the last frame through the chain (or, if the chain lost it, 5 s)
        last = int(done["cnt0"])
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (rec.n["dm"] and rec.rec["dm"][rec.n["dm"] - 1, 0] >= last):
            time.sleep(0.02)
        time.sleep(0.05)
        rec.stop.set()
        th.join()
    finally:
        cam.kill()
    s1, c1 = _snap(conf), {p: cpu_ticks(pids[p]) for p in CHAIN}
    mem = {p: smaps(pids[p]) for p in CHAIN}
    arr = rec.arrays()
    rec.close()
    dm, sig = arr["dm"], arr["wfssig"]
    # counted from the first frame wfsproc took (it joins a new camera stream within its first frames)
    first = int(sig[:, 0].min()) if sig.shape[0] else int(done["cnt0"]) + 1
    carried = int(np.unique(dm[:, 0]).size)  # the latency sample (the recorder, below the loop, may miss some)
    processed = {p: int(s1[p]["loop_count"] - s0[p]["loop_count"]) for p in CHAIN}
    # (the recorder, a reader like the others, may itself miss wfsproc's first frames: not fewer than wfsproc took)
    counted = min(max(int(done["cnt0"]) - first + 1, processed["wfsproc"]), int(done["cnt0"]))
    hz, dt = os.sysconf("SC_CLK_TCK"), frames / rate
    e2e = pct((dm[:, 1] - dm[:, 2]) / 1e3)
    return {"rate_hz": rate, "frames_written": int(done["cnt0"]), "frames_counted": counted,
            "camera_late": int(done["late"]), "frames_recorded_at_dm": carried,
            "processed_fraction": min(processed["dmcomb"], counted) / max(counted, 1),
            "processed": processed, "missed": {p: int(s1[p]["missed_frames"] - s0[p]["missed_frames"]) for p in CHAIN},
            "e2e_median_us": e2e["median_us"], "e2e_p99_us": e2e["p99_us"], "e2e_p999_us": e2e["p999_us"],
            "e2e_max_us": e2e["max_us"], "cpu_percent": {p: 100.0 * (c1[p] - c0[p]) / hz / dt for p in CHAIN},
            "iter_us": {p: {k: s1[p][f"iter_us_{k}"] for k in ("median", "p99", "max")} for p in CHAIN},
            "memory_mb": mem, "recorder_lost": dict(rec.lost)}


@contextlib.contextmanager
def milk_dir():
    """A private $MILK_SHM_DIR (on tmpfs) for this run, inherited by the loop and the camera; removed after."""
    milk = Path(tempfile.mkdtemp(prefix="plwfs-chain-", dir="/dev/shm"))
    old = os.environ.get("MILK_SHM_DIR")
    os.environ["MILK_SHM_DIR"] = str(milk)
    try:
        yield milk
    finally:
        if old is None:
            os.environ.pop("MILK_SHM_DIR", None)
        else:
            os.environ["MILK_SHM_DIR"] = old
        shutil.rmtree(milk, ignore_errors=True)


def calibration(conf):
    """The synthetic calibration; with K spectral channels (the optical model gives one signal per port)
    its reference and control matrix repeated over the channels, the matrix divided by K: each mode is
    the mean of the channels' estimates (a stand-in of the right shapes for the cost, not a model of
    the dispersed WFS)."""
    cal = synthetic_calibration(conf)
    k = int(conf.optics.detector.spectral_channels)
    if k == 1:
        return cal
    return dataclasses.replace(cal, ref=np.tile(cal.ref, k) / k, cmat=np.tile(cal.cmat, (1, k)) / k,
                               rm=np.tile(cal.rm, (k, 1)))


@contextlib.contextmanager
def chain_loop(base: str | Path, folder: Path, overrides: dict | None = None):
    """The private chain of `base` (with `overrides`) started, calibrated and closed: yields (conf, pids)."""
    conf = private_conf(base, folder, overrides)
    runctl.prepare(conf)
    try:
        runctl.start(conf, CHAIN, timeout=300.0)
        load_into_loop(conf, calibration(conf))
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        ctrl.set("loop", True)
        ctrl.close()
        yield conf, runctl.loop_pids(conf)
    finally:
        runctl.stop(conf, quiet=True)
        # the camera's stream is the benchmark's (a camera driver's on a bench): the next point's may differ in shape
        milk = os.environ.get("MILK_SHM_DIR")
        if milk:
            (Path(milk) / f"{conf.camera.stream}.im.shm").unlink(missing_ok=True)


def run(base: str, rates, seconds: float, relay_exe: str, folder: Path) -> list[dict]:
    """The whole bench: build the peers, start the private chain, each rate with its C relay, stop."""
    out = []
    with milk_dir():
        lib = build(folder / "isio")
        with chain_loop(base, folder) as (conf, pids):
            warm_up(conf, lib.peer)
            for rate in rates:
                print(f"{rate:7.0f} Hz, {seconds:.0f} s: chain ...", flush=True)
                r = one_rate(conf, lib.peer, rate, seconds, pids)
                print(f"{'':9s}C relay ...", flush=True)
                relay = c_relay(relay_exe, rate, max(int(rate * seconds), 300), conf.loop.rt_priority)
                r.update(relay_median_us=relay["median_us"], relay_p99_us=relay["p99_us"],
                         relay_p999_us=relay["p999_us"], relay_missed=relay["missed"],
                         ratio_median=r["e2e_median_us"] / relay["median_us"], ratio_p99=r["e2e_p99_us"] / relay["p99_us"])
                out.append(r)
    return out


def table(rows: list[dict]) -> str:
    lines = [f"{'rate Hz':>8s} {'DM maps/frames':>16s} {'fraction':>9s} {'e2e med':>8s} {'p99':>7s} {'p99.9':>7s}"
             f" {'relay med':>9s} {'p99':>7s} {'ratio med':>9s} {'p99':>5s}   (us)"]
    for r in rows:
        lines.append(f"{r['rate_hz']:8.0f} {r['processed']['dmcomb']:7d}/{r['frames_counted']:<8d} "
                     f"{r['processed_fraction']:9.4f} {r['e2e_median_us']:8.1f} {r['e2e_p99_us']:7.1f} "
                     f"{r['e2e_p999_us']:7.1f} {r['relay_median_us']:9.1f} {r['relay_p99_us']:7.1f} "
                     f"{r['ratio_median']:9.2f} {r['ratio_p99']:5.2f}")
    lines.append(f"\n{'rate Hz':>8s} {'process':8s} {'missed':>7s} {'CPU %':>6s} {'iter med us':>11s}"
                 f" {'private MB':>10s} {'locked MB':>9s} {'PSS MB':>7s}")
    for r in rows:
        for p in CHAIN:
            m = r["memory_mb"][p]
            lines.append(f"{r['rate_hz']:8.0f} {p:8s} {r['missed'][p]:7d} {r['cpu_percent'][p]:6.1f} "
                         f"{r['iter_us'][p]['median'] or 0:11.1f} {m['private_dirty_mb']:10.1f} "
                         f"{m['locked_mb']:9.1f} {m['pss_mb']:7.1f}")
        lines.append(f"{r['rate_hz']:8.0f} {'camera':8s} late wakes {r['camera_late']}")
    return "\n".join(lines)


def parse_rates(text: str) -> list[float]:
    try:
        rates = [float(x) for x in text.split(",") if x]
    except ValueError:
        raise ValueError(f"--rates {text!r}: want comma-separated Hz, e.g. 1000,2000,5000") from None
    if not rates or any(not 10.0 <= r <= 100000.0 for r in rates):
        raise ValueError(f"--rates {text!r}: every rate in 10..100000 Hz")
    return rates


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF), help="the loop to bench (made private)")
    ap.add_argument("--c-relay", required=True)
    ap.add_argument("--rates", default=",".join(f"{r:.0f}" for r in RATES))
    ap.add_argument("--seconds", type=float, default=10.0, help="s per rate")
    ap.add_argument("--out", default=None, help="JSON (default {run_dir}/bench/chain.json of CONF)")
    a = ap.parse_args(argv)
    try:
        rates = parse_rates(a.rates)
    except ValueError as exc:
        ap.error(str(exc))
    if not 0.1 <= a.seconds <= 3600:
        ap.error(f"--seconds {a.seconds}: want 0.1..3600")
    conf = config.load(a.conf)
    out = Path(a.out) if a.out else Path(conf.loop.run_dir) / "bench" / "chain.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="plwfs-chain-") as tmp:
        rows = run(a.conf, rates, a.seconds, a.c_relay, Path(tmp))
    load = os.getloadavg()
    for r in rows:
        r.update(host=platform.node(), cpus=os.cpu_count(), loadavg=list(load), seconds=a.seconds)
    print("\n" + table(rows))
    print(f"\nload average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    out.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
