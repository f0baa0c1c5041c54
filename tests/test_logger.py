"""rtc.ops.record, the logger's recorder: every frame with its stamps, gaps counted, the npy layout."""

import json
import threading
import time

import numpy as np
import pytest
from looptools import make_conf, wait_for

import streams
from rtc.errors import RTCError
from rtc.ops import record as rec


def _writer(s, write_all, timeout=30.0):
    """A thread that waits for the recorder to register on `s`, then runs ``write_all(deadline)``."""
    def body():
        deadline = time.monotonic() + timeout
        wait_for(s.readers, timeout, f"the recorder to register on {s.name}", 0.001)
        write_all(deadline)
    th = threading.Thread(target=body, daemon=True)
    th.start()
    return th


def _paced_writer(s, n, folder, first_source=1000, timeout=30.0):
    """Write n frames (payload = frame index), each once the recorder has taken the previous one and
    written it to its stamps file in `folder` (the recording flushes every frame: `rec.FLUSH_S` 0)."""
    stamps = folder / f"{s.name}_stamps.npy"

    def write_all(deadline):
        for i in range(n):
            s.write(np.full(s.shape, i, s.dtype), source_cnt=first_source + i, source_time_ns=10 * i)
            size = rec.HEADER_BYTES + (i + 1) * rec.NSTAMP * 8
            wait_for(lambda size=size: stamps.stat().st_size >= size, max(deadline - time.monotonic(), 0.0),
                     f"frame {i} of {s.name} in {stamps}", 0.0005)
    return _writer(s, write_all, timeout)


def test_a_recording_holds_every_frame_in_order_with_its_counter_and_stamps(tmp_path, shm, monkeypatch):
    conf = make_conf(tmp_path)
    name = shm.name("sig")
    s = streams.create(name, (4,), np.float32)
    monkeypatch.setattr(rec, "FLUSH_S", 0.0)  # every frame taken reaches the disk at once: the writer's pace
    th = _paced_writer(s, 300, tmp_path / "r")
    recs = rec.record(conf, [name], frames=300, timeout=60, folder=tmp_path / "r")
    th.join()
    r = recs[name]
    assert len(r) == 300 and r.gaps == 0
    np.testing.assert_array_equal(r.data[:, 0], np.arange(300))
    np.testing.assert_array_equal(np.diff(r.cnt), 1)
    np.testing.assert_array_equal(r.source_cnt, 1000 + np.arange(300))
    np.testing.assert_array_equal(r.source_time_ns, 10 * np.arange(300))
    assert np.all(np.diff(r.write_time_ns) > 0)
    s.close()


def test_a_recording_folder_opens_with_numpy_alone_and_loads_back_the_same(tmp_path, shm):
    conf = make_conf(tmp_path)
    a, b = shm.name("a"), shm.name("b")
    sa = streams.create(a, (3, 2), np.float32, history=100)  # rings: the recording holds all 50 frames
    sb = streams.create(b, (5,), np.uint16, history=100)
    folder = tmp_path / "rec"
    stop = threading.Event()

    def writes():
        wait_for(lambda: sa.readers() and sb.readers(), 30, "the recorder to register on both streams", 0.001)
        for i in range(50):
            sa.write(np.full((3, 2), i, np.float32))
            sb.write(np.full(5, 2 * i, np.uint16))
        wait_for(lambda: all(x.readers()[0].last_cnt == x.cnt for x in (sa, sb)), 30,
                 "the recorder to wake for the 50th frame of both streams", 0.001)
        stop.set()  # it takes the ring up to there before it looks at `stop` again
    th = threading.Thread(target=writes, daemon=True)
    th.start()
    rec.record(conf, [a, b], seconds=30.0, folder=folder, stop=stop)
    th.join()
    meta = json.loads((folder / "meta.json").read_text())
    assert set(meta["streams"]) == {a, b}
    data = np.load(folder / f"{b}.npy")
    stamps = np.load(folder / f"{b}_stamps.npy")
    assert data.dtype == np.uint16 and data.shape == (len(stamps), 5) and stamps.shape[1] == len(rec.STAMP_COLUMNS)
    # the files hold the 50 frames the writer wrote, in order, each with its counter
    np.testing.assert_array_equal(data, np.repeat(2 * np.arange(50, dtype=np.uint16)[:, None], 5, axis=1))
    np.testing.assert_array_equal(stamps[:, 0], np.arange(1, 51))
    assert meta["streams"][b]["frames"] == 50 and meta["streams"][b]["gaps"] == 0
    back = rec.load(folder)
    np.testing.assert_array_equal(back[a].data, np.broadcast_to(np.arange(50, dtype=np.float32)[:, None, None], (50, 3, 2)))
    np.testing.assert_array_equal(back[b].data, data)
    for n in (a, b):
        np.testing.assert_array_equal(back[n].cnt, np.arange(1, 51))
    sa.close()
    sb.close()


