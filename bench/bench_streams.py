"""Stream relay benchmark: Python streams against plain C, same hops, same run.

A source, HOPS-1 relays and a sink (HOPS+1 processes) pass a NELEM float32 frame along HOPS
stream hops; the sink records receive time - source time per frame. Run paced (RATE_HZ) and
free-running (next frame when the sink got the previous one), each for C (bench/c_relay.c) and
Python (bench/py_relay.py), and a third variant whose relays skip the package's logic
(posix_ipc wait, byte copies, posts: the floor of Python itself). Prints median, p99 and max latency and the ratio Python/C, and
writes JSON. Run it through scripts/bench_streams.sh, which builds the C relay.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import streams  # noqa: E402


def stats(lat_ns: np.ndarray, warmup: int) -> dict:
    """Median, p99, max (us) of received frames after ``warmup``; frames the sink never saw."""
    lat = lat_ns[warmup:]
    got = lat[lat >= 0] / 1e3
    return {"frames": int(lat.size), "missed": int((lat < 0).sum()),
            "median_us": float(np.median(got)), "p99_us": float(np.percentile(got, 99)),
            "max_us": float(got.max())}


def run_c(exe: str, hops: int, nelem: int, frames: int, rate: float) -> np.ndarray:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "lat.bin")
        subprocess.run([exe, str(hops), str(nelem), str(frames), str(rate), out], check=True,
                       timeout=60 + frames / 100)
        return np.fromfile(out, np.int64)


def _spawn(role: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(REPO / "bench" / "py_relay.py"), role,
                             json.dumps(kw)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, cwd=REPO)


def run_py(hops: int, nelem: int, frames: int, rate: float, bare: bool = False) -> np.ndarray:
    tag = f"bench{os.getpid()}_{int(rate)}"
    names = [f"{tag}_h{i}" for i in range(hops)]
    ack = f"{tag}_ack"
    procs: list[subprocess.Popen] = []
    try:
        for n in names:
            streams.create(n, (nelem,), np.float32).close()
        streams.create(ack, (1,), np.float32).close()
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "lat.npy")
            sink = _spawn("sink", inp=names[-1], ack=ack, frames=frames, rate_hz=rate,
                          nelem=nelem, out_file=out)
            procs.append(sink)
            relays = [_spawn("relay", inp=names[i - 1], out=names[i], nelem=nelem, bare=bare)
                      for i in range(1, hops)]
            procs += relays
            src = _spawn("source", out=names[0], ack=ack, frames=frames, rate_hz=rate, nelem=nelem)
            procs.append(src)
            for p in procs:
                line = p.stdout.readline()
                if '"ready"' not in line:
                    raise RuntimeError(f"a relay process failed to start (rc {p.poll()})")
            for p in relays + [src] if bare else [src]:
                p.stdin.write("go\n")
                p.stdin.flush()
            sink.wait(timeout=60 + frames / 100)
            return np.load(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for n in names + [ack]:
            streams.remove(n, missing_ok=True)
        streams.remove_stale(prefix=tag)  # semaphores of the killed relays


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--c-relay", required=True, help="path of the built bench/c_relay.c")
    ap.add_argument("--hops", type=int, default=4)
    ap.add_argument("--nelem", type=int, default=19)
    ap.add_argument("--rate", type=float, default=1000.0, help="Hz, paced run")
    ap.add_argument("--frames", type=int, default=5000, help="frames per run")
    ap.add_argument("--warmup", type=int, default=200, help="first frames of a run left out")
    ap.add_argument("--rounds", type=int, default=2, help="alternating C/Python runs per mode")
    ap.add_argument("--no-bare", action="store_true",
                    help="skip the third variant (Python relays without the package's logic)")
    ap.add_argument("--out", default=str(REPO / "run" / "bench" / "streams.json"))
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # so the finally blocks clean up
    for entry in streams.remove_stale(prefix="bench"):  # what a killed earlier run left
        print(f"removed stale {entry}")
    print(f"relay: {a.hops} hops of {a.nelem} float32 between {a.hops + 1} processes, "
          f"{a.rounds} x {a.frames} frames a run, first {a.warmup} of each left out")
    results = {}
    for mode, rate in (("paced", a.rate), ("free", 0.0)):
        runs = {"c": [], "python": [], "python_bare_relays": []}
        for _ in range(a.rounds):  # alternate, so all see the same machine load on average
            runs["c"].append(run_c(a.c_relay, a.hops, a.nelem, a.frames, rate)[a.warmup:])
            runs["python"].append(run_py(a.hops, a.nelem, a.frames, rate)[a.warmup:])
            if not a.no_bare:
                runs["python_bare_relays"].append(
                    run_py(a.hops, a.nelem, a.frames, rate, bare=True)[a.warmup:])
        res = {k: stats(np.concatenate(v), 0) for k, v in runs.items() if v}
        c, py = res["c"], res["python"]
        ratio = {k: py[k] / c[k] for k in ("median_us", "p99_us", "max_us")}
        results[mode] = {"rate_hz": rate, **res, "ratio_python_over_c": ratio}
        label = f"paced {rate:.0f} Hz" if rate else "free-running"
        print(f"\n{label:18s}  median      p99       max  (us, end to end)  missed")
        names = {"c": "C", "python": "Python", "python_bare_relays": "Python, bare relays"}
        for who, r in res.items():
            print(f"  {names[who]:18s}{r['median_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:9.1f}"
                  f"                    {r['missed']} of {r['frames']}")
        print(f"  {'Python/C':18s}{ratio['median_us']:8.2f} {ratio['p99_us']:8.2f} "
              f"{ratio['max_us']:9.2f}")
    record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(),
              "cpus": os.cpu_count(), "loadavg_1min": os.getloadavg()[0],
              "hops": a.hops, "nelem": a.nelem, "frames": a.frames, "warmup": a.warmup,
              "rounds": a.rounds,
              "results": results}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
