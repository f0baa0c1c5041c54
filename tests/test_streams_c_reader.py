"""A reader written in C from docs/streams.md alone reads streams this package wrote."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import streams

SOURCE = Path(__file__).resolve().parents[1] / "bench" / "c_reader.c"


@pytest.fixture(scope="module")
def c_reader(tmp_path_factory) -> str:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    exe = tmp_path_factory.mktemp("c_reader") / "c_reader"
    subprocess.run([cc, "-O2", "-o", str(exe), str(SOURCE), "-pthread"], check=True)
    return str(exe)


@pytest.mark.parametrize("dtype", ["float32", "float64", "uint16", "int32", "uint8"])
def test_the_c_reader_reads_header_and_frame(shm, c_reader, dtype):
    name = shm.name()
    rng = np.random.default_rng(7)
    x = (rng.uniform(0, 200, size=(3, 4))).astype(dtype)
    with streams.create(name, (3, 4), dtype) as w:
        w.write(x * 0)
        w.write(x, source_cnt=12345, source_time_ns=987654321)
        out = json.loads(subprocess.run([c_reader, name], check=True, capture_output=True,
                                        text=True, timeout=30).stdout)
        assert out["name"] == name and out["dtype"] == np.dtype(dtype).str
        assert out["shape"] == [3, 4] and out["frames_written"] == 2
        assert (out["source_cnt"], out["source_time_ns"]) == (12345, 987654321)
        assert out["write_time_ns"] == w.write_time_ns
        assert out["writer_pid"] == w.writer_pid and out["writer_alive"] is True
        assert np.array_equal(np.array(out["data"], dtype=dtype), x.ravel())


@pytest.mark.multiproc
def test_the_c_reader_registers_a_semaphore_and_wakes_on_the_next_frame(shm, c_reader):
    name = shm.name()
    with streams.create(name, (19,), np.float32) as w:
        w.write(np.zeros(19))
        p = subprocess.Popen([c_reader, name, "--wait", "20"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        shm.procs.append(p)
        reg = json.loads(p.stdout.readline())
        assert [s.sem_name for s in w.readers()] == [reg["sem"]]
        x = np.arange(19, dtype=np.float32) / 4
        w.write(x, source_cnt=77)
        out = json.loads(p.communicate(timeout=30)[0])
        assert p.returncode == 0
        assert out["frames_written"] == 2 and out["source_cnt"] == 77
        assert np.array_equal(np.array(out["data"], np.float32), x)
        assert w.readers() == []  # it unregistered
