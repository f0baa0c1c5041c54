"""Starting and stopping a dashboard server as a child process (``scripts/run.sh --dashboard``, tests)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from rtc.errors import RTCError

__all__ = ["start", "stop", "READY"]

READY = " at http://"  # the line the server prints once it listens: "dashboard: loop NAME at URL (...)"


def start(conf: Any, *args: str, log: Path | None = None, timeout: float = 300.0,
          env: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """Run ``python -m rtc.dashboard --conf CONF ARGS``; return (process, URL) once it listens.

    Its output goes to `log` (default ``{run_dir}/logs/dashboard.out``). `env` adds to this
    process's environment, e.g. ``RTC_ZENOH_CREDENTIALS`` naming another login's file.

    Raises
    ------
    RTCError
        It exited, or did not listen within `timeout` s (it is stopped then); the message has its output.
    """
    from rtc.config import PROJECT_ROOT

    log = Path(log or Path(conf.loop.run_dir) / "logs" / "dashboard.out")
    log.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "rtc.dashboard", "--conf", str(conf.path), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                            cwd=str(PROJECT_ROOT), env={**os.environ, **(env or {})})
    lines: list[str] = []
    ready = threading.Event()

    def pump() -> None:
        with open(log, "a") as out:
            for line in proc.stdout:
                lines.append(line)
                out.write(line)
                out.flush()
                if READY in line:
                    ready.set()
        ready.set()  # it exited

    threading.Thread(target=pump, name="dashboard-log", daemon=True).start()
    if not ready.wait(timeout) or proc.poll() is not None:
        stop(proc)
        raise RTCError(f"the dashboard did not start within {timeout:.0f} s (log {log}): {''.join(lines)[-1500:]}")
    url = next(line for line in lines if READY in line).split(" at ", 1)[1].split()[0]
    return proc, url


def stop(proc: subprocess.Popen | None, grace: float = 15.0) -> None:
    """SIGTERM, then SIGKILL after `grace` s."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
