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
        w.write(x, source_cnt=12345, source_time_ns=987654321, tag=42)
        out = json.loads(subprocess.run([c_reader, name], check=True, capture_output=True,
                                        text=True, timeout=30).stdout)
        assert out["name"] == name and out["dtype"] == np.dtype(dtype).str
        assert out["shape"] == [3, 4] and out["frames_written"] == 2
        assert (out["source_cnt"], out["source_time_ns"], out["tag"]) == (12345, 987654321, 42)
        assert out["write_time_ns"] == w.write_time_ns
        assert out["writer_pid"] == w.writer_pid and out["writer_alive"] is True
        assert out["writer_state"] == "alive" and out["stamp_backsteps"] == 0
        assert out["history"] == 0
        assert np.array_equal(np.array(out["data"], dtype=dtype), x.ravel())
    out = json.loads(subprocess.run([c_reader, name], check=True, capture_output=True,
                                    text=True, timeout=30).stdout)
    assert out["writer_state"] == "closed"  # the writer closed it: not a dead writer


@pytest.mark.parametrize("dtype", ["float32", "uint16"])
def test_the_c_reader_reads_the_history_ring_as_docs_describe_it(shm, c_reader, dtype):
    name = shm.name()
    rng = np.random.default_rng(11)
    frames = rng.uniform(0, 200, size=(9, 5)).astype(dtype)
    with streams.create(name, (5,), dtype, history=4) as w:
        for i, x in enumerate(frames):
            w.write(x, source_cnt=500 + i, source_time_ns=7000 + i, tag=i)
        out = json.loads(subprocess.run([c_reader, name, "--history", "6"], check=True, capture_output=True,
                                        text=True, timeout=30).stdout)
        assert out["history"] == 4 and out["frames_written"] == 9
        kept = np.zeros((4, 5), dtype)
        st = np.zeros((4, 5), np.int64)
        got = w.read_history(0, kept, st)
        assert (got.first, got.count, got.lost) == (6, 4, 5)
        assert [f["cnt"] for f in out["frames"]] == [6, 7, 8, 9]  # 6 asked, 4 kept
        for f, row, stamp in zip(out["frames"], kept, st):
            assert [f["cnt"], f["write_time_ns"], f["source_cnt"], f["source_time_ns"], f["tag"]] == stamp.tolist()
            assert np.array_equal(np.array(f["data"], dtype=dtype), row)
        assert np.array_equal(kept, frames[5:])


@pytest.mark.parametrize("version", [1, 2])
def test_the_c_reader_refuses_a_version_it_does_not_know(shm, c_reader, version):
    name = shm.name()
    with streams.create(name, (3,), np.float32) as w:
        w.write(np.ones(3))
        with open(f"/dev/shm/{name}.stream", "r+b") as f:
            f.seek(8)
            f.write(version.to_bytes(4, "little"))  # what an older segment says
        p = subprocess.run([c_reader, name], capture_output=True, text=True, timeout=30)
        assert p.returncode == 1 and "unknown format version" in p.stderr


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
