"""``python -m streams`` lists, shows and watches ImageStreamIO streams beside the project's."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from isio_tools import REPO, isio_lib, milk, peer  # noqa: F401 - fixtures

from streams import isio


def _cli(*args, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "streams", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_list_and_show_an_isio_stream_made_here(milk):
    s = isio.create("cli_dm", (50, 50), "float32")
    s.write(np.full((50, 50), 0.5, np.float32))
    rd = s.reader(semindex=3)
    out = _cli("list", "--no-rate")
    assert out.returncode == 0, out.stderr
    assert f"ImageStreamIO streams in {milk.dir}" in out.stdout
    row = next(line.split() for line in out.stdout.splitlines() if line.startswith("cli_dm "))
    assert row[:5] == ["cli_dm", "isio", "50x50", "float32", "1"]
    assert row[6:] == [str(s.creator_pid), "(alive)", "1"]
    shown = _cli("show", "cli_dm")
    assert shown.returncode == 0, shown.stderr
    text = shown.stdout
    assert "shape, dtype    (50, 50) float32" in text and "cnt0            1" in text
    assert f"sem  3  read by pid {s.read_pids[3]} (alive)" in text
    assert "min 0.5  max 0.5  mean 0.5" in text
    rd.close()
    s.close()


def test_an_unreadable_file_is_listed_as_such(milk):
    (milk.dir / "broken.im.shm").write_bytes(b"x" * 500)
    out = _cli("list", "--no-rate")
    assert out.returncode == 0
    assert any(line.startswith("broken ") and "unreadable" in line for line in out.stdout.splitlines())
    missing = _cli("show", "isio:nothere")
    assert missing.returncode == 1 and "nothere" in missing.stderr and str(milk.dir) in missing.stderr


@pytest.mark.multiproc
def test_list_rate_and_watch_of_a_library_camera(peer):
    cam = peer.peer("camera", "cli_cam", "u16", 40, 40, 60_000, 1000)
    peer.line(cam, "created")
    out = _cli("list")
    row = next(line.split() for line in out.stdout.splitlines() if line.startswith("cli_cam "))
    assert row[1:4] == ["isio", "40x40", "uint16"] and int(row[4]) > 0
    assert float(row[5]) > 0  # ~1000 Hz over a 0.25 s window: a loaded machine can stall the camera for most of it
    assert row[6] == str(cam.pid)
    w = _cli("watch", "isio:cli_cam", "-n", "4")
    assert w.returncode == 0, w.stderr
    lines = [line for line in w.stdout.splitlines() if " Hz " in line]
    assert lines and float(lines[-1].split()[0]) > 100
    assert "latency from write" in lines[-1]
