"""Dashboard benchmark on the real loop: the dashboard's CPU, the gateway's extra publishing, the loop's frames.

``python -m bench.dashboard [--seconds 15]`` runs a private copy of conf/plwfs.yaml (own loop name,
DM, ports, run folder; synthetic calibration, closed on a static tilt) and, in one run of the loop,
measures four phases of `--seconds` each:

1. ``gateway_alone``: the gateway of the conf without what the dashboard needs (``zenoh.streams``
   without ``modecmd``, no ``dashboard.views``), nobody subscribed;
2. ``dashboard_streams``: the gateway restarted with them (modecmd batched, camera and DM views),
   still nobody subscribed (streams and views are read only while someone subscribes);
3. ``dashboard``: the dashboard server running (its hub subscribes to everything), no browser;
4. ``dashboard_browser``: the same with a headless chromium on the page.

Per phase: the gateway's CPU, the dashboard server's, the browser's (its process tree), in % of
one core (utime + stime from /proc), and apart the CPU of the gateway's threads only a dashboard
wakes (`GATEWAY_DASH_THREADS`, by their OS names); missed frames of each loop process; the end-to-end latency
of the DM frames (camera frame written -> DM written, off the ``dm{NN}disp`` stamps, sampled at
~100 Hz: median, p99, max); with a browser, the refreshes the server sent it per second (its
``/stats``: 10 when the browser keeps up; a browser that falls behind stalls the server's
writes, and the server's CPU then drops with the refreshes it sends). Printed, and written to
``run/bench/dashboard.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import yaml

import streams
from bench.gateway import cpu_s, missed, private_conf, start_closed_on_tilt, start_gateway, stats, stop_gateway
from rtc import config
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output

__all__ = ["run", "main"]


def _variant(conf: config.Section, tag: str, streams_conf: list, views: list, port: int) -> config.Section:
    """The loop's conf with other gateway streams and views (same loop, DM, ports, folders)."""
    data = yaml.safe_load(Path(conf.path).read_text())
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


def _thread_cpu_s(pid: int, names: tuple[str, ...]) -> float:
    """CPU seconds so far of `pid`'s threads named `names` (their OS names, `name_os_thread`)."""
    total = 0.0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                if f.read().strip() not in names:
                    continue
            total += cpu_s(pid, int(tid))
        except OSError:
            continue
    return total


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


def _phase(conf, seconds: float, lat: _Latency, gateway: int, dash: int | None, browser_pids,
           url: str | None = None) -> dict:
    s0 = _sent(url)
    m0, t0 = missed(conf), time.monotonic()
    g0, gt0 = cpu_s(gateway), _thread_cpu_s(gateway, GATEWAY_DASH_THREADS)
    d0 = cpu_s(dash) if dash else 0.0
    bp = browser_pids() if browser_pids else set()
    b0 = _cpu(bp)
    lat.take()
    time.sleep(seconds)
    m1, dt = missed(conf), time.monotonic() - t0
    out = {"seconds": round(dt, 2), "gateway_cpu_pct": round(100 * (cpu_s(gateway) - g0) / dt, 2),
           "gateway_dash_threads_cpu_pct": round(100 * (_thread_cpu_s(gateway, GATEWAY_DASH_THREADS) - gt0) / dt, 2),
           "missed": {p: m1[p] - m0[p] for p in m0}, "latency_ms": stats(lat.take())}
    out["missed_total"] = sum(out["missed"].values())
    if dash:
        out["dashboard_cpu_pct"] = round(100 * (cpu_s(dash) - d0) / dt, 2)
    if bp:
        out["browser_cpu_pct"] = round(100 * (_cpu(bp) - b0) / dt, 2)
    s1 = _sent(url)
    if s0 is not None and s1 is not None:
        out["refreshes_per_s"] = round((s1["messages"] - s0["messages"]) / dt, 2)
        out["sent_kB_per_s"] = round((s1["bytes"] - s0["bytes"]) / dt / 1e3, 1)
    return out


