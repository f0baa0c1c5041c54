"""Helpers and fixtures shared by the gateway and CLI tests (no tests here).

Each test gets a unique loop name, free TCP ports on 127.0.0.1, a conf file written from
conf/plwfs.yaml with those, and real child processes (the stand-in loop process and
``processes.gateway``) that are killed, reaped and cleaned up (blocks, streams) at teardown.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from looptools import free_port, helper_stderr, next_line, wait_for  # noqa: F401  (the gateway tests import them from here)

import streams
from rtc.config import loads
from rtc.params import remove_blocks

ROOT = Path(__file__).resolve().parent.parent
STANDIN = ROOT / "tests" / "test_gateway_standin.py"
_count = itertools.count()


def write_conf(path: Path, loop: str, port: int, connect: list[str] | None = None,
               stream_specs: list[dict] | None = None, telemetry_hz: float = 10.0,
               zenoh_extra: dict | None = None) -> Path:
    """conf/plwfs.yaml with this loop name, listen port, connect list and streams; validated.

    `zenoh_extra` adds or replaces keys of the zenoh section (``access``, ``tls``, ``insecure``, ``listen``).
    """
    data = yaml.safe_load((ROOT / "conf" / "plwfs.yaml").read_text())
    data["loop"]["name"] = loop
    data["loop"]["run_dir"] = str(path.parent / "run")
    data["loop"]["calib_dir"] = str(path.parent / "run" / "calib")
    z = data["zenoh"]
    z["listen"] = f"tcp/127.0.0.1:{port}"
    z["connect"] = connect or []
    z["telemetry_hz"] = telemetry_hz
    z["streams"] = stream_specs if stream_specs is not None else []
    z.update(zenoh_extra or {})
    text = yaml.safe_dump(data, sort_keys=False)
    loads(text, str(path))  # fail here, clearly, if the test's conf is invalid
    path.write_text(text)
    return path


def zenoh_segments(pid: int) -> set[str]:
    """The zenoh shared-memory segments (``/dev/shm/NNNN.zenoh``) process `pid` has mapped or open."""
    found = set()
    try:
        with open(f"/proc/{pid}/maps") as f:
            found |= {line.split()[-1] for line in f if line.rstrip().endswith(".zenoh")}
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.endswith(".zenoh"):
                found.add(target)
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return found


class Children:
    """Child processes of a test: started with pipes, killed and reaped at teardown.

    At teardown it also fails the test if a child's zenoh shared-memory segment
    (``/dev/shm/NNNN.zenoh``) is left once the child is gone: every session here has zenoh's
    shared-memory transport off, so there must be none (the leftover ``scripts/stop.sh`` used
    to leave behind).
    """

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str) -> subprocess.Popen:
        env = dict(os.environ, PYTHONPATH=str(ROOT))  # scripts in tests/ import the project too
        p = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=env)
        self.procs.append(p)
        return p

    @staticmethod
    def wait_line(p: subprocess.Popen, prefix: str, timeout: float = 60.0) -> str:
        """The first stdout line of `p` starting with `prefix`; fail (with its stderr) otherwise."""
        deadline = time.monotonic() + timeout
        with contextlib.suppress(TimeoutError):
            while (line := next_line(p, deadline - time.monotonic())) is not None:
                if line.startswith(prefix):
                    return line
        err = helper_stderr(p) if p.poll() is not None else "(still running)"
        pytest.fail(f"{p.args!r} printed no {prefix!r} line: {err[-2000:]}")

    def stop(self, p: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(sig)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(5)

    def close(self) -> list[str]:
        """Stop every child; return the zenoh segments they left (removed here, so nothing stays)."""
        segments = set()
        for p in self.procs:
            segments |= zenoh_segments(p.pid)
            self.stop(p)
            p.stdout.close()
            p.stderr.close()
        left = sorted(s for s in segments if os.path.exists(s))
        for s in left:
            os.unlink(s)
        return left


class LoopEnv:
    """A unique loop on loopback: its name, gateway port, conf, children."""

    def __init__(self, tmp: Path):
        self.loop = f"gw{os.getpid() % 100000}x{next(_count)}"
        self.port = free_port()
        self.tmp = tmp
        self.children = Children()
        self.conf = write_conf(tmp / "conf.yaml", self.loop, self.port)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def reconf(self, **kw) -> Path:
        self.conf = write_conf(self.tmp / "conf.yaml", self.loop, self.port, **kw)
        return self.conf

    def start_standin(self, proc: str = "ctrl", rate_hz: float = 200.0, history: int = 0) -> subprocess.Popen:
        p = self.children.start(str(STANDIN), self.loop, proc, str(rate_hz), str(history))
        self.children.wait_line(p, "ready")
        return p

    def start_gateway(self) -> subprocess.Popen:
        p = self.children.start("-m", "processes.gateway", "--conf", str(self.conf))
        self.children.wait_line(p, "gateway: loop")
        return p

    def close(self) -> None:
        left = self.children.close()
        remove_blocks(self.loop)
        for info in streams.list_streams():
            name = getattr(info, "name", None)
            if name and name.startswith(self.loop + "_"):
                streams.remove(name)
        assert not left, f"zenoh shared memory left behind by the test's processes: {left}"


@pytest.fixture
def env(tmp_path):
    """A LoopEnv, cleaned up (children killed, blocks and streams removed) even on failure."""
    e = LoopEnv(tmp_path)
    yield e
    e.close()
