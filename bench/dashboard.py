"""Dashboard benchmark on the real loop: the dashboard's CPU, the gateway's extra publishing, the loop's frames.

``python -m bench.dashboard [--seconds 10] [--rounds 3]`` runs a private copy of conf/plwfs.yaml
(own loop name, DM, ports, run folder; synthetic calibration, closed on a static tilt) and, in
one run of the loop, measures phases of `--seconds` each:

1. ``gateway_alone``: the gateway of the conf without what the dashboard needs (``zenoh.streams``
   without ``modecmd``, no ``dashboard.views``), nobody subscribed;
2. then the gateway restarted with them (modecmd batched, camera and DM views), for the rest of
   the run, and `--rounds` rounds of three phases:

   - ``idle``: nobody subscribed (streams and views are read only while someone subscribes), no
     dashboard server;
   - ``dashboard``: a dashboard server started (its hub subscribes to everything), no browser;
   - ``browser``: the same with a headless chromium on the page;

   and a last ``idle`` phase after the last round.

The gateway's CPU drifts with the machine's load by a few points between phases, as much as
what the dashboard adds to it; so the gateway's extra in a round is its CPU in a phase minus the
mean of the two ``idle`` phases around that round, and each figure is given over the rounds
(median and range). Per phase: the gateway's CPU, and apart the CPU of its threads only a
dashboard wakes (`GATEWAY_DASH_THREADS`, by their OS names); the dashboard server's CPU, and
its page thread (tornado: the refreshes and the websocket), its hub thread (``dashboard-hub``:
the zenoh subscribers, decoding, the PSDs) and the rest (zenoh's own threads) apart; the
browser's (its process tree), all in % of one core (utime + stime from /proc); missed frames of
each loop process; the end-to-end latency of the DM frames (camera frame written -> DM written,
off the ``dm{NN}disp`` stamps, sampled at ~100 Hz: median, p99, max); with a browser, the
refreshes the server sent it per second (its ``/stats``: 10 when the browser keeps up; a browser
that falls behind stalls the server's writes, and the server's CPU then drops with the
refreshes it sends). Printed, and written to ``run/bench/dashboard.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
import urllib.request
from functools import partial
from pathlib import Path

import numpy as np
import yaml

import streams
from bench.gateway import cpu_s, missed, private_conf, start_closed_on_tilt, start_gateway, stats, stop_gateway
from rtc import config
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

__all__ = ["run", "main"]


def _variant(conf: config.Section, tag: str, streams_conf: list, views: list, port: int) -> config.Section:
    """The loop's conf with other gateway streams and views (same loop, DM, ports, folders)."""
    data = config.raw(conf.path)
    data["zenoh"]["streams"] = streams_conf
    data.setdefault("dashboard", {}).update(views=views, listen=f"127.0.0.1:{port}")
    path = Path(conf.path).with_name(f"{conf.loop.name}{tag}.yaml")
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def _children(root: int) -> set[int]:
    """Every descendant pid of `root` (from /proc's parent links)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, todo = set(), [root]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out.add(c)
                todo.append(c)
    return out


GATEWAY_DASH_THREADS = ("stream-modeval", "stream-modecmd", "views")  # the gateway's threads that only a dashboard wakes
SERVER_THREADS = {"page": "the main thread (tornado: page refreshes, websocket)", "hub": "dashboard-hub",
                  "other": "zenoh's threads and the rest"}
_SERVER_NAMES = ("main", "dashboard-hub")


def _threads_cpu_s(pid: int, names: tuple[str, ...]) -> dict[str, float]:
    """CPU seconds so far of `pid` (``total``: the process's own count, which keeps the CPU of
    threads that have exited) and of its threads named `names` (OS names, `name_os_thread`;
    ``main``: the main thread), threads of one name summed. Only threads that live as long as
    their process are named here: a thread that exits takes its count with it."""
    out = {"total": cpu_s(pid), **{n: 0.0 for n in names}}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = "main" if int(tid) == pid else f.read().strip()
            if name in names:
                out[name] += cpu_s(pid, int(tid))
        except OSError:
            continue
    return out


def _server_split(d: dict[str, float]) -> dict[str, float]:
    """The server's CPU (`_threads_cpu_s` differences) into `SERVER_THREADS`: the rest is the
    process's total minus its page and hub threads."""
    page, hub = d["main"], d["dashboard-hub"]
    return {"page": page, "hub": hub, "other": d["total"] - page - hub}


def _browser_pids(known: set[int]) -> set[int]:
    """This process's descendants but `known` ones: the browser's process tree."""
    return _children(os.getpid()) - known


def _cpu(pids: set[int]) -> float:
    total = 0.0
    for p in pids:
        try:
            total += cpu_s(p)
        except OSError:
            continue
    return total


