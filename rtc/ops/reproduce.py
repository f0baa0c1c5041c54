"""The whole paper in one command (scripts/reproduce.sh): every experiment on its loop, measured, and one report.

For each conf of the paper's experiments, in turn: start its loop, calibrate it (measured:
dark, reference, push-pull response matrix, control matrix; ``rtc calib all``), run its
experiments with that calibration (``rtc exp NAME --calib DIR``), stop the loop. Then write one
report, ``{run_dir}/report/index.html`` and ``report.md`` beside it (``--out``): every figure,
the paper's numbers beside the model's and ours, what each experiment printed (what differs and
why), and the environment (commit, machine, real-time limits, conf hashes, dates, wall time).

``--quick`` runs the same steps with each experiment's reduced scan (``--quick``) and a one-cycle
calibration: the same report in a few minutes, for CI (tests/test_reproduce.py). Every step
prints a progress line with the time spent and an estimate of the time left. A step that fails
is reported as such (its output is in the report) and the next conf goes on; the exit code is 1.
"""

from __future__ import annotations

import argparse
import hashlib
import html
import json
import os
import platform
import resource
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtc import config
from rtc.errors import RTCError
from rtc.runtime import runctl

__all__ = ["PLAN", "PAPER", "Step", "plan", "run", "main"]

ROOT = config.PROJECT_ROOT

# (conf key, default conf, experiments run on that loop)
PLAN = (
    ("plwfs", "conf/plwfs.yaml", ("latency", "static")),
    ("lwe", "conf/lwe.yaml", ("lwe",)),
    ("dynamic", "conf/dynamic.yaml", ("dynamic",)),
    ("stability", "conf/stability.yaml", ("stability",)),
)

# s per step on a quiet 2-core machine (full, quick): the progress line's estimate of the time left
ESTIMATE_S = {"start": (8, 8), "calibrate": (15, 10), "latency": (20, 10), "static": (330, 25), "lwe": (250, 30),
              "dynamic": (270, 50), "stability": (100, 40), "stop": (2, 2)}


def _paper_latency_ms() -> float:
    from rtc.exp.latency import PAPER_MS

    return PAPER_MS


# The paper's figures (Lin et al., Subaru/SCExAO), as the report quotes them.
PAPER = {
    "static_fraction": "~95% (= g/(1-l+g))",
    "static_stable": "about +-1.6 rad RMS",
    "lwe_dof": "8 of 11",
    "lwe_under": "5-10%",
    "dynamic_0db_hz": {"0.03": "15", "0.1": "23", "0.2": "32"},
    "dynamic_1hz": {"0.03": "~4x", "0.1": "~10x", "0.2": "~12x"},
    "stability_err": "~1.4 after a week",
}


@dataclass
class Step:
    """One step of the run: what it does, on which conf, and what happened."""

    kind: str                      # start, calibrate, an experiment's name, stop
    key: str                       # the conf's key in PLAN
    conf_path: str
    argv: list[str] = field(default_factory=list)
    ok: bool | None = None
    seconds: float = 0.0
    output: str = ""

    @property
    def label(self) -> str:
        return f"{self.kind} ({self.conf_path})"


def plan(confs: dict[str, str], quick: bool) -> list[Step]:
    """The steps, in order, for confs {key: path}."""
    steps = []
    for key, default, exps in PLAN:
        path = confs.get(key, default)
        calib_dir = str(config.load(path).loop.calib_dir)
        steps.append(Step("start", key, path))
        steps.append(Step("calibrate", key, path, ["calib", "all", "--conf", path, "--quiet"]
                          + (["--cycles", "1", "--dark-frames", "100", "--ref-frames", "100"] if quick else [])))
        for name in exps:
            if name == "latency":
                argv = ["exp", "latency", "--conf", path] + (["--pokes", "20"] if quick else [])
            else:
                argv = ["exp", name, "--conf", path, "--calib", calib_dir] + (["--quick"] if quick else [])
            steps.append(Step(name, key, path, argv))
        steps.append(Step("stop", key, path))
    return steps


def _clock(s: float) -> str:
    s = max(int(round(s)), 0)
    return f"{s // 60}:{s % 60:02d}"