def run(seconds: float) -> dict:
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
                 "load_average": os.getloadavg()}
    dash = None
    gw = None
    try:
        start_closed_on_tilt(conf)
        lat = _Latency(dm_output(conf))
        lat.start()
        gw = start_gateway(alone)
        time.sleep(2.0)
        res["gateway_alone"] = _phase(conf, seconds, lat, gw.pid, None, None)
        stop_gateway(gw)
        gw = start_gateway(full)
        time.sleep(2.0)
        res["dashboard_streams"] = _phase(conf, seconds, lat, gw.pid, None, None)
        dash, url = launch.start(full)
        time.sleep(5.0)  # the hub subscribes, the views start
        res["dashboard"] = _phase(conf, seconds, lat, gw.pid, dash.pid, None)
        known = {gw.pid, dash.pid, *runctl.loop_pids(conf).values()}
        with browser() as b:
            page = open_page(b, url)
            time.sleep(5.0)
            res["dashboard_browser"] = _phase(conf, seconds, lat, gw.pid, dash.pid,
                                              lambda: _children(os.getpid()) - known, url)
            page.close()
        lat.halt.set()
        res["load_average_end"] = os.getloadavg()
    finally:
        launch.stop(dash)
        if gw is not None and gw.poll() is None:
            stop_gateway(gw)
        runctl.stop(conf, quiet=True)
    return res


def _print(res: dict) -> None:
    print(f"loop at {res['rate_hz']:.0f} Hz, {res['seconds_per_phase']:g} s per phase, "
          f"load average {res['load_average'][0]:.1f} -> {res['load_average_end'][0]:.1f}")
    print(f"{'phase':20s} {'gateway %':>9s} {'(threads)':>9s} {'dash %':>7s} {'browser %':>9s} {'missed':>7s} "
          f"{'lat med':>8s} {'p99':>7s} {'max':>7s}  ms")
    for key in ("gateway_alone", "dashboard_streams", "dashboard", "dashboard_browser"):
        r = res[key]
        lat = r["latency_ms"]
        print(f"{key:20s} {r['gateway_cpu_pct']:9.1f} {r['gateway_dash_threads_cpu_pct']:9.1f} "
              f"{r.get('dashboard_cpu_pct', 0):7.1f} "
              f"{r.get('browser_cpu_pct', 0):9.1f} {r['missed_total']:7d} {lat.get('median', float('nan')):8.3f} "
              f"{lat.get('p99', float('nan')):7.3f} {lat.get('max', float('nan')):7.3f}")
    for key, what in (("dashboard", "without a browser"), ("dashboard_browser", "with a browser on the page")):
        extra = res[key]["gateway_cpu_pct"] - res["gateway_alone"]["gateway_cpu_pct"]
        total = extra + res[key]["dashboard_cpu_pct"]
        print(f"dashboard's extra cost {what}: gateway {extra:+.1f}% + server "
              f"{res[key]['dashboard_cpu_pct']:.1f}% = {total:.1f}% of a core (target < 10%; the browser apart)")
    r = res["dashboard_browser"]
    print(f"(threads): the gateway's {', '.join(GATEWAY_DASH_THREADS)} threads, which only a subscriber wakes: "
          f"{r['gateway_dash_threads_cpu_pct']:.1f}% with the browser (a floor of its extra, free of the drift "
          "between phases; zenoh's own threads and the queries apart)")
    if "refreshes_per_s" in r:
        print(f"the server sent the browser {r['refreshes_per_s']:.1f} refreshes/s ({r['sent_kB_per_s']:.0f} kB/s; "
              "10/s when the browser keeps up)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.dashboard", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="s per phase (default 15)")
    args = ap.parse_args(argv)
    res = run(args.seconds)
    out = config.PROJECT_ROOT / "run" / "bench" / "dashboard.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    _print(res)
    print(f"JSON in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