class _Latency(threading.Thread):
    """Samples the DM stream's (write time - source time) whenever its counter moved, ~100 Hz."""

    def __init__(self, name: str):
        super().__init__(daemon=True)
        self.s = streams.open(name)
        self.ms: list[float] = []
        self.halt = threading.Event()

    def run(self) -> None:
        last = 0
        while not self.halt.wait(0.01):
            cnt = self.s.cnt
            if cnt != last and self.s.source_cnt > 0:
                self.ms.append((self.s.write_time_ns - self.s.source_time_ns) / 1e6)
                last = cnt

    def take(self) -> list[float]:
        out, self.ms = self.ms, []
        return out


def _sent(url: str | None) -> dict | None:
    """The dashboard server's ``/stats`` (messages and bytes sent to its pages), None if it has none."""
    if url is None:
        return None
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/stats", timeout=10) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return None


def _delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {k: after[k] - before[k] for k in after}


def _phase(conf, seconds: float, lat: _Latency, gateway: int, dash: int | None = None, browser_pids=None,
           url: str | None = None) -> dict:
    s0 = _sent(url)
    m0, t0 = missed(conf), time.monotonic()
    g0 = _threads_cpu_s(gateway, GATEWAY_DASH_THREADS)
    d0 = _threads_cpu_s(dash, _SERVER_NAMES) if dash else {}
    bp = browser_pids() if browser_pids else set()
    b0 = _cpu(bp)
    lat.take()
    time.sleep(seconds)
    m1, dt = missed(conf), time.monotonic() - t0
    g = _delta(g0, _threads_cpu_s(gateway, GATEWAY_DASH_THREADS))
    pct = lambda cpu: round(100 * cpu / dt, 2)  # noqa: E731
    out = {"seconds": round(dt, 2), "gateway_cpu_pct": pct(g["total"]),
           "gateway_dash_threads_cpu_pct": pct(sum(g[n] for n in GATEWAY_DASH_THREADS)),
           "missed": {p: m1[p] - m0[p] for p in m0}, "latency_ms": stats(lat.take())}
    out["missed_total"] = sum(out["missed"].values())
    if dash:
        d = _delta(d0, _threads_cpu_s(dash, _SERVER_NAMES))
        split = _server_split(d)
        out["dashboard_cpu_pct"] = pct(d["total"])
        out["dashboard_threads_cpu_pct"] = {k: pct(v) for k, v in split.items()}
    if bp:
        out["browser_cpu_pct"] = round(100 * (_cpu(bp) - b0) / dt, 2)
    s1 = _sent(url)
    if s0 is not None and s1 is not None:
        out["refreshes_per_s"] = round((s1["messages"] - s0["messages"]) / dt, 2)
        out["sent_kB_per_s"] = round((s1["bytes"] - s0["bytes"]) / dt / 1e3, 1)
    return out


def _extra(res: dict) -> dict:
    """Per round and phase with a server: the gateway's extra (its CPU minus the mean of the idle
    phases on either side), the server's CPU, their sum; and the floor of the sum (the gateway's
    dashboard-only threads + the server), free of the gateway's drift."""
    idle = [r["gateway_cpu_pct"] for r in res["idle"]]
    out: dict = {}
    for key in ("dashboard", "browser"):
        rows = []
        for k, r in enumerate(res[key]):
            gw = r["gateway_cpu_pct"] - (idle[k] + idle[k + 1]) / 2
            rows.append({"gateway_extra_pct": round(gw, 2), "server_pct": r["dashboard_cpu_pct"],
                         "extra_pct": round(gw + r["dashboard_cpu_pct"], 2),
                         "floor_pct": round(r["gateway_dash_threads_cpu_pct"] + r["dashboard_cpu_pct"], 2)})
        out[key] = rows
    return out


