"""Gateway benchmark on the real loop: set-to-frame time, stream gaps, gateway CPU, missed frames.

``python -m bench.gateway [--seconds 10] [--sets 20] [--stall 1.0]`` runs a private copy of
conf/plwfs.yaml (own loop name, DM, port, run folder), calibrated with the synthetic calibration
and closed on a static tilt, and measures, in one invocation:

1. missed frames of every loop process per phase of `--seconds`: no gateway (baseline), a
   gateway publishing telemetry only, a gateway also republishing `BENCH_STREAMS` with a client
   subscribed to everything, and the phase after that gateway is killed with SIGKILL;
2. the gateway's CPU use (utime + stime from /proc, % of one core) in each gateway phase, and
   in two more: a gateway republishing one batch stream, read from its history (modeval) or,
   without one, at every frame (modecmd);
3. per batch stream, what the client received in the streams phase: frames, gaps reported,
   counters missing; ``modeval`` has a history of 2000 frames, ``modecmd`` none, so the two are
   the same gateway with and without the history;
4. the same tally around one gateway stall (SIGSTOP for `--stall` s, then SIGCONT);
5. for `--sets` sets of ``ctrl.gain`` (alternating 0.15 and 0.2) by a separate client process,
   the exact time and number of camera frames from the set call to the first frame ctrl
   processed with it (ctrl's ``param_*`` status extras; `bench.gateway_set`), and the set's
   reply round trip (median, p99, max).

Figures are printed and written to ``run/bench/gateway.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench.gateway_set import start_setter, time_set
from bench.gateway_stall import Tally, stall
from rtc import config
from rtc.gateway.client import Client
from rtc.gateway.settings import client_endpoint
from rtc.params import StatusBlock
from rtc.runtime import runctl

RT_PROCS = ("dmcomb", "camsim", "wfsproc", "mvm", "ctrl")
BENCH_STREAMS = [  # the same gateway with (modeval) and without (modecmd) a history
    {"name": "modeval", "mode": "batch", "batch": 100, "history": 2000},
    {"name": "modecmd", "mode": "batch", "batch": 100, "history": 0},
    {"name": "wfssig", "mode": "decimate", "every": 50},
]
ONE_STREAM = {"gateway_one_batch_stream_with_history": BENCH_STREAMS[0],
              "gateway_one_batch_stream_without_history": BENCH_STREAMS[1]}


def private_conf(tmp: Path, streams_conf: list | None = None, tag: str = "") -> config.Section:
    """conf/plwfs.yaml with a loop name, DM index, port and run folder of this process."""
    data = yaml.safe_load(config.DEFAULT_CONF.read_text())
    name = f"gb{os.getpid() % 100000}"
    data["loop"].update(name=name, dm_index=10 + os.getpid() % 90, run_dir=str(tmp / name),
                        calib_dir=str(tmp / name / "calib"), cache_dir=str(config.PROJECT_ROOT / "cache"))
    data["zenoh"]["listen"] = f"tcp/127.0.0.1:{21000 + os.getpid() % 9000}"
    if streams_conf is not None:
        data["zenoh"]["streams"] = streams_conf
    path = tmp / f"{name}{tag}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def cpu_s(pid: int, tid: int | None = None) -> float:
    """CPU seconds (user + system) used so far by `pid`, or by its thread `tid` alone."""
    with open(f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def missed(conf) -> dict[str, int]:
    return {p: StatusBlock.open(conf.loop.name, p).snapshot()["missed_frames"] for p in RT_PROCS}


def phase(conf, seconds: float, pid: int | None = None) -> dict:
    """Missed frames per loop process (and the gateway's CPU) over `seconds`."""
    m0, t0 = missed(conf), time.monotonic()
    c0 = cpu_s(pid) if pid else 0.0
    time.sleep(seconds)
    m1, dt = missed(conf), time.monotonic() - t0
    out = {"seconds": round(dt, 2), "missed": {p: m1[p] - m0[p] for p in m0}}
    out["missed_total"] = sum(out["missed"].values())
    if pid:
        out["gateway_cpu_pct"] = round(100 * (cpu_s(pid) - c0) / dt, 2)
    return out


def start_gateway(conf) -> subprocess.Popen:
    """Start processes.gateway, its output to ``{run_dir}/logs/gateway-bench-N.out``; wait until it serves."""
    logs = Path(conf.loop.run_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log = logs / f"gateway-bench-{len(list(logs.glob('gateway-bench-*.out')))}.out"
    out = open(log, "w")
    p = subprocess.Popen([sys.executable, "-m", "processes.gateway", "--conf", str(conf.path)],
                         cwd=str(config.PROJECT_ROOT), stdout=out, stderr=subprocess.STDOUT, text=True)
    out.close()
    deadline = time.monotonic() + 120
    while "gateway: loop" not in log.read_text():
        if p.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"gateway did not start: {log.read_text()[-2000:]}")
        time.sleep(0.05)
    return p


def stop_gateway(p: subprocess.Popen, sig=signal.SIGTERM) -> None:
    p.send_signal(sig)
    p.wait(20)


def token_withdrawal_ms(conf, client: Client, proc: str, pid: int, timeout: float = 10.0) -> float | None:
    """Kill `proc` with SIGKILL; ms until its liveliness token's DELETE reaches `client`."""
    import zenoh

    sub = client.live_subscriber()
    t0 = time.monotonic_ns()
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.002)
        elif str(s.key_expr).endswith("/" + proc) and s.kind == zenoh.SampleKind.DELETE:
            return (time.monotonic_ns() - t0) / 1e6
    return None


