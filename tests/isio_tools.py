"""Fixtures of the ImageStreamIO tests: the real libImageStreamIO built from ../shared/peers, the
project's C peer (bench/isio_peer.c) linked against it, and a private $MILK_SHM_DIR per test.

Import the fixtures into a test module: ``from isio_tools import isio_lib, milk, peer`` (and
``isio_python``: the library's own Python module, ImageStreamIOWrap).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from looptools import json_event, json_result

from bench.isio_build import REPO, IsioLib, IsioUnavailable, build, build_python  # noqa: F401 (REPO: the tests take it from here)

_dirs = itertools.count()


@pytest.fixture(scope="session")
def isio_lib(tmp_path_factory) -> IsioLib:
    """libImageStreamIO and bench/isio_peer.c built once per session; skips naming what is missing."""
    try:
        return build(tmp_path_factory.mktemp("isio_lib"))
    except IsioUnavailable as exc:
        pytest.skip(f"the tests against the real libImageStreamIO need it built: {exc}")


@pytest.fixture(scope="session")
def isio_python() -> Path:
    """The folder holding the library's own Python module, ImageStreamIOWrap (built once per machine,
    `bench.isio_build.build_python`); skips, saying why, where it cannot be built."""
    try:
        return build_python()
    except IsioUnavailable as exc:
        pytest.skip(f"the tests that write with ImageStreamIOWrap (pyMilk's path) need it built: {exc}")


@dataclass
class Milk:
    """A private $MILK_SHM_DIR (on tmpfs) and the peer processes of one test."""

    dir: Path
    lib: IsioLib | None = None
    procs: list = field(default_factory=list)

    def peer(self, *args, **kw) -> subprocess.Popen:
        """Start ``isio_peer ARGS`` (stdout a pipe of text lines)."""
        p = subprocess.Popen([self.lib.peer, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, **kw)
        self.procs.append(p)
        return p

    def run(self, *args, timeout: float = 60) -> dict:
        """Run ``isio_peer ARGS`` to its end; its last JSON line."""
        p = subprocess.run([self.lib.peer, *map(str, args)], capture_output=True, text=True, timeout=timeout)
        assert p.returncode == 0, f"isio_peer {args} failed (rc {p.returncode}): {p.stderr}"
        return json.loads(p.stdout.strip().splitlines()[-1])

    @staticmethod
    def line(p: subprocess.Popen, event: str, timeout: float = 60) -> dict:
        """Read the peer's stdout until the JSON line whose "event" is ``event``."""
        return json_event(p, event, timeout, "isio_peer")

    @staticmethod
    def result(p: subprocess.Popen, timeout: float = 60) -> dict:
        return json_result(p, timeout, "isio_peer")

    def files(self) -> list[str]:
        return sorted(os.listdir(self.dir))

    def cleanup(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
            try:
                p.communicate(timeout=10)
            except (subprocess.TimeoutExpired, ValueError):
                pass
        shutil.rmtree(self.dir, ignore_errors=True)


def new_milk_dir() -> Path:
    d = Path("/dev/shm") / f"plwfs-isio-{os.getpid()}-{next(_dirs)}"
    d.mkdir()
    return d


@pytest.fixture
def milk(monkeypatch) -> Milk:
    """$MILK_SHM_DIR set to a fresh folder (inherited by every process the test starts); removed,
    with every stream in it and every peer process killed, at the end."""
    m = Milk(new_milk_dir())
    monkeypatch.setenv("MILK_SHM_DIR", str(m.dir))
    yield m
    m.cleanup()


@pytest.fixture
def peer(milk, isio_lib) -> Milk:
    """``milk`` with the real library's peers available (``peer.peer(...)``, ``peer.run(...)``)."""
    milk.lib = isio_lib
    return milk