def run(seconds: float, rounds: int = 3) -> dict:
    from rtc.dashboard import launch
    from rtc.dashboard.browser import launch as browser
    from rtc.dashboard.browser import open_page

    base = yaml.safe_load(config.DEFAULT_CONF.read_text())
    full_streams = base["zenoh"]["streams"]
    alone_streams = [s for s in full_streams if s["name"] != "modecmd"]
    tmp = Path(tempfile.mkdtemp(prefix="dashbench"))
    conf = private_conf(tmp, streams_conf=full_streams)  # the loop makes modecmd's history in every phase
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    alone = _variant(conf, "_alone", alone_streams, [], port)
    full = _variant(conf, "_dash", full_streams, list(base["dashboard"]["views"]), port)
    res: dict = {"conf": str(full.path), "rate_hz": conf.loop.rate_hz, "seconds_per_phase": seconds,
                 "rounds": rounds, "load_average": os.getloadavg(), "idle": [], "dashboard": [], "browser": []}
    dash = None
    gw = None
    try:
        start_closed_on_tilt(conf)
        lat = _Latency(dm_output(conf))
        lat.start()
        gw = start_gateway(alone)
        time.sleep(2.0)
        res["gateway_alone"] = _phase(conf, seconds, lat, gw.pid)
        stop_gateway(gw)
        gw = start_gateway(full)
        time.sleep(2.0)
        res["idle"].append(_phase(conf, seconds, lat, gw.pid))
        for _ in range(rounds):
            dash, url = launch.start(full)
            time.sleep(5.0)  # the hub subscribes, the views start
            res["dashboard"].append(_phase(conf, seconds, lat, gw.pid, dash.pid))
            known = {gw.pid, dash.pid, *runctl.loop_pids(conf).values()}
            with browser() as b:
                page = open_page(b, url)
                time.sleep(5.0)
                res["browser"].append(_phase(conf, seconds, lat, gw.pid, dash.pid,
                                             partial(_browser_pids, known), url))
                page.close()
            launch.stop(dash)
            dash = None
            time.sleep(2.0)  # the gateway's streams and views stop (no subscriber)
            res["idle"].append(_phase(conf, seconds, lat, gw.pid))
        lat.halt.set()
        res["load_average_end"] = os.getloadavg()
        res["extra"] = _extra(res)
    finally:
        launch.stop(dash)
        if gw is not None and gw.poll() is None:
            stop_gateway(gw)
        runctl.stop(conf, quiet=True)
    return res


def _spread(xs: list[float]) -> str:
    return f"{float(np.median(xs)):.1f} ({min(xs):.1f}-{max(xs):.1f})"


def _print(res: dict) -> None:
    print(f"loop at {res['rate_hz']:.0f} Hz, {res['seconds_per_phase']:g} s per phase, {res['rounds']} rounds, "
          f"load average {res['load_average'][0]:.1f} -> {res['load_average_end'][0]:.1f}")
    print(f"{'phase':16s} {'gateway %':>9s} {'(threads)':>9s} {'server %':>8s} {'page/hub/other':>15s} "
          f"{'browser %':>9s} {'refr/s':>6s} {'missed':>7s} {'lat med':>8s} {'p99':>7s} {'max':>7s}  ms")
    phases = [("gateway_alone", res["gateway_alone"])] + [
        (f"{key} {k}", res[key][k]) for k in range(res["rounds"] + 1) for key in ("idle", "dashboard", "browser")
        if k < len(res[key])]
    for name, r in phases:
        lat, th = r["latency_ms"], r.get("dashboard_threads_cpu_pct")
        split = "/".join(f"{th[k]:.1f}" for k in SERVER_THREADS) if th else "-"
        print(f"{name:16s} {r['gateway_cpu_pct']:9.1f} {r['gateway_dash_threads_cpu_pct']:9.1f} "
              f"{r.get('dashboard_cpu_pct', 0):8.1f} {split:>15s} {r.get('browser_cpu_pct', 0):9.1f} "
              f"{r.get('refreshes_per_s', 0):6.1f} {r['missed_total']:7d} {lat.get('median', float('nan')):8.3f} "
              f"{lat.get('p99', float('nan')):7.3f} {lat.get('max', float('nan')):7.3f}")
    for key, what in (("dashboard", "without a browser"), ("browser", "with a browser on the page")):
        rows = res["extra"][key]
        print(f"dashboard's extra cost {what}, median (range) over {len(rows)} rounds: "
              f"{_spread([r['extra_pct'] for r in rows])}% of a core (target < 10%; the browser apart), "
              f"of which the gateway {_spread([r['gateway_extra_pct'] for r in rows])}% and the server "
              f"{_spread([r['server_pct'] for r in rows])}%; floor {_spread([r['floor_pct'] for r in rows])}%")
    print(f"gateway extra: its CPU minus the mean of the idle phases on either side; (threads): its "
          f"{', '.join(GATEWAY_DASH_THREADS)} threads, which only a subscriber wakes; floor: those threads + the "
          "server (free of the gateway's drift between phases; zenoh's own threads and the queries apart); "
          "server split: " + "; ".join(f"{k} = {v}" for k, v in SERVER_THREADS.items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.dashboard", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="s per phase (default 10)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of idle / dashboard / browser phases (default 3)")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.seconds <= 0:
        ap.error(f"--rounds {args.rounds} and --seconds {args.seconds:g}: need rounds >= 1 and seconds > 0")
    res = run(args.seconds, args.rounds)
    out = config.PROJECT_ROOT / "run" / "bench" / "dashboard.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    _print(res)
    print(f"JSON in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
