"""Single-process tests of the streams API: errors, frames, stamps, accounting, the seqlock."""

from __future__ import annotations

import os
import struct
import threading

import numba
import numpy as np
import pytest

import streams
from streams import layout as L

EXPORTED = sorted([
    "create", "open", "open_or_create", "remove", "remove_stale", "list_streams", "access",
    "Stream", "Reader", "Frame", "Stamp", "History", "WaitResult", "Status", "StreamInfo", "ReaderInfo",
    "OK", "TIMEOUT", "WRITER_DEAD", "RECREATED",
    "StreamError", "StreamNotFoundError", "StreamExistsError", "StreamMismatchError",
    "StreamFormatError", "StreamClosedError", "StreamWriterError", "StreamPermissionError",
])


def test_the_exported_names_do_not_drift():
    assert sorted(streams.__all__) == EXPORTED
    for name in EXPORTED:
        assert hasattr(streams, name), name


def test_opening_a_missing_stream_names_it_and_says_how_to_create_it(shm):
    name = shm.name("missing")
    with pytest.raises(streams.StreamNotFoundError) as exc:
        streams.open(name)
    assert name in str(exc.value) and "streams.create" in str(exc.value)


@pytest.mark.parametrize("shape,dtype", [((20,), "float32"), ((19,), "float64"), ((19, 1), "float32")])
def test_opening_with_the_wrong_shape_or_dtype_names_both(shm, shape, dtype):
    name = shm.name()
    with streams.create(name, (19,), np.float32):
        with pytest.raises(streams.StreamMismatchError) as exc:
            streams.open(name, shape, dtype)
    msg = str(exc.value)
    assert name in msg and "(19,)" in msg and "float32" in msg
    assert str(shape) in msg and dtype in msg


def test_create_without_replace_refuses_an_existing_stream(shm):
    name = shm.name()
    with streams.create(name, (3,), np.int32):
        with pytest.raises(streams.StreamExistsError, match=name):
            streams.create(name, (3,), np.int32, replace=False)


@pytest.mark.parametrize("bad", ["", "a/b", ".hidden", "x" * 64, "sp ace"])
def test_an_invalid_name_is_refused_with_the_rule(bad):
    with pytest.raises(streams.StreamError, match="invalid stream name"):
        streams.create(bad, (3,), np.float32)


@pytest.mark.parametrize("shape,dtype", [((0,), "f4"), ((2,) * 9, "f4"), ((3,), object),
                                         ((3,), ">f4"), ((3,), [("a", "f4")])])
def test_an_invalid_shape_or_dtype_is_refused(shm, shape, dtype):
    with pytest.raises(streams.StreamError, match="invalid stream"):
        streams.create(shm.name(), shape, dtype)


def test_an_unknown_format_version_is_rejected_not_guessed(shm):
    name = shm.name()
    streams.create(name, (4,), np.float32).close()
    with open(L.stream_path(name), "r+b") as f:
        f.seek(L.OFF_VERSION)
        f.write(struct.pack("<I", L.VERSION + 1))
    with pytest.raises(streams.StreamFormatError, match=f"version {L.VERSION + 1}"):
        streams.open(name)


@pytest.mark.parametrize("dtype", ["float32", "uint16", "complex64", "int64", "bool"])
def test_a_written_frame_is_read_back_with_its_stamp(shm, dtype):
    name = shm.name()
    rng = np.random.default_rng(1)
    x = (rng.normal(size=(5, 7)) * 100).astype(dtype)
    with streams.create(name, (5, 7), dtype) as w, streams.open(name, (5, 7), dtype) as r:
        assert w.write(x, source_cnt=41, source_time_ns=123) == 1
        f = r.read()
        assert f.data.dtype == np.dtype(dtype) and np.array_equal(f.data, x)
        assert (f.cnt, f.source_cnt, f.source_time_ns) == (1, 41, 123)
        assert f.write_time_ns == r.write_time_ns > 0
        assert r.writer_pid == os.getpid() and r.writer_alive()


def test_a_frame_without_a_source_stamp_is_its_own_origin(shm):
    name = shm.name()
    with streams.create(name, (2,), np.float32) as w:
        w.write([1, 2])
        n = w.write([3, 4])
        out = np.empty(2, np.float32)
        stamp = w.read_into(out)
    assert stamp.cnt == stamp.source_cnt == n == 2
    assert stamp.source_time_ns == stamp.write_time_ns
    assert out.tolist() == [3, 4]


def test_writing_in_place_commits_at_exit_and_not_on_error(shm):
    name = shm.name()
    with streams.create(name, (3,), np.float64) as w:
        with w.writing(source_cnt=7) as buf:
            buf[:] = [1, 2, 3]
        assert (w.cnt, w.source_cnt) == (1, 7)
        with pytest.raises(RuntimeError):
            with w.writing() as buf:
                buf[0] = 9
                raise RuntimeError("abandon this frame")
        assert w.cnt == 1 and w._h[L.WORD_SEQ] % 2 == 0


@numba.njit(nogil=True, cache=True)
def _scale_into(src, dst, k):
    for i in range(src.size):
        dst[i] = k * src[i]