def _run_cli(argv: list[str], log) -> tuple[bool, str]:
    """``python -m rtc.cli ARGV`` in a subprocess; its output to ``log`` as it comes, and returned."""
    p = subprocess.Popen([sys.executable, "-m", "rtc.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=str(ROOT), bufsize=1)
    out = []
    for line in p.stdout:
        out.append(line)
        log.write(line)
        log.flush()
    return p.wait() == 0, "".join(out)


def run(confs: dict[str, str], quick: bool, out: Path, echo=print) -> int:
    """Run every step and write the report under ``out``; 0 if every step passed."""
    steps = plan(confs, quick)
    out.mkdir(parents=True, exist_ok=True)
    env = environment(confs)
    t0 = time.monotonic()
    est = [ESTIMATE_S[s.kind][1 if quick else 0] for s in steps]
    failed_key = None
    with open(out / "run.log", "w") as log:
        for i, step in enumerate(steps):
            spent = time.monotonic() - t0
            # this machine against the estimate: the median over the steps done so far (one slow
            # start that compiles the kernels should not triple the estimate of everything after)
            ratios = [s.seconds / e for s, e in zip(steps[:i], est[:i]) if s.kind not in ("start", "stop") and s.ok]
            pace = float(np.median(ratios)) if ratios else 1.0
            echo(f"[{i + 1:2d}/{len(steps)}] {_clock(spent)} spent, ~{_clock(pace * sum(est[i:]))} left: "
                 f"{step.label}")
            log.write(f"\n==== {step.label}\n")
            t1 = time.monotonic()
            conf = config.load(step.conf_path)
            if failed_key == step.key and step.kind != "stop":
                step.ok, step.output = False, "skipped: an earlier step on this loop failed"
            elif step.kind == "start":
                try:
                    runctl.start(conf, runctl.RT_PROCS, timeout=300.0)  # generous: a loaded machine starts slowly
                    step.ok = True
                except RTCError as exc:
                    step.ok, step.output = False, str(exc)
            elif step.kind == "stop":
                runctl.stop(conf, quiet=True)
                step.ok = True
            else:
                step.ok, step.output = _run_cli(step.argv, log)
            if not step.ok and step.kind in ("start", "calibrate"):
                failed_key = step.key
            step.seconds = time.monotonic() - t1
            if not step.ok:
                echo(f"        FAILED after {_clock(step.seconds)}: {step.output.strip().splitlines()[-1:] or ''}")
    env["wall_s"] = time.monotonic() - t0
    env["finished_utc"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    env["loadavg_end"] = os.getloadavg()
    write_report(out, steps, env, quick)
    echo(f"done in {_clock(env['wall_s'])}: {sum(bool(s.ok) for s in steps)} of {len(steps)} steps passed; "
         f"report {out / 'index.html'} (and report.md)")
    return 0 if all(s.ok for s in steps) else 1


# ---------------------------------------------------------------------------------------- report
def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=str(ROOT), timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def _limit(which: int) -> str:
    soft, _hard = resource.getrlimit(which)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


def environment(confs: dict[str, str]) -> dict:
    """Commit, machine, real-time limits, versions, the hash of every conf, the date."""
    from importlib.metadata import version

    dirty = _git("status", "--porcelain", "--untracked-files=no")
    hashes = {}
    for key, default, _ in PLAN:
        path = confs.get(key, default)
        hashes[path] = hashlib.sha256(json.dumps(config.raw(path), sort_keys=True, default=str).encode()).hexdigest()[:16]
    return {
        "commit": (_git("rev-parse", "HEAD") or "?") + (" (with uncommitted changes)" if dirty else ""),
        "branch": _git("rev-parse", "--abbrev-ref", "HEAD"),
        "host": platform.node(), "platform": platform.platform(), "cpu": _cpu_model(), "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "versions": {p: version(p) for p in ("numpy", "numba", "scipy", "hcipy", "eclipse-zenoh")
                     if _has(p)},
        "rlimit_rtprio": _limit(resource.RLIMIT_RTPRIO), "rlimit_memlock": _limit(resource.RLIMIT_MEMLOCK),
        "euid": os.geteuid(), "loadavg_start": os.getloadavg(), "conf_sha256": hashes,
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }


def _has(pkg: str) -> bool:
    from importlib.metadata import PackageNotFoundError, version

    try:
        version(pkg)
        return True
    except PackageNotFoundError:
        return False


def _result(conf_path: str, name: str) -> dict | None:
    d = Path(config.load(conf_path).loop.run_dir) / "exp" / name
    f = d / ("latency.json" if name == "latency" else "result.json")
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


def _f(v, spec: str = ".3g", unit: str = "") -> str:
    return "-" if not isinstance(v, (int, float)) else format(v, spec) + unit


def numbers(steps: list[Step]) -> list[tuple[str, str, str, str]]:
    """Rows (quantity, the paper, the model, this bench) from the experiments' result files."""
    rows: list[tuple[str, str, str, str]] = []
    exp = {s.kind: s.conf_path for s in steps if s.kind not in ("start", "calibrate", "stop")}
    if "latency" in exp and (r := _result(exp["latency"], "latency")):
        rows.append(("loop latency, DM poke to WFS response (ms, mean)", f"{_paper_latency_ms():g}",
                     _f((r.get("model") or {}).get("expected_mean_ms"), ".2f"), _f(r.get("latency_ms"), ".2f")))
    if "static" in exp and (r := _result(exp["static"], "static")):
        pm = r.get("per_mode") or {}
        rows.append(("static correction fraction, per Zernike", PAPER["static_fraction"],
                     _f(100 * r["expected_fraction"], ".2f", "%") if "expected_fraction" in r else "-",
                     ", ".join(f"Z{k} {_f(100 * m['fraction'], '.1f', '%')}" for k, m in pm.items() if "fraction" in m)))
        rows.append(("static stable range, rad RMS", PAPER["static_stable"], "-",
                     ", ".join(f"Z{k} {m.get('stable_range_rad')}" for k, m in pm.items())))
    if "lwe" in exp and (r := _result(exp["lwe"], "lwe")):
        rows.append(("LWE degrees of freedom sensed", PAPER["lwe_dof"], _f(r.get("dof_sensed_model"), "d"),
                     f"{_f(r.get('dof_sensed'), 'd')} of 11 (s/s_max >= {r.get('threshold')})"))
        seg = r.get("per_segment") or {}
        rows.append(("LWE segment-piston under-correction", PAPER["lwe_under"], "0% (the integrator's fraction)",
                     ", ".join(f"seg {k} {_f(100 * m.get('under_correction', float('nan')), '.1f', '%')}"
                               for k, m in seg.items())))
    if "dynamic" in exp and (r := _result(exp["dynamic"], "dynamic")):
        for g, m in (r.get("per_gain") or {}).items():
            rows.append((f"0 dB of the rejection, gain {g} (Hz)", PAPER["dynamic_0db_hz"].get(g, "-"),
                         _f(m.get("zero_db_hz_model"), ".1f"), _f(m.get("zero_db_hz"), ".1f")))
            rows.append((f"rejection at 1 Hz, gain {g} (amplitude)", PAPER["dynamic_1hz"].get(g, "-"),
                         _f(m.get("rejection_1hz_model_amplitude"), ".1f", "x"),
                         _f(m.get("rejection_1hz_amplitude"), ".1f", "x")))
    if "stability" in exp and (r := _result(exp["stability"], "stability")):
        for row in r.get("rows") or []:
            rows.append((f"selfRM err |A0+ An - I| after {row['days']:g} days",
                         PAPER["stability_err"] if row["days"] >= 7 else "-",
                         _f(row.get("err_model"), ".2f"), _f(row.get("err_measured"), ".2f")))
    return rows


def _figures(steps: list[Step], out: Path) -> list[tuple[str, str]]:
    """Copy each experiment's PNG into ``out/figs``; (experiment, relative path)."""
    figs = []
    (out / "figs").mkdir(exist_ok=True)
    for s in steps:
        if s.kind in ("start", "calibrate", "stop"):
            continue
        src = Path(config.load(s.conf_path).loop.run_dir) / "exp" / s.kind / f"{s.kind}.png"
        if src.is_file():
            shutil.copyfile(src, out / "figs" / src.name)
            figs.append((s.kind, f"figs/{src.name}"))
    return figs


def _calibration_kind(steps: list[Step]) -> dict[str, str]:
    kinds = {}
    for s in steps:
        if s.kind not in ("start", "calibrate", "stop") and (r := _result(s.conf_path, s.kind)):
            kinds[s.kind] = str(r.get("calibration", "-"))
    return kinds


def _md_row(cells) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def write_report(out: Path, steps: list[Step], env: dict, quick: bool) -> None:
    """``out/index.html`` and ``out/report.md``: figures, numbers, the experiments' text, environment."""
    rows = numbers(steps)
    figs = _figures(steps, out)
    calib = _calibration_kind(steps)
    title = "plwfs-rtc: the paper's experiments on this bench" + (" (quick: reduced scans)" if quick else "")
    envrows = [("commit", env["commit"]), ("branch", env["branch"]), ("machine", f"{env['host']}: {env['cpu']}, "
               f"{env['cpus']} CPUs, {env['platform']}"), ("python", env["python"]),
               ("packages", ", ".join(f"{k} {v}" for k, v in env["versions"].items())),
               ("real-time limits", f"euid {env['euid']}, RLIMIT_RTPRIO {env['rlimit_rtprio']}, "
                                    f"RLIMIT_MEMLOCK {env['rlimit_memlock']}"),
               ("load average (1, 5, 15 min)", f"start {tuple(round(x, 1) for x in env['loadavg_start'])}, "
                                               f"end {tuple(round(x, 1) for x in env['loadavg_end'])}"),
               ("started / finished", f"{env['started_utc']} / {env['finished_utc']}"),
               ("wall time", _clock(env["wall_s"])),
               *((f"conf {p}", f"sha256 {h}") for p, h in env["conf_sha256"].items())]
    steprows = [(s.label, "ok" if s.ok else "FAILED", _clock(s.seconds)) for s in steps]
    # Markdown
    md = [f"# {title}", "", "## The paper's numbers, the model's and ours", "",
          "| quantity | the paper | the model | this bench |", "| --- | --- | --- | --- |"]
    md += [_md_row(r) for r in rows] or ["| (no result) | | | |"]
    md += ["", "Calibration used by each experiment: " + (", ".join(f"{k}: {v}" for k, v in calib.items()) or "-"),
           "", "## Figures", ""]
    md += [f"![{name}]({path})" for name, path in figs]
    md += ["", "## What each experiment said (what differs and why)", ""]
    for s in steps:
        if s.output and s.kind not in ("start", "stop"):
            md += [f"### {s.label}", "", "```", s.output.rstrip(), "```", ""]
    md += ["## Steps", "", "| step | result | time |", "| --- | --- | --- |"]
    md += [_md_row(r) for r in steprows]
    md += ["", "## Environment", "", "| | |", "| --- | --- |"] + [_md_row(r) for r in envrows]
    (out / "report.md").write_text("\n".join(md) + "\n")
    # HTML
    e = html.escape

    def table(head, body):
        return ("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in r) + "</tr>" for r in body) + "</table>")

    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title><style>"
             "body{font-family:sans-serif;max-width:70em;margin:1em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:.2em .5em;"
             "text-align:left;vertical-align:top}pre{background:#f4f4f4;padding:.5em;overflow-x:auto}"
             "img{max-width:100%;border:1px solid #ddd;margin:.5em 0}.bad{color:#b00}</style></head><body>",
             f"<h1>{e(title)}</h1>",
             "<h2>The paper's numbers, the model's and ours</h2>",
             table(("quantity", "the paper", "the model", "this bench"), rows),
             f"<p>Calibration used by each experiment: {e(', '.join(f'{k}: {v}' for k, v in calib.items()) or '-')}</p>",
             "<h2>Figures</h2>"]
    parts += [f"<h3>{e(name)}</h3><img src='{e(path)}' alt='{e(name)}'>" for name, path in figs]
    parts.append("<h2>What each experiment said (what differs and why)</h2>")
    for s in steps:
        if s.output and s.kind not in ("start", "stop"):
            parts.append(f"<h3{'' if s.ok else ' class=bad'}>{e(s.label)}</h3><pre>{e(s.output.rstrip())}</pre>")
    parts += ["<h2>Steps</h2>", table(("step", "result", "time"), steprows),
              "<h2>Environment</h2>", table(("", ""), envrows), "</body></html>"]
    (out / "index.html").write_text("\n".join(parts) + "\n")
    (out / "environment.json").write_text(json.dumps(env, indent=1, default=str) + "\n")


# ------------------------------------------------------------------------------------ command line
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/reproduce.sh", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced scans and a one-cycle calibration (CI)")
    ap.add_argument("--conf", action="append", default=[], metavar="KEY=FILE",
                    help=f"use FILE for KEY ({', '.join(k for k, _, _ in PLAN)}); default "
                         + ", ".join(f"{k}={p}" for k, p, _ in PLAN))
    ap.add_argument("--out", default=None, help="report folder (default {run_dir of the plwfs conf}/report)")
    a = ap.parse_args(argv)
    confs = {}
    keys = {k for k, _, _ in PLAN}
    for item in a.conf:
        key, eq, path = item.partition("=")
        if not eq or key not in keys:
            ap.error(f"--conf {item!r}: want KEY=FILE with KEY one of {', '.join(sorted(keys))}")
        if not Path(path).is_file():
            ap.error(f"--conf {item!r}: no file {path}")
        confs[key] = path
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a SIGTERM stops the loop it started, as Ctrl-C
    try:
        for key, default, _ in PLAN:  # every conf loads before anything starts
            config.load(confs.get(key, default))
        out = Path(a.out) if a.out else Path(config.load(confs.get("plwfs", PLAN[0][1])).loop.run_dir) / "report"
        return run(confs, a.quick, out, echo=lambda s: print(s, flush=True))
    except RTCError as exc:
        print(f"reproduce: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        for key, default, _ in PLAN:
            runctl.stop(config.load(confs.get(key, default)), quiet=True)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
