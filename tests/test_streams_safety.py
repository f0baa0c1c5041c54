"""Stream safety, tested from outside: a writer dying mid-write, two writers, an outside process
holding the reader-table lock, clean close, per-frame tags and stamps, permissions, a full /dev/shm."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from streams_workers import check_frame, make_frame

import streams
from streams import access
from streams import layout as L

pytestmark = pytest.mark.timeout(300)

SIZE = 64


def _dead(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGKILL)
    p.wait(30)


# ---- 1. a writer that died mid-write -----------------------------------------------------------
@pytest.mark.multiproc
def test_a_new_writer_repairs_the_sequence_a_dead_writer_left_odd_and_readers_get_its_frame(shm):
    from rtc.fast.prims import read_frame

    name = shm.name()
    p = shm.spawn("dies_mid_write", name=name, size=SIZE)
    shm.expect_line(p, "ready")
    p.wait(30)
    r = streams.open(name, (SIZE,), np.uint64)
    assert r.writer_state == "dead" and r._h[L.WORD_SEQ] & 1  # the poisoned state: a write begun, never ended
    with streams.Reader(r) as rd:
        w = streams.open(name, (SIZE,), np.uint64)  # a restarted writer (this process)
        x = np.empty(SIZE, np.uint64)
        make_frame(2, x)
        assert w.write(x) == 2
        assert rd.wait(5.0).status is streams.OK
        out = np.empty(SIZE, np.uint64)
        st = r.read_into(out)  # before the fix: spins 2 s, then "its writer died in the middle of a write"
        assert st.cnt == 2 and check_frame(out) and int(out[0]) == 2
        assert w.writer_state == "alive" and w.writer_pid == os.getpid()
        # the compiled reader and writer agree
        hdr = np.frombuffer(r._m.mm, np.int64, L.HEADER_BYTES // 8, 0)
        stamp = np.zeros(L.STAMP_WORDS, np.int64)
        assert read_frame(hdr, r.data, out, stamp) and stamp[0] == 2
        w.close()


@pytest.mark.multiproc
def test_the_compiled_writer_repairs_a_sequence_left_odd_too(shm):
    from rtc.fast.prims import read_frame, write_frame

    name = shm.name()
    p = shm.spawn("dies_mid_write", name=name, size=SIZE)
    shm.expect_line(p, "ready")
    p.wait(30)
    w = streams.open(name, (SIZE,), np.uint64)
    w.claim()  # what rtc.fast's Runner does for its outputs before the loop
    hdr = np.frombuffer(w._m.mm, np.int64, L.HEADER_BYTES // 8, 0)
    x = np.empty(SIZE, np.uint64)
    make_frame(2, x)
    ts, sems = np.zeros(2, np.int64), np.zeros(1, np.int64)
    assert write_frame(hdr, w.data, x, -1, -1, sems, 0, ts) == 2
    assert hdr[L.WORD_SEQ] % 2 == 0
    out, stamp = np.empty(SIZE, np.uint64), np.zeros(L.STAMP_WORDS, np.int64)
    assert read_frame(hdr, w.data, out, stamp) and stamp[0] == 2 and check_frame(out)
    del hdr
    w.close()


# ---- 2. one writer at a time -------------------------------------------------------------------
@pytest.mark.multiproc
def test_a_second_writer_is_refused_with_the_holders_pid_and_takes_over_once_it_is_dead(shm):
    name = shm.name()
    p = shm.spawn("forever_writer", name=name, period_s=0.002)
    shm.expect_line(p, "ready")
    s = streams.open(name, (19,), np.float32)
    with pytest.raises(streams.StreamWriterError, match=f"pid {p.pid}"):
        s.write(np.zeros(19))
    with pytest.raises(streams.StreamWriterError, match=f"pid {p.pid}"):
        streams.create(name, (19,), np.float32)  # nor re-create it under a live writer
    assert s.writer_state == "alive" and s.writer_pid == p.pid
    _dead(p)
    assert s.writer_state == "dead"  # died holding it: not a clean close
    n = s.cnt
    assert s.write(np.ones(19)) == n + 1  # a dead holder's claim is free
    assert s.writer_pid == os.getpid() and s.writer_state == "alive"
    s.close()
    assert {i.name: i for i in streams.list_streams()}[name].writer_state == "closed"


@pytest.mark.multiproc
def test_tools_write_in_turn_and_two_at_once_cannot(shm):
    name = shm.name()
    streams.open_or_create(name, (SIZE,), np.uint64).close()  # a reader created it: it is nobody's writer
    for _ in range(2):  # one tool after the other: each writes, closes, and the next may write
        assert shm.result(shm.spawn("tool_writer", name=name, frames=3, size=SIZE))["cnt"] >= 3
    holder = shm.spawn("tool_writer", name=name, frames=1, hold_s=60, size=SIZE)
    shm.expect_line(holder, "ready")
    second = shm.result(shm.spawn("tool_writer", name=name, frames=1, size=SIZE))
    assert second["kind"] == "StreamWriterError" and f"pid {holder.pid}" in second["error"]
    _dead(holder)
    with streams.open(name, (SIZE,), np.uint64) as s:
        x = np.empty(SIZE, np.uint64)
        with s.writer():  # hold the claim for a block only
            make_frame(s.cnt + 1, x)
            s.write(x)
        assert not s.claimed and s.writer_state == "closed"
        assert "cnt" in shm.result(shm.spawn("tool_writer", name=name, frames=1, size=SIZE))  # while s is open
        s.write(x)  # claims again
        with pytest.raises(streams.StreamWriterError, match=f"pid {os.getpid()}"):
            streams.open(name).write(x)  # another handle is another writer, even in one process
        s.handover()
        later = shm.spawn("tool_writer", name=name, frames=1, hold_s=0.5, size=SIZE)
        shm.expect_line(later, "ready")
        s.claim(wait=60)  # waits for the tool to close
        assert s.writer_pid == os.getpid()
        shm.result(later)


def test_open_or_create_keeps_what_is_there_and_leaves_the_claim_free(shm):
    name = shm.name()
    a = streams.open_or_create(name, (3,), np.float32, fill=2.5)
    assert a.cnt == 1 and a.read().data.tolist() == [2.5] * 3 and not a.claimed
    with streams.open(name) as tool:
        tool.write(np.ones(3))
    b = streams.open_or_create(name, (3,), np.float32, fill=9.0)
    assert b.read().data.tolist() == [1.0] * 3
    with pytest.raises(streams.StreamMismatchError):
        streams.open_or_create(name, (4,), np.float32)
    a.close()
    b.close()


# ---- 3. no lock, no reclaim in the writer's frame path ------------------------------------------
def _dead_reader_slot(shm, name) -> str:
    p = shm.spawn("idle_reader", name=name)
    sem = shm.expect_line(p, "ready")["sem"]
    _dead(p)
    return f"/dev/shm/sem.{sem[1:]}"


@pytest.mark.multiproc
def test_an_outside_process_holding_the_reader_lock_does_not_stall_the_writer(shm):
    """A process holding the flock for 1 s, with a dead reader slot, does not stop the writer.

    The writer here does what an RT writer does: a frame about every millisecond and, between
    frames, the housekeeping that rtc.fast's Runner calls (``reclaim_dead_readers``).
    """
    name = shm.name()
    with streams.create(name, (19,), np.float32) as w:
        sem_file = _dead_reader_slot(shm, name)
        holder = shm.spawn("flock_holder", name=name, hold_s=1.0)
        shm.expect_line(holder, "ready")
        x = np.zeros(19, np.float32)
        while holder.poll() is None:
            w.write(x)
            w.reclaim_dead_readers()  # never waits for the lock
            time.sleep(0.001)
        during = shm.result(holder)["during"]
        # a writer stalled by the lock writes one frame in that second; one that is not, about a
        # thousand (tens when a loaded machine stretches its 1 ms sleeps)
        assert during >= 5, f"only {during} frames written while the lock was held for 1 s"
        w.reclaim_dead_readers()  # once the lock is free, the housekeeping frees the dead slot
        assert w.readers() == [] and not os.path.exists(sem_file)


@pytest.mark.multiproc
def test_the_writers_frame_path_never_reclaims_registration_and_housekeeping_do(shm):
    name = shm.name()
    with streams.create(name, (19,), np.float32) as w:
        _dead_reader_slot(shm, name)
        t_end = time.monotonic() + 1.2  # the old writer looked for dead readers once a second
        while time.monotonic() < t_end:
            w.write(np.zeros(19))
            time.sleep(0.01)
        # the dead reader's slot is still registered: the frame path reclaimed nothing (its semaphore
        # file is not checked: a loop starting beside this test, e.g. on another pytest worker, removes
        # the semaphores of dead processes, as streams.remove_stale is meant to)
        assert len(w.readers()) == 1
        with open(w.path, "rb") as f:  # another process's lock: housekeeping gives up at once
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            assert w.reclaim_dead_readers() == 0
        assert w.reclaim_dead_readers() == 1 and w.readers() == []
        _dead_reader_slot(shm, name)
        with streams.open(name) as r, streams.Reader(r):  # registering reclaims too
            assert [s.pid for s in w.readers()] == [os.getpid()]


# ---- 4. a finished writer vs a dead one -----------------------------------------------------------
@pytest.mark.multiproc
def test_list_and_show_tell_a_writer_that_closed_from_one_that_died(shm, capsys):
    from streams.__main__ import main

    done, died = shm.name("done"), shm.name("died")
    shm.result(shm.spawn("writer", name=done, frames=2, create=True, size=8))
    p = shm.spawn("forever_writer", name=died)
    shm.expect_line(p, "ready")
    _dead(p)
    infos = {i.name: i for i in streams.list_streams()}
    assert infos[done].writer_state == "closed" and not infos[done].writer_alive
    assert infos[died].writer_state == "dead"
    assert main(["list", "--no-rate"]) == 0
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(shm.prefix)}
    assert "(closed)" in lines[done] and "(dead)" in lines[died]
    assert main(["show", done]) == 0
    assert "(closed)" in capsys.readouterr().out


# ---- 7 and 8. stamps and tags -------------------------------------------------------------------------
def test_every_read_returns_the_frames_tag_and_stamps_are_not_altered_but_backsteps_counted(shm):
    name = shm.name()
    with streams.create(name, (3,), np.float32, history=4) as w:
        w.write(np.ones(3), source_cnt=10, source_time_ns=100, tag=7)
        w.write(np.ones(3), source_cnt=5, source_time_ns=200, tag=8)  # backwards: counted, kept as given
        with w.writing(source_cnt=11, source_time_ns=300, tag=9) as buf:
            buf[:] = 3
        r = streams.open(name)
        st = r.read_into(np.zeros(3, np.float32))
        assert (st.source_cnt, st.tag) == (11, 9) and r.read().tag == 9 and r.tag == 9
        assert r.stamp_backsteps == 1
        out, stamps = np.zeros((4, 3), np.float32), np.zeros((4, 5), np.int64)
        got = r.read_history(0, out, stamps)
        assert got.count == 3 and stamps[:3, 2].tolist() == [10, 5, 11] and stamps[:3, 4].tolist() == [7, 8, 9]
        with pytest.raises(streams.StreamError, match="tag=-1"):
            w.write(np.ones(3), tag=-1)
        assert w.cnt == 3 and w._h[L.WORD_SEQ] % 2 == 0 and w.tag == 9  # not committed
        four = np.zeros((4, 4), np.int64)  # the old four-column stamps still work
        assert r.read_history(0, out, four).count == 3 and four[:3, 0].tolist() == [1, 2, 3]
        r.close()


def test_the_compiled_writer_and_reader_carry_the_tag(shm):
    from rtc.fast.prims import read_frame, write_frame

    name = shm.name()
    with streams.create(name, (5,), np.float32, history=3) as w:
        hdr = np.frombuffer(w._m.mm, np.int64, L.HEADER_BYTES // 8, 0)
        ts, sems = np.zeros(2, np.int64), np.zeros(1, np.int64)
        src = np.arange(5, dtype=np.float32)
        write_frame(hdr, w.data, src, 40, 400, sems, 0, ts, 17)
        write_frame(hdr, w.data, src, 30, 500, sems, 0, ts)  # no tag: 0; a backwards source counted
        out = np.zeros(5, np.float32)
        stamp5, stamp4 = np.zeros(5, np.int64), np.zeros(4, np.int64)
        assert read_frame(hdr, w.data, out, stamp5) and stamp5.tolist()[2:] == [30, 500, 0]
        assert read_frame(hdr, w.data, out, stamp4) and stamp4[0] == 2
        rows, stamps = np.zeros((3, 5), np.float32), np.zeros((3, 5), np.int64)
        w.read_history(0, rows, stamps)
        assert stamps[:2, 4].tolist() == [17, 0] and w.stamp_backsteps == 1
        del hdr


# ---- 5. permissions and owners -----------------------------------------------------------------------
def _mode(path: str) -> int:
    return os.stat(path).st_mode & 0o777


def _other_group() -> int:
    import grp
    return next(g.gr_gid for g in grp.getgrall() if g.gr_gid not in (0, os.getegid()))


def test_segments_semaphores_and_blocks_are_created_owner_only(shm):
    from rtc.params import Param, ParamBlock

    old = os.umask(0)  # whatever the umask, the mode is set exactly
    try:
        name = shm.name()
        with streams.create(name, (3,), np.float32) as w, streams.Reader(w) as rd:
            assert _mode(w.path) == 0o600
            assert _mode(f"/dev/shm/sem.{rd.sem_name[1:]}") == 0o600
        pb = ParamBlock.create(shm.prefix + "lp", "p", [Param("gain", 0.1, 0.0, 1.0, doc="g")])
        try:
            assert _mode(pb.path) == 0o600
        finally:
            pb.unlink()
            pb.close()
    finally:
        os.umask(old)


def test_with_a_shared_group_everything_is_0660_of_that_group(shm):
    gid = _other_group()
    access.configure(gid)
    try:
        name = shm.name()
        with streams.create(name, (3,), np.float32) as w, streams.Reader(w) as rd:
            for path in (w.path, f"/dev/shm/sem.{rd.sem_name[1:]}"):
                st = os.stat(path)
                assert (st.st_mode & 0o777, st.st_gid) == (0o660, gid)
    finally:
        access.configure(None)


def test_a_segment_another_user_created_is_refused_on_open(shm):
    name = shm.name()
    streams.create(name, (3,), np.float32).close()
    path = L.stream_path(name)
    gid = _other_group()
    os.chown(path, 65534, gid)
    try:
        with pytest.raises(streams.StreamPermissionError, match="uid 65534"):
            streams.open(name)
        with pytest.raises(streams.StreamPermissionError):
            streams.create(name, (3,), np.float32)  # nor replaced
        access.configure(gid)  # a bench that shares this group accepts it
        try:
            streams.open(name).close()
        finally:
            access.configure(None)
    finally:
        os.chown(path, os.geteuid(), os.getegid())


def test_a_planted_symlink_at_the_temporary_name_is_not_followed(shm, tmp_path):
    from rtc.params import Param, ParamBlock
    from rtc.params.segment import block_path

    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    name = shm.name()
    tmp = os.path.join(L.SHM_DIR, f".{name}.stream.{os.getpid()}.tmp")
    os.symlink(victim, tmp)
    streams.create(name, (3,), np.float32).close()
    loop = shm.prefix + "lp"
    os.symlink(victim, f"{block_path(loop, 'p', 'params')}.tmp{os.getpid()}")
    pb = ParamBlock.create(loop, "p", [Param("gain", 0.1, 0.0, 1.0, doc="g")])
    pb.unlink()
    pb.close()
    assert victim.read_bytes() == b"precious"
    assert not os.path.lexists(tmp)


# ---- 6. space reserved at creation ---------------------------------------------------------------------
@pytest.fixture
def small_tmpfs(tmp_path, monkeypatch):
    """A 1 MiB tmpfs as the segment directory (needs root and mount(2); else the test skips)."""
    where = tmp_path / "shm"
    where.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1M", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({p.stderr.strip() or 'not root'})")
    monkeypatch.setattr(L, "SHM_DIR", str(where))
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


def test_a_full_shm_is_a_clear_error_at_creation_naming_the_stream_and_the_bytes(small_tmpfs):
    from rtc.params import Param, ParamBlock, ParamError

    with streams.create("fits", (100, 100), np.float32) as s:  # 40 kB: fits, and is allocated now
        assert os.stat(s.path).st_blocks * 512 >= s.data.nbytes
    with pytest.raises(streams.StreamError, match=r"stream 'big'.*cannot reserve 4004096 bytes.*bytes free"):
        streams.create("big", (1000, 1000), np.float32)
    with pytest.raises(streams.StreamError, match=r"stream 'ring' \(400 frames of history\).*cannot reserve"):
        streams.create("ring", (50, 50), np.float32, history=400)  # 4 MB of ring: refused, not a SIGBUS later
    assert sorted(os.listdir(small_tmpfs)) == ["fits.stream"]  # nothing half-made left
    with pytest.raises(ParamError, match="cannot reserve"):
        ParamBlock.create("lp", "p", [Param("v", 0.0, 0.0, 1.0, doc="v", size=200_000)])
    streams.remove("fits")


def test_the_creators_initial_frame_leaves_the_claim_free_and_its_next_write_takes_it(shm):
    name = shm.name()
    w = streams.create(name, (3,), np.float32)
    with w.writing() as buf:  # the initial value
        buf[:] = 1
    assert not w.claimed and w._h[L.WORD_WRITER_STATE] == L.WRITER_NONE
    other = streams.open(name)
    with other.writer():  # another writer may take it now
        other.write(np.full(3, 2.0))
    w.write(np.full(3, 3.0))  # the creator's second write is a writer's: it claims
    assert w.claimed and w.writer_state == "alive"
    with pytest.raises(streams.StreamWriterError):
        other.write(np.zeros(3))
    w.close()
    assert other.writer_state == "closed" and other.read().data.tolist() == [3.0] * 3
    other.close()
    lone = streams.create(shm.name("lone"), (2,), np.float32)
    lone.write(np.zeros(2))
    lone.close()  # created and closed with nobody else writing: finished, not dead
    assert {i.name: i for i in streams.list_streams()}[shm.name("lone")].writer_state == "closed"


def test_rm_stale_removes_a_dead_writers_segment_of_an_older_format(shm):
    name = shm.name()
    p = shm.spawn("forever_writer", name=name)
    shm.expect_line(p, "ready")
    _dead(p)
    with open(L.stream_path(name), "r+b") as f:  # what a segment of format 2 (this code's predecessor) says
        f.seek(8)
        f.write((2).to_bytes(4, "little"))
    info = {i.name: i for i in streams.list_streams()}[name]
    assert "version 2" in info.error and info.writer_pid == p.pid and not info.writer_alive
    assert name in streams.remove_stale(prefix=shm.prefix)
    assert not os.path.exists(L.stream_path(name))