def stats(xs: list[float]) -> dict:
    a = np.asarray(xs, float)
    if not len(a):
        return {"n": 0}
    return {"n": len(a), "median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def start_closed_on_tilt(conf) -> None:
    """Start the RT processes, load the synthetic calibration, inject a tilt on channel 02, close, settle."""
    from rtc import optics
    from rtc.calib.products import load_into_loop
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.control.inject import modal_surface, write_channel
    from rtc.params import ParamBlock

    runctl.start(conf, RT_PROCS, timeout=180)
    model = optics.load_model(conf)
    load_into_loop(conf, synthetic_calibration(conf, model))
    write_channel(conf, 2, modal_surface(optics.modes.zernike(model, 3), {2: 0.2}, first_index=2))
    ParamBlock.open(conf.loop.name, "ctrl").set("loop", True)
    time.sleep(2.0)  # settle (the integrator's e-folding time is ~5 frames)


def run(seconds: float, nsets: int, stall_s: float = 1.0) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="gwbench"))
    conf = private_conf(tmp, streams_conf=BENCH_STREAMS)
    conf_tel = private_conf(tmp, streams_conf=[], tag="_telemetry")
    res: dict = {"conf": str(conf.path), "rate_hz": conf.loop.rate_hz}
    try:
        start_closed_on_tilt(conf)
        res["no_gateway"] = phase(conf, seconds)
        gw = start_gateway(conf_tel)
        res["gateway_telemetry_only"] = phase(conf, seconds, gw.pid)
        stop_gateway(gw)
        for key, spec in ONE_STREAM.items():  # the CPU of one batch stream, read with and without its history
            one = private_conf(tmp, streams_conf=[spec], tag=f"_{spec['name']}")
            gw = start_gateway(one)
            with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=5.0) as c:
                c.subscribe_stream(spec["name"], capacity=4096)
                res[key] = phase(conf, seconds, gw.pid)
            stop_gateway(gw)
        gw = start_gateway(conf)
        endpoint = client_endpoint(conf.zenoh.listen)
        with Client(conf.loop.name, [endpoint], timeout=5.0) as c:
            c.subscribe_telemetry("*")
            subs = {s.name: c.subscribe_stream(s.name, capacity=4096) for s in conf.zenoh.streams}
            tally = Tally(c, {n: sub for n, sub in subs.items() if n in ("modeval", "modecmd")})
            res["gateway_streams_and_client"] = phase(conf, seconds, gw.pid)
            tally.collect(0.5)
            res["streams_phase"] = tally.counts()
            gsnap = c.status()["gateway"]["extra"]
            res["stream_gaps"] = {"frames": gsnap["stream_frames"], "gaps": gsnap["stream_gaps"]}
            res["stall"] = stall(tally, gw.pid, stall_s)
            sets, skipped = [], 0
            setter = start_setter(conf, endpoint)
            try:
                for i in range(nsets):
                    r = time_set(conf, setter, 0.15 if i % 2 == 0 else 0.2)
                    if r is None:
                        skipped += 1
                    else:
                        sets.append(r)
                    time.sleep(0.2)
            finally:
                setter.stdin.close()
                setter.wait(20)
        res["set_to_frame_ms"] = stats([r["ms"] for r in sets])
        res["set_to_frame_frames"] = stats([r["frames"] for r in sets])
        res["set_reply_ms"] = stats([r["ack_ms"] for r in sets])
        res["sets_not_timed"] = skipped
        res["sets"] = sets  # every timed set: ms, frames, ack_ms, version
        stop_gateway(gw, signal.SIGKILL)
        res["after_gateway_killed"] = phase(conf, seconds)
        gw = start_gateway(conf)  # a restarted gateway: time a killed process's token withdrawal
        with Client(conf.loop.name, [client_endpoint(conf.zenoh.listen)], timeout=5.0) as c:
            res["token_withdrawn_ms"] = token_withdrawal_ms(conf, c, "ctrl", runctl.loop_pids(conf)["ctrl"])
        stop_gateway(gw)
    finally:
        runctl.stop(conf, quiet=True)
    return res


