"""Restart benchmark: kill -9 of each RT process, then ``scripts/restart.sh PROC``, to the first frame of its replacement.

Runs the loop's five RT processes on CONF (loop closed on a synthetic calibration), and for each
process, ``--reps`` times: SIGKILL, run ``scripts/restart.sh PROC CONF`` (or, with
``--supervise``, let the conf's supervisor do it), and read off the replacement's status block
when each phase ended (all CLOCK_MONOTONIC):

- ``spawn``: the kill to the replacement's exec (its /proc start time, 10 ms resolution);
- ``imports``: exec to its status block created (interpreter, imports, conf, parameter block);
- ``setup``: block to state "running" (streams opened, kernels loaded from numba's cache);
- ``first frame``: "running" to its first processed frame;
- ``total``: the kill to the first frame; ``script`` the wall time of restart.sh itself.

Prints median and max per process and phase; writes ``{run_dir}/bench/restart.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from rtc import config  # noqa: E402
from rtc.params import StatusBlock  # noqa: E402
from rtc.runtime import runctl  # noqa: E402

PHASES = ("spawn", "imports", "setup", "first_frame", "total", "script")
_TCK = os.sysconf("SC_CLK_TCK")


def _exec_time_ns(pid: int) -> int:
    """CLOCK_MONOTONIC ns at which ``pid`` started (its /proc start time is on CLOCK_BOOTTIME)."""
    with open(f"/proc/{pid}/stat") as f:
        start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
    skew = time.clock_gettime_ns(time.CLOCK_BOOTTIME) - time.monotonic_ns()
    return start_ticks * 1_000_000_000 // _TCK - skew


def _first_frame(conf, proc: str, old_pid: int, timeout: float) -> dict:
    """Poll (1 ms) until the replacement of ``old_pid`` has processed a frame; its phase times."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            st = StatusBlock.open(conf.loop.name, proc)
        except Exception:
            time.sleep(0.001)
            continue
        snap = st.snapshot()
        if snap["pid"] != old_pid and snap["alive"] and snap["loop_count"] > 0 and snap["running_ns"]:
            ticks = st.tick_times()
            st.close()
            return {"pid": snap["pid"], "block_ns": snap["started_ns"], "running_ns": snap["running_ns"],
                    "first_ns": int(ticks[0])}
        st.close()
        time.sleep(0.001)
    raise RuntimeError(f"{proc}: no frame from a replacement within {timeout:.0f} s")


def one_restart(conf, proc: str, supervised: bool, timeout: float = 60.0) -> dict:
    """Kill ``proc`` with SIGKILL, restart it, return the phase durations in s."""
    old = StatusBlock.open(conf.loop.name, proc).snapshot()["pid"]
    t_kill = time.monotonic_ns()
    os.kill(old, signal.SIGKILL)
    script = float("nan")
    if not supervised:
        while runctl._alive(old):
            time.sleep(0.001)
        t0 = time.monotonic()
        subprocess.run([str(REPO / "scripts" / "restart.sh"), proc, str(conf.path)], check=True,
                       stdout=subprocess.DEVNULL, timeout=timeout)
        script = time.monotonic() - t0
    r = _first_frame(conf, proc, old, timeout)
    t_exec = _exec_time_ns(r["pid"])
    return {"spawn": (t_exec - t_kill) / 1e9, "imports": (r["block_ns"] - t_exec) / 1e9,
            "setup": (r["running_ns"] - r["block_ns"]) / 1e9, "first_frame": (r["first_ns"] - r["running_ns"]) / 1e9,
            "total": (r["first_ns"] - t_kill) / 1e9, "script": script}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--reps", type=int, default=3, help="restarts per process")
    ap.add_argument("--procs", default=",".join(runctl.RT_PROCS))
    ap.add_argument("--supervise", action="store_true", help="the conf's supervisor restarts (loop.supervise)")
    ap.add_argument("--out", default=None, help="JSON (default {run_dir}/bench/restart.json)")
    a = ap.parse_args(argv)
    conf = config.load(a.conf)
    procs = [p for p in a.procs.split(",") if p]
    extra = ("supervise",) if a.supervise else ()
    runctl.start(conf, (*runctl.RT_PROCS, *extra))
    runs: dict[str, list[dict]] = {p: [] for p in procs}
    try:
        from rtc import optics
        from rtc.calib.products import load_into_loop
        from rtc.calib.synthetic import synthetic_calibration
        from rtc.params import ParamBlock

        load_into_loop(conf, synthetic_calibration(conf, optics.load_model(conf)))
        with ParamBlock.open(conf.loop.name, "ctrl") as ctrl:
            ctrl.set("loop", True)
        time.sleep(2.0)
        for rep in range(a.reps):
            for proc in procs:
                r = one_restart(conf, proc, a.supervise)
                runs[proc].append(r)
                print(f"  {proc:8s} #{rep + 1}: kill -> first frame {r['total']:.2f} s", flush=True)
                time.sleep(1.0)
    finally:
        runctl.stop(conf, quiet=True)
    print(f"\nrestart phases, s (median / max of {a.reps}; loadavg {os.getloadavg()[0]:.1f}, {os.cpu_count()} CPUs)")
    print("process  " + "".join(f"{ph:>16s}" for ph in PHASES))
    summary = {}
    for proc, rs in runs.items():
        summary[proc] = {ph: {"median": float(np.median([r[ph] for r in rs])), "max": float(np.max([r[ph] for r in rs]))}
                         for ph in PHASES}
        print(f"{proc:8s} " + "".join(f"{summary[proc][ph]['median']:8.2f}/{summary[proc][ph]['max']:<7.2f}"
                                      for ph in PHASES))
    out = Path(a.out) if a.out else Path(conf.loop.run_dir) / "bench" / "restart.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "conf": str(conf.path),
                               "loadavg_1min": os.getloadavg()[0], "supervised": a.supervise,
                               "runs": runs, "summary": summary}, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
