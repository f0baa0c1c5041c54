"""The history ring of a stream: every frame since the last one seen, with its stamp, or an exact loss count."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import streams
from streams import layout as L

REPO = Path(__file__).resolve().parents[1]


def frame(k: int, shape=(6,), dtype=np.float32) -> np.ndarray:
    """Frame k: every element k (a frame mixed from two writes would hold two values)."""
    return np.full(shape, k, dtype)


def fetch(s: streams.Stream, after: int, k: int = 64):
    out = np.zeros((k, *s.shape), s.dtype)
    st = np.zeros((k, 4), np.int64)
    got = s.read_history(after, out, st)
    return got, out[:got.count], st[:got.count]


def test_a_ring_keeps_the_last_frames_with_their_stamps_across_wrap_around(shm):
    with streams.create(shm.name(), (6,), np.float32, history=5) as w:
        for k in range(1, 14):
            w.write(frame(k), source_cnt=1000 + k, source_time_ns=50 + k)
        got, data, st = fetch(w, 0)
        assert (got.first, got.count, got.lost, got.last) == (9, 5, 8, 13)
        assert data[:, 0].tolist() == [9, 10, 11, 12, 13]
        assert np.array_equal(data, np.repeat(data[:, :1], 6, axis=1))
        assert st[:, 0].tolist() == list(range(9, 14))
        assert st[:, 2].tolist() == [1000 + k for k in range(9, 14)]
        assert st[:, 3].tolist() == [50 + k for k in range(9, 14)]
        assert st[-1, 1] == w.write_time_ns and np.all(np.diff(st[:, 1]) > 0)


def test_a_reader_that_keeps_up_gets_every_frame_once_and_nothing_twice(shm):
    with streams.create(shm.name(), (3,), np.int32, history=4) as w:
        r = streams.open(w.name)
        seen, after = [], 0
        for k in range(1, 40):
            w.write(frame(k, (3,), np.int32))
            if k % 3 == 0:  # read every third frame: three new ones each time, fewer than the depth
                got, data, _ = fetch(r, after)
                assert got.lost == 0
                seen += data[:, 0].tolist()
                after = got.last
        assert seen == list(range(1, 40))
        got = r.read_history(after, np.zeros((4, 3), np.int32))
        assert (got.count, got.lost, got.first) == (0, 0, after + 1)
        r.close()


def test_a_reader_more_than_the_depth_behind_is_told_exactly_how_many_it_lost(shm):
    with streams.create(shm.name(), (6,), np.float32, history=5) as w:
        for k in range(1, 21):
            w.write(frame(k))
        got, data, _ = fetch(w, 3)
        assert (got.first, got.count, got.lost) == (16, 5, 12)  # 4..15 are gone
        got, data, _ = fetch(w, 3, k=2)  # a small buffer takes the oldest kept first
        assert (got.first, got.count, got.lost) == (16, 2, 12) and data[:, 0].tolist() == [16, 17]
        got, data, _ = fetch(w, got.last)
        assert (got.first, got.count, got.lost) == (18, 3, 0)


def test_a_stream_without_history_is_a_ring_of_one(shm):
    with streams.create(shm.name(), (6,), np.float32) as w:
        assert w.history == 0 and os.path.getsize(w.path) == L.HEADER_BYTES + 24
        for k in range(1, 8):
            w.write(frame(k))
        got, data, st = fetch(w, 2)
        assert (got.first, got.count, got.lost) == (7, 1, 4) and data[0, 0] == 7 and st[0, 0] == 7


def test_writing_in_place_fills_the_ring_and_a_failed_write_keeps_it_intact(shm):
    with streams.create(shm.name(), (6,), np.float32, history=3) as w:
        for k in (1, 2):
            with w.writing(source_cnt=10 + k) as buf:
                buf[:] = k
        with pytest.raises(RuntimeError):
            with w.writing() as buf:
                buf[:] = 99
                raise RuntimeError("abandoned")
        got, data, st = fetch(w, 0)
        assert (got.count, got.lost) == (2, 0) and data[:, 0].tolist() == [1, 2] and st[:, 2].tolist() == [11, 12]


def test_wait_counts_frames_read_from_the_history_as_consumed(shm):
    with streams.create(shm.name(), (6,), np.float32, history=8) as w:
        r = streams.open(w.name)
        with streams.Reader(r) as rd:
            w.write(frame(1))
            assert rd.wait(1.0).missed == 0
            for k in range(2, 6):
                w.write(frame(k))
            got, _, _ = fetch(r, 1)
            assert got.count == 4
            assert rd.wait(0.05).status is streams.TIMEOUT  # nothing new: all four were consumed
            w.write(frame(6))
            res = rd.wait(1.0)
            assert res.status is streams.OK and res.missed == 0
        r.close()


@pytest.mark.parametrize("bad", [-1, 1.5, True, "10", L.MAX_HISTORY + 1])
def test_a_bad_history_depth_is_refused_naming_the_value(shm, bad):
    with pytest.raises(streams.StreamError, match="history="):
        streams.create(shm.name(), (6,), np.float32, history=bad)
    assert not os.path.exists(L.stream_path(shm.name()))


def test_a_ring_too_large_for_memory_is_refused_with_its_size(shm):
    with pytest.raises(streams.StreamError, match="MiB"):
        streams.create(shm.name(), (512, 512), np.float32, history=2000)


def test_read_history_refuses_a_counter_from_another_segment_and_a_wrong_buffer(shm):
    with streams.create(shm.name(), (6,), np.float32, history=4) as w:
        w.write(frame(1))
        with pytest.raises(streams.StreamError, match="after=5"):
            w.read_history(5, np.zeros((4, 6), np.float32))
        with pytest.raises(streams.StreamError, match="shape"):
            w.read_history(0, np.zeros((4, 5), np.float32))


def test_the_compiled_writer_fills_the_same_ring_as_the_python_writer(shm):
    from rtc.fast.prims import write_frame

    py = streams.create(shm.name("py"), (7,), np.float32, history=6)
    nb = streams.create(shm.name("nb"), (7,), np.float32, history=6)
    sems, ts = np.zeros(L.SLOT_COUNT, np.int64), np.zeros(2, np.int64)
    hdr, pay = nb.header_words(), nb.payload_flat()
    rng = np.random.default_rng(5)
    xs = rng.normal(size=(10, 7)).astype(np.float32)
    try:
        for k, x in enumerate(xs, 1):
            py.write(x, source_cnt=300 + k, source_time_ns=9000 + k)
            assert write_frame(hdr, pay, x, 300 + k, 9000 + k, sems, 0, ts) == k
        a, da, sa = fetch(py, 0)
        b, db, sb = fetch(nb, 0)
        assert a == b == (5, 6, 4)
        assert np.array_equal(da, db) and np.array_equal(db, xs[4:])
        assert np.array_equal(sa[:, [0, 2, 3]], sb[:, [0, 2, 3]])
        # one stream written in turn by both writers keeps one gap-free history
        write_frame(hdr, pay, xs[0], -1, -1, sems, 0, ts)
        nb.write(xs[1])
        got, data, st = fetch(nb, 10)
        assert (got.first, got.count, got.lost) == (11, 2, 0) and np.array_equal(data, xs[:2])
        assert st[:, 2].tolist() == [11, 12]  # no stamp given: each frame is its own origin
    finally:
        del hdr, pay
        py.close()
        nb.close()


WRITER = """
import json, sys, time
import numpy as np
import streams
name, frames, depth, size, create = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1"
s = streams.create(name, (size,), np.float64, history=depth) if create else streams.open(name)
print(json.dumps({"event": "ready"}), flush=True)
sys.stdin.readline()
buf = np.empty(s.shape)
start = s.cnt
for k in range(start + 1, start + frames + 1):
    buf[:] = k
    s.write(buf, source_cnt=k + 7)
