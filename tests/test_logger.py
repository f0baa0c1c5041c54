"""rtc.ops.record, the logger's recorder: every frame with its stamps, gaps counted, the npy layout."""

import json
import threading
import time

import numpy as np
import pytest
from looptools import make_conf

import streams
from rtc.errors import RTCError
from rtc.ops import record as rec


def _writer(s, write_all, timeout=30.0):
    """A thread that waits for the recorder to register on `s`, then runs ``write_all(deadline)``."""
    def body():
        deadline = time.monotonic() + timeout
        while not s.readers() and time.monotonic() < deadline:
            time.sleep(0.001)
        write_all(deadline)
    th = threading.Thread(target=body, daemon=True)
    th.start()
    return th


def _paced_writer(s, n, first_source=1000, timeout=30.0):
    """Write n frames (payload = frame index), each once the recorder has taken the previous one."""
    def write_all(deadline):
        for i in range(n):
            s.write(np.full(s.shape, i, s.dtype), source_cnt=first_source + i, source_time_ns=10 * i)
            while s.readers() and s.readers()[0].last_cnt < s.cnt and time.monotonic() < deadline:
                time.sleep(0.0002)
            time.sleep(0.01)  # the recorder reads right after its wait returns (10 ms: a loaded machine)
    return _writer(s, write_all, timeout)


def test_a_recording_holds_every_frame_in_order_with_its_counter_and_stamps(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("sig")
    s = streams.create(name, (4,), np.float32)
    th = _paced_writer(s, 300)
    recs = rec.record(conf, [name], frames=300, timeout=60)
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
    sa = streams.create(a, (3, 2), np.float32)
    sb = streams.create(b, (5,), np.uint16)
    folder = tmp_path / "rec"
    stop = threading.Event()

    def writes():
        while not (sa.readers() and sb.readers()):
            time.sleep(0.001)
        for i in range(50):
            sa.write(np.full((3, 2), i, np.float32))
            sb.write(np.full(5, 2 * i, np.uint16))
            time.sleep(0.003)
        stop.set()
    th = threading.Thread(target=writes, daemon=True)
    th.start()
    recs = rec.record(conf, [a, b], seconds=30.0, folder=folder, stop=stop)
    th.join()
    meta = json.loads((folder / "meta.json").read_text())
    assert set(meta["streams"]) == {a, b}
    data = np.load(folder / f"{b}.npy")
    stamps = np.load(folder / f"{b}_stamps.npy")
    assert data.dtype == np.uint16 and data.shape == (len(stamps), 5) and stamps.shape[1] == len(rec.STAMP_COLUMNS)
    # each frame's payload is the one written with its counter (cnt i+1 carries 2 i)
    np.testing.assert_array_equal(data[:, 0], 2 * (stamps[:, 0] - 1))
    assert meta["streams"][b]["frames"] + meta["streams"][b]["gaps"] == stamps[-1, 0] - stamps[0, 0] + 1
    back = rec.load(folder)
    for n in (a, b):
        np.testing.assert_array_equal(back[n].data, recs[n].data)
        np.testing.assert_array_equal(back[n].stamps, recs[n].stamps)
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
    """Write n frames back to back (payload = frame index) once the recorder has registered."""
    def write_all(deadline):
        time.sleep(0.05)  # the recording window opens just after the reader registers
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
    # what it did not take is counted, exactly (how much that is depends on the machine, not asserted)
    assert len(r) + r.gaps == r.cnt[-1] - r.cnt[0] + 1, (len(r), r.gaps, r.cnt[0], r.cnt[-1])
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


@pytest.mark.skipif(rec._STREAM_STAMP < 5, reason="this streams package stamps no per-frame tag yet (issue #14 part 1)")
def test_the_writers_per_frame_tag_is_recorded_beside_the_stamps(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("tag")
    s = streams.create(name, (3,), np.float32, history=200)

    def write_all(deadline):
        time.sleep(0.05)
        for i in range(100):
            s.write(np.full(3, i, np.float32), source_cnt=i + 1, tag=1000 + i)
    th = _writer(s, write_all)
    r = rec.record(conf, [name], frames=100, timeout=60, folder=tmp_path / "r")[name]
    th.join()
    np.testing.assert_array_equal(r.tag, 1000 + r.data[:, 0])
    np.testing.assert_array_equal(rec.load(tmp_path / "r")[name].tag, r.tag)
    s.close()