def test_the_data_view_is_a_plain_array_a_nogil_numba_kernel_takes(shm):
    name = shm.name()
    with streams.create(name, (19,), np.float32) as w, streams.open(name) as r:
        assert type(w.data) is np.ndarray and w.data.flags.c_contiguous
        src = np.arange(19, dtype=np.float32)
        with w.writing() as buf:
            _scale_into(src, buf, np.float32(2.0))
        assert np.array_equal(r.read().data, 2 * src)
        _scale_into(r.data, w.data, np.float32(0.5))  # a reader's view goes in as well
        assert np.array_equal(w.data, src)


def test_a_slow_reader_is_told_exactly_how_many_frames_it_missed(shm):
    name = shm.name()
    with streams.create(name, (4,), np.int32) as w, streams.open(name) as r, streams.Reader(r) as rd:
        w.write([0] * 4)
        assert rd.wait(1.0).missed == 0
        r.read()
        for k in range(1, 8):
            w.write([k] * 4)  # frames 2..8 written, only the last will be read
        res = rd.wait(1.0)
        assert (res.status, res.missed) == (streams.OK, 6)
        assert r.read().cnt == 8
        assert rd.wait(0.01).status is streams.TIMEOUT  # the 6 stale posts are not new frames


def test_a_frame_overtaken_between_wait_and_read_counts_as_missed(shm):
    name = shm.name()
    with streams.create(name, (1,), np.int32) as w, streams.open(name) as r, streams.Reader(r) as rd:
        w.write([1])
        assert rd.wait(1.0).missed == 0      # announces frame 1...
        w.write([2])                          # ...which is overwritten before the read
        assert r.read().cnt == 2
        w.write([3])
        assert rd.wait(1.0).missed == 1      # frame 1 was never read


def test_one_semaphore_waits_on_several_streams_for_the_first_written(shm):
    names = [shm.name(f"ch{i}") for i in range(3)]
    writers = [streams.create(n, (2,), np.float32) for n in names]
    readers = [streams.open(n) for n in names]
    with streams.Reader(readers) as rd:
        for r in readers:
            assert [s.sem_name for s in r.readers()] == [rd.sem_name]
        writers[1].write([1, 1])
        res = rd.wait(1.0)
        assert res.status is streams.OK and res.stream == [readers[1]]
        writers[0].write([2, 2])
        writers[2].write([3, 3])
        res = rd.wait(1.0)
        assert sorted(s.name for s in res.stream) == [names[0], names[2]]
        assert rd.wait(0.01).status is streams.TIMEOUT
    for s in writers + readers:
        s.close()


def test_closing_a_reader_frees_its_slot_and_unlinks_its_semaphore(shm):
    name = shm.name()
    with streams.create(name, (2,), np.float32) as w:
        rd = streams.Reader(w)
        sem_file = f"/dev/shm/sem.{rd.sem_name[1:]}"
        assert os.path.exists(sem_file) and len(w.readers()) == 1
        rd.close()
        assert not os.path.exists(sem_file) and w.readers() == []
        w.write([1, 2])  # the writer notices the slot change and posts nobody


def test_recreating_with_another_shape_is_seen_and_checked_on_reattach(shm):
    name = shm.name()
    w = streams.create(name, (19,), np.float32)
    free, strict = streams.open(name), streams.open(name, (19,), np.float32)
    rd_free, rd_strict = streams.Reader(free), streams.Reader(strict)
    w2 = streams.create(name, (5, 5), np.float32)
    assert rd_free.wait(1.0).status is streams.RECREATED
    assert rd_strict.wait(1.0).status is streams.RECREATED
    rd_free.reattach()
    assert free.shape == (5, 5)
    with pytest.raises(streams.StreamMismatchError, match=r"\(5, 5\).*\(19,\)"):
        rd_strict.reattach()
    w2.write(np.ones((5, 5)))
    assert rd_free.wait(1.0).status is streams.OK and free.read().data.shape == (5, 5)
    for x in (rd_free, rd_strict, free, strict, w, w2):
        x.close()


def test_a_removed_stream_wakes_its_reader_and_reattach_says_it_is_gone(shm):
    name = shm.name()
    with streams.create(name, (2,), np.float32) as w, streams.open(name) as r, streams.Reader(r) as rd:
        sem_file = f"/dev/shm/sem.{rd.sem_name[1:]}"
        streams.remove(name)
        assert not os.path.exists(L.stream_path(name)) and not os.path.exists(sem_file)
        assert rd.wait(1.0).status is streams.RECREATED
        with pytest.raises(streams.StreamNotFoundError, match=name):
            rd.reattach()
        del w


def test_a_read_never_returns_while_a_write_is_in_progress(shm):
    name = shm.name()
    with streams.create(name, (1000,), np.float64) as w, streams.open(name) as r:
        w.write(np.full(1000, 1.0))
        w._h[L.WORD_SEQ] += 1              # a writer is now mid-write...
        w.data[:500] = -1.0                 # ...and half the payload is new
        got = {}
        t = threading.Thread(target=lambda: got.setdefault("f", r.read()))
        t.start()
        t.join(0.3)
        assert t.is_alive() and not got     # the torn payload was not returned
        w.data[500:] = -1.0
        w._h[L.WORD_FRAMES_WRITTEN] += 1
        w._h[L.WORD_SEQ] += 1              # the write completes
        t.join(10.0)
        assert got["f"].cnt == 2 and np.all(got["f"].data == -1.0)
