"""The chaos soak (``scripts/soak.sh --chaos``): kill -9 of a random real-time process, again and again.

The loop runs closed on a static tilt (channel 02) with the synthetic calibration, supervised
(``loop.supervise``, or ``loop.standby`` for hot standbys), beside an outside tool that holds a
static offset on DM channel 05 (`rtc.ops.dmwriter`) for the whole run. At seeded random moments
(``--seed``) it kills one RT process with SIGKILL; some kills come right after a new calibration
generation is loaded (the switch under way). From outside the loop, a reader of ``dm{NN}disp``
records the time of every DM frame and checks every value (finite, within the stroke). Per kill:
the DM's longest silence around it, whether the loop stayed closed (ctrl's ``loop`` parameter and a
residual below a tenth of the tilt), the residual (DM phase RMS, rad) before and after, and the
calibration generation of mvm's output after (must be the last one loaded). Totals: DM frames,
non-finite and out-of-stroke values (must be 0), what is left after the stop (must be nothing),
and, with standbys, their memory and CPU while they wait.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

import streams
from rtc import config, optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.control.inject import modal_surface, write_channel
from rtc.errors import RTCError
from rtc.ops.smoke import save_figures
from rtc.ops.soak import rss_kib
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import owner, runctl
from rtc.runtime.proc import dm_output, stream_name

__all__ = ["SilenceMeter", "run_chaos", "silence_table", "standby_cost", "chaos_conf", "run_plan", "generation_in_use", "main"]

TILT = 0.2  # rad RMS of tip on channel 02
SWITCH_EVERY = 4  # every 4th kill comes right after a new calibration generation


class SilenceMeter:
    """From outside the loop: the time of every DM frame, and its values checked (a thread)."""

    def __init__(self, conf):
        self.conf = conf
        self.stroke = conf.optics.dm.stroke_um
        self.times: list[int] = []  # CLOCK_MONOTONIC ns of each frame seen
        self.frames = self.nonfinite = self.beyond = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        s = streams.open(dm_output(self.conf))
        buf = np.empty(s.shape, s.dtype)
        rd = streams.Reader(s)
        try:
            while not self._stop.is_set():
                res = rd.wait(0.2)
                if res.status == streams.RECREATED:
                    try:
                        rd.reattach()
                    except streams.StreamError:
                        time.sleep(0.01)  # dmcomb re-creating it: back within a few ms
                    continue
                if not res:
                    continue
                stamp = s.read_into(buf)
                self.times.append(stamp.write_time_ns or time.monotonic_ns())
                self.frames += 1
                bad = ~np.isfinite(buf)
                self.nonfinite += int(bad.sum())
                self.beyond += int(np.sum(np.abs(buf[~bad]) > self.stroke * (1 + 1e-6)))
        finally:
            rd.close()
            s.close()

    def silence(self, t0_ns: int, t1_ns: int) -> float:
        """s, the longest interval without a DM frame from the last frame before ``t0_ns`` to ``t1_ns``."""
        t = np.asarray(self.times, np.int64)
        i = max(int(np.searchsorted(t, t0_ns)) - 1, 0)
        j = int(np.searchsorted(t, t1_ns))
        seg = t[i:j]
        return float(np.diff(seg).max() / 1e9) if len(seg) > 1 else float("inf")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _status(conf, proc):
    try:
        return StatusBlock.open(conf.loop.name, proc).snapshot()
    except Exception:
        return None


def _recovered(conf, proc: str, old: int):
    """The new process's pid once it owns ``proc``'s status and has processed frames, else None."""
    s = _status(conf, proc)
    return s["pid"] if s and s["pid"] != old and s["alive"] and s["loop_count"] > 2 else None


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not (v := pred()):
        if time.monotonic() > deadline:
            raise RTCError(f"chaos: {what} not within {timeout:.0f} s")
        time.sleep(0.005)
    return v


def standby_cost(conf, seconds: float = 5.0) -> dict:
    """RSS (MiB) and CPU (s of user+system over ``seconds``) of each waiting standby."""
    tick = os.sysconf("SC_CLK_TCK")

    def cpu(pid):
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / tick

    pids = {p.removesuffix(".standby"): pid for p, pid in runctl.loop_pids(conf).items() if p.endswith(".standby")}
    c0 = {p: cpu(pid) for p, pid in pids.items()}
    time.sleep(seconds)  # a measurement window, not a synchronisation
    return {p: {"rss_mib": rss_kib(pid) / 1024, "cpu_s": cpu(pid) - c0[p], "over_s": seconds}
            for p, pid in pids.items()}


def _outside_writer(conf) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "rtc.ops.dmwriter", "--conf", str(conf.path), "--um", "0.005"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=config.PROJECT_ROOT)
    line = p.stdout.readline()
    if json.loads(line or "{}").get("event") != "ready":
        raise RTCError(f"chaos: the outside DM writer did not start ({line!r})")
    return p


def _load(conf, cal) -> int:
    """Load ``cal`` into the loop as a new generation; its number."""
    load_into_loop(conf, cal)
    return int(cal.meta["generation"])


def _close_loop(conf, model, cal) -> tuple[ParamBlock, int]:
    gen = _load(conf, cal)
    zern = optics.modes.zernike(model, 1)
    write_channel(conf, 2, modal_surface(zern, {2: TILT}, first_index=2))
    ctrl = ParamBlock.open(conf.loop.name, "ctrl")
    ctrl.set("loop", True)
    return ctrl, gen


def run_plan(seed: int, kills: int) -> list[tuple[float, str]]:
    """The seeded kills: (wait before it, as a fraction 0.5..1 of the mean interval; the process killed)."""
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(0.5, 1.0)), str(rng.choice(runctl.RT_PROCS))) for _ in range(kills)]


def run_chaos(conf, kills: int, minutes: float, seed: int, say=print) -> dict:
    """Run the chaos soak on ``conf`` (supervised); return per-kill rows and totals."""
    if not (conf.loop.supervise or conf.loop.standby):
        raise RTCError(f"chaos: {conf.path} has loop.supervise and loop.standby false: nothing would restart "
                       "a killed process; set one of them")
    plan = run_plan(seed, kills)
    runctl.ensure_model(conf)
    model = optics.load_model(conf)
    writer = _outside_writer(conf)
    rows: list[dict] = []
    out: dict = {"seed": seed, "standby": bool(conf.loop.standby), "kills_planned": kills}
    try:
        runctl.start(conf, runctl.loop_procs(conf))
        cal = synthetic_calibration(conf, model)
        ctrl, gen = _close_loop(conf, model, cal)
        meter = SilenceMeter(conf)
        with streams.open(dm_output(conf)) as dm:
            def residual():
                return float(model.phase_rms(dm.read().data))

            _wait(lambda: residual() < 0.1 * TILT, 60, "the loop to close")
            if conf.loop.standby:
                _wait(lambda: sum(p.endswith(".standby") for p in runctl.loop_pids(conf)) == len(runctl.RT_PROCS)
                      and all(runctl.standby.is_ready(conf, p) for p in runctl.RT_PROCS), 600, "every standby")
                out["standby_cost"] = standby_cost(conf)
            gap = minutes * 60 / kills
            for k, (wait, victim) in enumerate(plan):
                time.sleep(gap * wait)  # a seeded random moment
                if k % SWITCH_EVERY == SWITCH_EVERY - 1:
                    gen = _load(conf, cal)  # the kill comes while the processes switch to it
                rows.append(_kill_one(conf, victim, meter, residual, ctrl, gen))
                r = rows[-1]
                say(f"kill {k + 1:3d}/{kills} {victim:8s} silence {1e3 * r['silence_s']:7.1f} ms  residual "
                    f"{r['residual_before']:.4f} -> {r['residual_after']:.4f} rad  closed {r['closed']}  "
                    f"gen {r['generation']}/{gen}")
        meter.close()
        out.update(dm_frames=meter.frames, nonfinite=meter.nonfinite, beyond_stroke=meter.beyond)
        ctrl.close()
    finally:
        pids = owner.registered_pids(conf)
        writer.stdin.close()
        writer.wait(10)
        runctl.stop(conf, quiet=True)
        out["left_after_stop"] = runctl.left_behind(conf, pids)
    out["rows"] = rows
    out["table"] = silence_table(rows)
    out["passed"] = bool(rows) and out["nonfinite"] == 0 and out["beyond_stroke"] == 0 and \
        not out["left_after_stop"] and all(r["closed"] and r["generation"] == r["generation_loaded"] for r in rows)
    return out


def generation_in_use(conf) -> int:
    """The calibration generation mvm's latest frame was made with (its tag; the stream opened anew, as a
    take-over or restart of mvm re-creates it)."""
    with streams.open(stream_name(conf, "modeval")) as s:
        return int(s.tag)


def _kill_one(conf, victim, meter, residual, ctrl, gen) -> dict:
    old = _status(conf, victim)["pid"]
    before = residual()
    t_kill = time.monotonic_ns()
    os.kill(old, 9)
    new = _wait(lambda: _recovered(conf, victim, old), 120, f"a new {victim}")
    t_back = time.monotonic_ns()
    time.sleep(0.5)  # the DM frames after the recovery, for the silence and the residual
    after = residual()
    return {"proc": victim, "old_pid": old, "new_pid": new, "t_kill_ns": t_kill,
            "recovered_s": (t_back - t_kill) / 1e9, "silence_s": meter.silence(t_kill, t_back + 500_000_000),
            "residual_before": before, "residual_after": after,
            "closed": bool(ctrl.values().loop) and after < 0.1 * TILT,
            "generation": generation_in_use(conf), "generation_loaded": gen}


def silence_table(rows: list[dict]) -> dict:
    """Median, p99 and max DM silence (ms) per killed process and over all kills."""
    table = {}
    for proc in (*runctl.RT_PROCS, "all"):
        s = np.array([r["silence_s"] for r in rows if proc in ("all", r["proc"])]) * 1e3
        if len(s):
            table[proc] = {"kills": int(len(s)), "median_ms": float(np.median(s)),
                           "p99_ms": float(np.percentile(s, 99)), "max_ms": float(s.max())}
    return table


def chaos_conf(conf, standby: bool | None):
    """``conf`` as given (``standby`` None), or a copy beside its run folder with ``loop.standby`` set
    (and ``loop.supervise`` on): the soak with and without standbys from one conf."""
    if standby is None:
        return conf
    import yaml

    data = config.raw(conf.path)
    data["loop"].update(standby=standby, supervise=True)
    path = Path(conf.loop.run_dir) / f"chaos-{'standby' if standby else 'restart'}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    for key in ("run_dir", "calib_dir", "cache_dir"):  # the copy lives elsewhere: its folders stay the conf's
        data["loop"][key] = str(getattr(conf.loop, key))
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def print_report(res: dict) -> None:
    print(f"\n{len(res['rows'])} kills ({'hot standbys' if res['standby'] else 'restarts'}), seed {res['seed']}; "
          f"DM frames {res['dm_frames']}, non-finite {res['nonfinite']}, beyond the stroke {res['beyond_stroke']}")
    print(f"{'killed':8s} {'kills':>5s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s}   (DM silence)")
    for proc, t in res["table"].items():
        print(f"{proc:8s} {t['kills']:5d} {t['median_ms']:10.1f} {t['p99_ms']:8.1f} {t['max_ms']:8.1f}")
    rows = res["rows"]
    print(f"loop closed after every kill: {all(r['closed'] for r in rows)} "
          f"({sum(r['closed'] for r in rows)}/{len(rows)}); residual before median "
          f"{np.median([r['residual_before'] for r in rows]):.4f} rad, after {np.median([r['residual_after'] for r in rows]):.4f}"
          f" (max {max(r['residual_after'] for r in rows):.4f}); calibration generation kept: "
          f"{all(r['generation'] == r['generation_loaded'] for r in rows)}")
    for proc, c in res.get("standby_cost", {}).items():
        print(f"standby {proc:8s} RSS {c['rss_mib']:6.1f} MiB, CPU {c['cpu_s']:.2f} s in {c['over_s']:.0f} s waiting")
    print("left after the stop: " + (", ".join(res["left_after_stop"]) or "nothing"))
    print("PASS" if res["passed"] else "FAIL")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/soak.sh --chaos", description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--standby", choices=("conf", "on", "off"), default="conf",
                    help="hot standbys as the conf says, or on/off in a copy of it")
    ap.add_argument("--json", default=None, help="default {run_dir}/chaos.json")
    a = ap.parse_args(argv)
    try:
        conf = chaos_conf(config.load(a.conf), {"conf": None, "on": True, "off": False}[a.standby])
        res = run_chaos(conf, a.kills, a.minutes, a.seed)
    except RTCError as exc:
        print(f"chaos: error: {exc}", file=sys.stderr)
        return 2
    print_report(res)
    return save_figures(res, a.json, Path(conf.loop.run_dir) / "chaos.json")


if __name__ == "__main__":
    raise SystemExit(main())