def report(res: dict) -> None:
    print(f"gateway benchmark, loop at {res['rate_hz']:g} Hz, conf {res['conf']}")
    print(f"{'phase':40s} {'s':>6s} {'missed':>7s}  per process                                  gateway CPU")
    for key in ("no_gateway", "gateway_telemetry_only", *ONE_STREAM, "gateway_streams_and_client",
                "after_gateway_killed"):
        ph = res[key]
        per = " ".join(f"{p}={n}" for p, n in ph["missed"].items())
        cpu = f"{ph['gateway_cpu_pct']:.1f}% of a core" if "gateway_cpu_pct" in ph else "-"
        print(f"{key:40s} {ph['seconds']:6.1f} {ph['missed_total']:7d}  {per:44s} {cpu}")
    base = max(res["no_gateway"]["missed_total"], 1)
    print(f"missed frames with gateway+streams / without: {res['gateway_streams_and_client']['missed_total'] / base:.2f}"
          f" (baseline {res['no_gateway']['missed_total']} in {res['no_gateway']['seconds']} s)")
    g = res["stream_gaps"]
    print(f"stream republishing (gateway telemetry): {g['gaps']:.0f} frames lost of {g['frames'] + g['gaps']:.0f}")
    hist = {s["name"]: s.get("history", 0) for s in BENCH_STREAMS}
    for title, tally in (("streams phase", res["streams_phase"]),
                         (f"gateway stalled {res['stall']['stall_s']:g} s", res["stall"]["streams"])):
        for name, t in tally.items():
            print(f"{title:24s} {name:8s} history {hist[name]:5d}: {t['frames']:6d} frames received, "
                  f"gaps {t['gaps']:5d}, counters missing {t['missing']:5d}, in order {t.get('in_order')}")
    for key, unit in (("set_to_frame_ms", "ms"), ("set_to_frame_frames", "frames"), ("set_reply_ms", "ms")):
        s = res[key]
        if s["n"]:
            print(f"{key:28s} median {s['median']:8.3f}  p99 {s['p99']:8.3f}  max {s['max']:8.3f} {unit}  (n={s['n']})")
    print(f"sets not timed: {res['sets_not_timed']}")
    print(f"liveliness token of a SIGKILLed ctrl withdrawn after {res['token_withdrawn_ms']} ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.gateway", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="s per phase")
    ap.add_argument("--sets", type=int, default=20, help="gain sets to time")
    ap.add_argument("--stall", type=float, default=1.0, help="s the gateway is stopped (SIGSTOP) in the stall test")
    ap.add_argument("--out", default=str(config.PROJECT_ROOT / "run" / "bench" / "gateway.json"))
    args = ap.parse_args(argv)
    res = run(args.seconds, args.sets, args.stall)
    report(res)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
