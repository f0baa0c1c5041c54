"""Telemetry-database benchmark: rows per second written, and ``rtc history`` over a week.

    python -m bench.telemetry_db [--days 7] [--keys 100] [--postgres URL]

Fills a fresh database (SQLite in a temporary folder; and PostgreSQL when ``--postgres`` names a
server, e.g. the one ``tests/pgtools.py`` starts) with ``--days`` of telemetry at the loop's rates:
``--keys`` fields (8 processes x ~12 fields) one value a second each (``telemetry.sample_s`` 1),
through `rtc.telemetry.db.Database.write` in one-hour transactions. Prints the rows per second
written, then the latency of `Database.history` (what ``rtc history`` runs) for one key over the
last hour, day and week: median of 5 runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from rtc.telemetry.db import Database


def fill(db: Database, days: float, keys: int, t_end: float) -> dict:
    names = [f"proc{k // 12}.field{k % 12}" for k in range(keys)]
    names[0] = "mvm.residual_rms"
    rng = np.random.default_rng(1)
    seconds = int(days * 86400)
    t0 = t_end - seconds
    rows = 0
    tic = time.perf_counter()
    for h in range(0, seconds, 3600):
        ts = t0 + np.arange(h, min(h + 3600, seconds), dtype=np.float64)
        vals = rng.normal(size=(len(ts), keys))
        batch = [(names[k], float(t), float(vals[i, k])) for i, t in enumerate(ts) for k in range(keys)]
        db.write(batch, [])
        rows += len(batch)
    dt = time.perf_counter() - tic
    return {"rows": rows, "seconds": dt, "rows_per_s": rows / dt}


def query_ms(db: Database, t_end: float) -> dict:
    out = {}
    for label, span in (("hour", 3600.0), ("day", 86400.0), ("week", 7 * 86400.0)):
        times, n = [], 0
        for _ in range(5):
            tic = time.perf_counter()
            n = len(db.history("mvm.residual_rms", t_end - span, t_end))
            times.append((time.perf_counter() - tic) * 1e3)
        out[label] = {"values": n, "median_ms": statistics.median(times), "max_ms": max(times)}
    return out


def run(url: str, days: float, keys: int) -> dict:
    db = Database(url)
    t_end = time.time()
    res = {"fill": fill(db, days, keys, t_end), "history": query_ms(db, t_end)}
    db.close()
    return res


def show(name: str, r: dict) -> None:
    f = r["fill"]
    print(f"{name}: {f['rows']} rows in {f['seconds']:.0f} s = {f['rows_per_s']:.0f} rows/s")
    for label, q in r["history"].items():
        print(f"  history of one key over the last {label:5s} {q['values']:8d} values  median {q['median_ms']:8.1f} ms"
              f"  max {q['max_ms']:8.1f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.telemetry_db", description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=float, default=7.0)
    ap.add_argument("--keys", type=int, default=100)
    ap.add_argument("--postgres", default=None, help="postgresql://... of a server to fill too (an empty database)")
    a = ap.parse_args(argv)
    print(f"{a.days:g} days of {a.keys} keys at 1 Hz = {a.days * 86400 * a.keys:.3g} rows; load {os.getloadavg()}")
    with tempfile.TemporaryDirectory(prefix="rtcdb") as tmp:
        show("sqlite", run(f"sqlite:///{Path(tmp) / 't.sqlite'}", a.days, a.keys))
    if a.postgres:
        show("postgresql", run(a.postgres, a.days, a.keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