def test_gaps_are_counted_and_listed_from_the_frame_counters():
    stamps = np.zeros((5, 4), np.int64)
    stamps[:, 0] = [1, 2, 5, 6, 9]
    r = rec.Recording("x", np.zeros((5, 1)), stamps)
    assert r.gaps == 4
    assert r.gap_list() == [(2, 2), (6, 2)]


@pytest.mark.parametrize("kwargs, match", [
    ({}, "exactly one of"),
    ({"frames": 10, "seconds": 1.0}, "exactly one of"),
    ({"frames": 0}, "frames=0"),
    ({"seconds": -1.0}, "seconds=-1.0"),
])
def test_bad_recording_requests_are_refused(tmp_path, shm, kwargs, match):
    conf = make_conf(tmp_path)
    name = shm.name("s")
    s = streams.create(name, (2,), np.float32)
    with pytest.raises(RTCError, match=match):
        rec.record(conf, [name], **kwargs)
    s.close()


def test_an_unknown_stream_is_refused_naming_it(tmp_path):
    conf = make_conf(tmp_path)
    with pytest.raises(RTCError, match="'nosuchstream'.*does not exist"):
        rec.record(conf, ["nosuchstream"], frames=1)


def _burst_writer(s, n):
    """Write n frames back to back (payload = frame index) once the recorder has registered (its
    window opened before it registered: every frame written after is in it)."""
    def write_all(deadline):
        for i in range(n):
            s.write(np.full(s.shape, i, s.dtype), source_cnt=i + 1)
    return _writer(s, write_all)


def test_a_stream_with_a_history_is_recorded_without_gaps_even_in_a_burst(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("hist")
    s = streams.create(name, (50, 50), np.float32, history=1000)  # a DM map, 10 kB a frame
    th = _burst_writer(s, 700)  # far faster than one wake-up per frame: the ring holds them
    r = rec.record(conf, [name], frames=700, timeout=60)[name]
    th.join()
    assert len(r) == 700 and r.gaps == 0
    np.testing.assert_array_equal(r.data[:, 0, 0], np.arange(700))
    np.testing.assert_array_equal(r.source_cnt, np.arange(1, 701))
    s.close()


def test_a_burst_without_a_history_shows_as_counted_gaps(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("nohist")
    s = streams.create(name, (50, 50), np.float32)
    th = _burst_writer(s, 3000)
    r = rec.record(conf, [name], seconds=1.0, timeout=60)[name]
    th.join()
    assert len(r) > 0
    np.testing.assert_array_equal(r.data[:, 0, 0], r.cnt - 1)  # each frame is the one its counter says
    # what it did not take is counted, exactly: the frames the writer wrote between the first and
    # the last one taken, less those taken (how many that is depends on the machine, not asserted)
    written = set(range(int(r.data[0, 0, 0]), int(r.data[-1, 0, 0]) + 1))
    assert r.gaps == len(written - set(r.data[:, 0, 0].astype(int).tolist())), (len(r), r.gaps)
    print(f"burst of 3000 without a history: {len(r)} frames recorded, {r.gaps} counted as gaps")
    s.close()


def test_logged_streams_are_created_with_the_confs_history(tmp_path):
    from rtc.runtime.proc import stream_history, stream_name

    conf = make_conf(tmp_path, overrides={"logger.history": 321})
    assert stream_history(conf, stream_name(conf, "wfssig")) == 321
    assert stream_history(conf, stream_name(conf, "wfsim")) == 321  # the flight recorder's (logger.flight_streams)
    assert stream_history(conf, stream_name(conf, "psfim")) == 0  # not logged, not batched
    conf = make_conf(tmp_path, overrides={"logger.history": 321, "logger.flight": False})
    assert stream_history(conf, stream_name(conf, "wfsim")) == 0


def test_the_writers_per_frame_tag_is_recorded_beside_the_stamps(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("tag")
    s = streams.create(name, (3,), np.float32, history=200)

    def write_all(deadline):
        for i in range(100):
            s.write(np.full(3, i, np.float32), source_cnt=i + 1, tag=1000 + i)
    th = _writer(s, write_all)
    rec.record(conf, [name], frames=100, timeout=60, folder=tmp_path / "r")
    th.join()
    back = rec.load(tmp_path / "r")[name]  # the ring holds all 100: each with the tag written beside it
    np.testing.assert_array_equal(back.data[:, 0], np.arange(100))
    np.testing.assert_array_equal(back.tag, 1000 + np.arange(100))
    s.close()
