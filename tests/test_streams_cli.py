"""The ``python -m streams`` CLI: list, show, watch, rm, rm --stale, and its one-line errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import streams
from streams.__main__ import main

REPO = Path(__file__).resolve().parents[1]


def test_list_shows_a_stream_with_its_shape_writer_and_readers(shm, capsys):
    name = shm.name()
    with streams.create(name, (5, 7), np.uint16) as w, streams.Reader(w):
        w.write(np.ones((5, 7), np.uint16))
        assert main(["list", "--no-rate"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith(name))
    fields = line.split()
    assert fields[1:4] == ["5x7", "uint16", "1"]
    assert f"{os.getpid()} (alive)" in line and fields[-1] == "1"


def test_show_prints_the_header_and_a_summary_of_the_data(shm, capsys):
    name = shm.name()
    with streams.create(name, (4,), np.float32) as w:
        w.write([1, 2, 3, np.nan], source_cnt=99)
        assert main(["show", name]) == 0
    out = capsys.readouterr().out
    assert "frames_written  1" in out and "cnt 99" in out
    assert "min 1  max 3  mean 2" in out and "non-finite 1" in out


@pytest.mark.multiproc
def test_watch_reports_the_rate_of_a_live_writer(shm):
    name = shm.name()
    p = shm.spawn("forever_writer", name=name, period_s=0.002)
    shm.expect_line(p, "ready")
    run = subprocess.run([sys.executable, "-m", "streams", "watch", name, "-n", "2.5"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    lines = [x for x in run.stdout.splitlines() if " Hz " in x]
    assert lines and all(float(x.split()[0]) > 0 for x in lines)


def test_rm_removes_the_segment_and_its_readers_semaphores(shm, capsys):
    name = shm.name()
    w = streams.create(name, (2,), np.float32)
    rd = streams.Reader(w)
    sem_file = f"/dev/shm/sem.{rd.sem_name[1:]}"
    assert main(["rm", name]) == 0
    assert not os.path.exists(f"/dev/shm/{name}.stream") and not os.path.exists(sem_file)
    rd.close()
    w.close()


@pytest.mark.multiproc
def test_rm_stale_removes_only_streams_whose_writer_is_dead(shm, capsys):
    dead, live = shm.name("dead"), shm.name("live")
    shm.result(shm.spawn("writer", name=dead, frames=1, create=True, size=8))
    with streams.create(live, (2,), np.float32):
        assert main(["rm", "--stale", "--prefix", shm.prefix]) == 0
        assert os.path.exists(f"/dev/shm/{live}.stream")
    assert not os.path.exists(f"/dev/shm/{dead}.stream")
    assert f"removed {dead}" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["show", "nosuchstream_cli"], ["rm", "nosuchstream_cli"],
                                  ["watch", "bad/name"]])
def test_errors_are_one_line_without_a_traceback(argv, capsys):
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
