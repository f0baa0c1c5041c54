"""Streams between real processes: torn frames, exact missed counts, killed readers and writers."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

import streams

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(400)]  # generous: a loaded machine

FRAMES = 2000
SIZE = 2048  # uint64 words a frame: 16 KiB, long enough a copy that an unguarded read would tear


def _start_checkers(shm, name, n, **kw):
    procs = [shm.spawn("checker", name=name, last=FRAMES, **kw) for _ in range(n)]
    for p in procs:
        shm.expect_line(p, "ready")
    return procs


def test_three_readers_never_accept_a_torn_frame_and_account_for_every_frame(shm):
    name = shm.name()
    streams.create(name, (SIZE,), np.uint64).close()
    readers = _start_checkers(shm, name, 3)
    writer = shm.spawn("writer", name=name, frames=FRAMES, period_s=0.0003, size=SIZE)
    assert shm.result(writer)["cnt"] == FRAMES
    for p in readers:
        r = shm.result(p)
        assert "error" not in r and r["torn"] == 0, r
        assert r["good"] == r["reads"] == r["distinct"] > 0, r
        # every frame after registration was either read or reported missed, exactly once
        assert r["reads"] + r["missed"] == r["last"] - r["start"], r


def test_a_slow_readers_missed_count_is_exact(shm):
    name = shm.name()
    streams.create(name, (SIZE,), np.uint64).close()
    (slow,) = _start_checkers(shm, name, 1, delay_s=0.003)
    writer = shm.spawn("writer", name=name, frames=FRAMES, period_s=0.0003, size=SIZE)
    shm.result(writer)
    r = shm.result(slow)
    assert "error" not in r and r["torn"] == 0 and r["missed"] > 0, r  # it could not keep up, by construction
    assert r["reads"] + r["missed"] == r["last"] - r["start"] == FRAMES, r


def test_a_killed_reader_frees_its_slot_and_its_semaphore(shm):
    name = shm.name()
    with streams.create(name, (19,), np.float32) as w:
        p = shm.spawn("idle_reader", name=name)
        ready = shm.expect_line(p, "ready")
        sem_file = f"/dev/shm/sem.{ready['sem'][1:]}"
        assert [s.pid for s in w.readers()] == [ready["pid"]] and os.path.exists(sem_file)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        w.write(np.zeros(19))                  # posting a dead reader's semaphore is harmless
        with streams.open(name) as r, streams.Reader(r) as rd:   # registering reclaims
            assert [s.pid for s in w.readers()] == [os.getpid()]
            assert [s.sem_name for s in w.readers()] == [rd.sem_name]
        assert not os.path.exists(sem_file)


def test_a_killed_writer_ends_the_readers_wait_with_writer_dead(shm):
    name = shm.name()
    p = shm.spawn("forever_writer", name=name, period_s=0.001)
    shm.expect_line(p, "ready")
    with streams.open(name, (19,), np.float32) as r, streams.Reader(r) as rd:
        assert rd.wait(10.0).status is streams.OK
        os.kill(p.pid, signal.SIGKILL)   # not reaped yet: a zombie must count as dead too
        deadline = time.monotonic() + 30
        status = streams.OK
        while status is streams.OK and time.monotonic() < deadline:
            status = rd.wait(10.0).status  # frames posted before the kill are still OK
        assert status is streams.WRITER_DEAD
        assert not r.writer_alive()
    p.wait(10)


def test_recreating_a_stream_with_a_new_shape_is_seen_by_an_attached_reader(shm):
    name = shm.name()
    w = streams.create(name, (19,), np.float32)
    p = shm.spawn("reattacher", name=name)
    assert shm.expect_line(p, "ready")["shape"] == [19]
    w2 = streams.create(name, (2, 3), np.float64)
    w2.write(np.arange(6.0).reshape(2, 3))
    r = shm.result(p)
    assert r["statuses"][0] == "RECREATED" and r["statuses"][-1] == "OK"
    assert r["shape"] == [2, 3] and r["dtype"] == "float64"
    assert r["data"] == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    w.close()
    w2.close()


def test_a_writer_that_finished_leaves_a_stream_rm_stale_removes(shm):
    name = shm.name()
    p = shm.spawn("writer", name=name, frames=3, create=True, size=8)
    shm.result(p)
    info = {i.name: i for i in streams.list_streams()}[name]
    assert info.frames_written == 3 and not info.writer_alive
    removed = streams.remove_stale(prefix=shm.prefix)
    # the one stream of this prefix (semaphores of dead readers go whatever their stream: another
    # test running beside this one may have left one)
    assert [r for r in removed if not r.startswith(("sem:", "tmp:"))] == [name], removed
    assert not os.path.exists(f"/dev/shm/{name}.stream")


def test_the_sandbox_leaves_nothing_behind_even_when_the_test_fails():
    from conftest import ShmSandbox, _shm_entries

    box = ShmSandbox()
    try:
        with pytest.raises(RuntimeError):
            name = box.name()
            w = streams.create(name, (19,), np.float32)
            p = box.spawn("idle_reader", name=name)
            box.expect_line(p, "ready")
            streams.Reader(w)                # left open, as a failing test would
            os.kill(p.pid, signal.SIGKILL)   # and a worker killed with its semaphore
            raise RuntimeError("the test body fails here")
    finally:
        leaked = box.cleanup()
    assert leaked == set()  # the dropped reader's finalizer ran; the worker's semaphore was removed
    assert _shm_entries({p.pid, os.getpid()}, {box.prefix}) - box.before == set()
