"""Where a real-time process's memory goes: ``python -m bench.memory [--conf FILE] [--proc wfsproc] [--json FILE]``.

A fresh child interpreter takes the steps a process takes before its loop runs, one at a
time, and reads its own ``/proc/self/smaps_rollup`` after each: the bare interpreter; each of
numpy, numba (with llvmlite), scipy and hcipy that the process imports (probed first); the
process module itself (everything else it imports); its compiled loop loaded from numba's cache
(``processes.NAME.warm``: the JIT's own memory); ``mlockall`` (what locking adds: the pages it
touches in). Prints, per step, the private dirty, PSS and locked MB and what the step added.
Nothing of the processes is changed. A library's row includes what it imports itself.

`smaps` is also what scripts/bench.sh reports beside each process's CPU.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from rtc import config

KEYS = {"Private_Dirty": "private_dirty_mb", "Pss": "pss_mb", "Locked": "locked_mb", "Rss": "rss_mb"}


def smaps(pid: int | str = "self") -> dict[str, float]:
    """Private_Dirty, Pss, Locked and Rss (MB) of a process, from /proc/PID/smaps_rollup."""
    out = {}
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            key, _, rest = line.partition(":")
            if key in KEYS:
                out[KEYS[key]] = int(rest.split()[0]) / 1024.0
    return out


LIBRARIES = (("numpy", "numpy"), ("numba + llvmlite", "numba"), ("scipy", "scipy"), ("hcipy", "hcipy"))


def imported_libraries(proc: str, timeout: float = 300.0) -> list[str]:
    """The modules of LIBRARIES that ``import processes.PROC`` loads (probed in a fresh interpreter)."""
    code = (f"import sys, json; import processes.{proc}; "
            f"print(json.dumps([m for m in {[m for _, m in LIBRARIES]!r} if m in sys.modules]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                       cwd=config.PROJECT_ROOT, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def steps(proc: str, conf_path: str, libraries=None) -> list[tuple[str, str]]:
    """(label, Python statement) of each step, in the order a process takes them; `libraries`: the
    modules of LIBRARIES the process imports (default: all), each imported as a step of its own."""
    libs = [(label, m) for label, m in LIBRARIES if libraries is None or m in libraries]
    return [
        ("interpreter", "pass"),
        *[(label, f"import {m}") for label, m in libs],
        (f"processes.{proc} (the rest of its imports)", f"import processes.{proc}"),
        ("its compiled loop (numba cache, JIT)",
         f"from rtc import config; processes.{proc}.warm(config.load({conf_path!r}))"),
        ("mlockall(MCL_CURRENT | MCL_FUTURE)",
         "import ctypes; ctypes.CDLL(None, use_errno=True).mlockall(3)"),
    ]


_CHILD = """
import json, sys
from bench.memory import smaps
for label, stmt in json.loads(sys.argv[1]):
    exec(stmt)
    print(json.dumps({"step": label, **smaps()}), flush=True)
"""


def breakdown(proc: str, conf_path: str, timeout: float = 600.0) -> list[dict]:
    """Each step's memory in a fresh interpreter (`steps`), with what the step added."""
    todo = steps(proc, conf_path, imported_libraries(proc))
    p = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(todo)], capture_output=True,
                       text=True, timeout=timeout, cwd=config.PROJECT_ROOT)
    rows = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
    if p.returncode != 0:
        raise RuntimeError(f"bench.memory: the child stopped after {len(rows)} steps (rc {p.returncode}): "
                           f"{p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ''}")
    prev = {k: 0.0 for k in KEYS.values()}
    for r in rows:
        r["added_private_dirty_mb"] = r["private_dirty_mb"] - prev["private_dirty_mb"]
        r["added_pss_mb"] = r["pss_mb"] - prev["pss_mb"]
        prev = r
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--proc", default="wfsproc", choices=("camsim", "wfsproc", "mvm", "ctrl", "dmcomb"))
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    conf_path = str(Path(a.conf).resolve())
    config.load(conf_path)  # a bad conf stops here, naming its key
    rows = breakdown(a.proc, conf_path)
    print(f"{a.proc}: step{'':40s} private dirty MB (+added)   PSS MB (+added)   locked MB")
    for r in rows:
        print(f"  {r['step']:44s} {r['private_dirty_mb']:8.1f} ({r['added_private_dirty_mb']:+7.1f})"
              f" {r['pss_mb']:9.1f} ({r['added_pss_mb']:+7.1f}) {r['locked_mb']:9.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"proc": a.proc, "conf": conf_path, "steps": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