print(json.dumps({"event": "done", "cnt": s.cnt}), flush=True)
sys.stdin.readline()
"""


def _writer(shm, name: str, frames: int, depth: int, size: int, create: bool) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", WRITER, name, str(frames), str(depth), str(size),
                          "1" if create else "0"], cwd=REPO, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    shm.procs.append(p)
    assert json.loads(p.stdout.readline())["event"] == "ready"
    return p


@pytest.mark.multiproc
@pytest.mark.timeout(120)
def test_a_reader_racing_a_faster_writer_never_gets_a_torn_frame_and_accounts_for_all(shm):
    """A small ring of large frames, written flat out: every copy may be overtaken."""
    name = shm.name()
    total = 4000
    p = _writer(shm, name, total, 16, 4096, True)
    r = streams.open(name)
    out = np.zeros((16, 4096))
    st = np.zeros((16, 4), np.int64)
    after, got_frames, lost, calls = 0, 0, 0, 0
    p.stdin.write("go\n")
    p.stdin.flush()
    while after < total:
        got = r.read_history(after, out, st)
        calls += 1
        rows = out[:got.count]
        assert np.array_equal(rows, np.repeat(rows[:, :1], 4096, axis=1)), "a torn or mixed frame"
        assert rows[:, 0].tolist() == list(range(got.first, got.first + got.count))
        assert st[:got.count, 0].tolist() == rows[:, 0].tolist()
        assert st[:got.count, 2].tolist() == (rows[:, 0] + 7).tolist()
        got_frames += got.count
        lost += got.lost
        after = max(after, got.last)
    assert got_frames + lost == total and got_frames > 0
    assert json.loads(p.stdout.readline())["cnt"] == total
    p.stdin.write("end\n")
    p.stdin.close()
    p.wait(30)
    r.close()


@pytest.mark.multiproc
@pytest.mark.timeout(120)
def test_the_history_outlives_its_writer_and_a_new_writer_continues_it(shm):
    name = shm.name()
    p = _writer(shm, name, 10, 16, 6, True)
    r = streams.open(name)
    with streams.Reader(r) as rd:
        p.stdin.write("go\n")
        p.stdin.flush()
        assert json.loads(p.stdout.readline())["cnt"] == 10
        os.kill(p.pid, signal.SIGKILL)
        p.wait(30)
        while (res := rd.wait(1.0)).status is streams.OK:
            pass
        assert res.status is streams.WRITER_DEAD
        got, data, st = fetch(r, 0)
        assert (got.first, got.count, got.lost) == (1, 10, 0) and data[:, 0].tolist() == list(range(1, 11))
        q = _writer(shm, name, 5, 0, 0, False)  # opens the stream: its frames go on from 11
        q.stdin.write("go\n")
        q.stdin.flush()
        assert json.loads(q.stdout.readline())["cnt"] == 15
        got, data, st = fetch(r, 10)
        assert (got.first, got.count, got.lost) == (11, 5, 0) and data[:, 0].tolist() == list(range(11, 16))
        assert st[:, 2].tolist() == list(range(18, 23))
        q.stdin.write("end\n")
        q.stdin.close()
        q.wait(30)
    r.close()


def test_a_recreated_stream_has_a_new_history_and_an_old_counter_is_refused(shm):
    name = shm.name()
    w = streams.create(name, (6,), np.float32, history=8)
    r = streams.open(name)
    rd = streams.Reader(r)
    try:
        for k in range(1, 7):
            w.write(frame(k))
        got, _, _ = fetch(r, 0)
        after = got.last
        w2 = streams.create(name, (6,), np.float32, history=3)  # replaces it
        w2.write(frame(101))
        assert rd.wait(1.0).status is streams.RECREATED
        rd.reattach()
        assert r.history == 3
        with pytest.raises(streams.StreamError, match="start again from 0"):
            r.read_history(after, np.zeros((8, 6), np.float32))
        got, data, _ = fetch(r, 0)
        assert (got.first, got.count, got.lost) == (1, 1, 0) and data[0, 0] == 101
        w2.close()
    finally:
        rd.close()
        r.close()
        w.close()


def test_show_prints_the_history_depth(shm):
    with streams.create(shm.name(), (6,), np.float32, history=7) as w:
        for k in range(1, 4):
            w.write(frame(k))
        out = subprocess.run([sys.executable, "-m", "streams", "show", w.name], cwd=REPO, check=True,
                             capture_output=True, text=True, timeout=60).stdout
        assert "history         7 frames (3 kept: cnt 1..3)" in out
        info = [i for i in streams.list_streams() if i.name == w.name][0]
        assert info.history == 7


def test_an_entry_being_rewritten_is_never_returned(shm):
    """The writer zeroes an entry's cnt before rewriting it: as the oldest it is lost, in the middle it ends the run."""
    with streams.create(shm.name(), (6,), np.float32, history=6) as w:
        for k in range(1, 7):
            w.write(frame(k))
        cnt_words = w._m.ring_stamps[:, 0]
        cnt_words[0] = 0  # frame 1's entry, as if frame 7 were being written into it
        got, data, _ = fetch(w, 0)
        assert (got.first, got.count, got.lost) == (2, 5, 1) and data[:, 0].tolist() == [2, 3, 4, 5, 6]
        cnt_words[3] = 0  # frame 4's entry: the run stops before it; the next call learns it is lost
        got, data, _ = fetch(w, 1)
        assert (got.first, got.count, got.lost) == (2, 2, 0)
        got, data, _ = fetch(w, got.last)
        assert (got.first, got.count, got.lost) == (5, 2, 1) and data[:, 0].tolist() == [5, 6]


def test_a_writer_that_does_not_fill_the_ring_is_named_not_taken_for_losses(shm):
    with streams.create(shm.name(), (6,), np.float32, history=6) as w:
        w.write(frame(1))
        w._h[L.WORD_FRAMES_WRITTEN] += 1  # a frame committed without its ring entry (an old writer)
        with pytest.raises(streams.StreamError, match="does not fill the history ring"):
            w.read_history(0, np.zeros((6, 6), np.float32))
