"""rtc.flight, the flight recorder: chunks that read back exactly, retention, the disk guard,
triggers, and every frame of a stream recorded continuously with none lost."""

import os
import threading
import time

import numpy as np
import pytest
from looptools import make_conf, wait_for

import streams
from rtc import replay
from rtc.errors import ConfigError, RTCError
from rtc.flight import reader
from rtc.flight.keep import Keeper
from rtc.flight.recorder import FlightRecorder, Retention
from rtc.flight.segment import SegmentWriter, iter_chunks, read_chunk
from rtc.ops import record as rec
from rtc.telemetry import journal


def _chunk(rng, n, shape=(3, 4), dtype=np.float32, cnt0=1):
    data = rng.normal(size=(n, *shape)).astype(dtype)
    stamps = np.zeros((n, 5), np.int64)
    stamps[:, 0] = np.arange(cnt0, cnt0 + n)
    stamps[:, 1] = 1_000_000 * stamps[:, 0]
    stamps[:, 2] = stamps[:, 0] + 7
    return data, stamps


@pytest.mark.parametrize("codec", ["none", "zstd", "lz4", "blosc2"])
@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_a_segment_gives_back_every_chunk_bit_for_bit(tmp_path, codec, dtype):
    rng = np.random.default_rng(1)
    path = tmp_path / "s.plfr"
    w = SegmentWriter(path, {"stream": "x", "shape": [3, 4], "dtype": np.dtype(dtype).name, "mono_to_unix": 0.0},
                      codec, 3)
    chunks = [_chunk(rng, n, dtype=dtype, cnt0=c) for n, c in ((5, 1), (17, 6))]
    for d, s in chunks:
        w.write(d, s)
    w.close()
    infos = list(iter_chunks(path))
    assert [i.frames for i in infos] == [5, 17] and [i.cnt_first for i in infos] == [1, 6]
    meta = {"shape": [3, 4], "dtype": np.dtype(dtype).name}
    for info, (d, s) in zip(infos, chunks):
        got_d, got_s = read_chunk(path, info, meta)
        np.testing.assert_array_equal(got_d, d)
        np.testing.assert_array_equal(got_s, s)


def test_a_segment_cut_inside_a_chunk_keeps_every_chunk_before(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "s.plfr"
    w = SegmentWriter(path, {"stream": "x", "shape": [3, 4], "dtype": "float32", "mono_to_unix": 0.0}, "zstd", 3)
    for c in (1, 11):
        w.write(*_chunk(rng, 10, cnt0=c))
    w.close()
    os.truncate(path, path.stat().st_size - 5)  # a recorder killed in the middle of its last write
    assert [i.cnt_first for i in iter_chunks(path)] == [1]


def test_a_bad_codec_or_retention_key_is_refused_when_the_conf_loads(tmp_path):
    with pytest.raises(ConfigError, match="logger.codec = 'gzip' is not allowed; choose one of zstd, lz4, blosc2"):
        make_conf(tmp_path, overrides={"logger.codec": "gzip"})
    with pytest.raises(ConfigError, match=r"logger.keep_gb = -1.0 is out of range; allowed 0.001 <= keep_gb"):
        make_conf(tmp_path, overrides={"logger.keep_gb": -1})


def _segment(folder, name, size, mtime):
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.plfr"
    p.write_bytes(b"x" * size)
    os.utime(p, (mtime, mtime))
    return p


def test_retention_removes_the_oldest_segments_first_until_size_and_age_hold(tmp_path):
    now = 1e9
    old = [_segment(tmp_path / "a", f"{i}", 1000, now - 100 + i) for i in range(5)]  # 5000 bytes
    kept = Retention(tmp_path, keep_gb=2.5e-6, keep_days=1.0)  # 2500 bytes
    assert kept.enforce(now=now) == 3
    assert [p.exists() for p in old] == [False, False, False, True, True]
    ancient = _segment(tmp_path / "b", "x", 10, now - 2 * 86400)
    assert kept.enforce(now=now) == 1 and not ancient.exists()


def test_retention_never_removes_the_open_segment(tmp_path):
    p = _segment(tmp_path / "a", "open", 5000, 0.0)
    assert Retention(tmp_path, keep_gb=1e-9, keep_days=0.001).enforce(keep={p}) == 0 and p.exists()


def _paced(s, n, rate_hz=1000.0):
    """Write n frames (payload = its index) at about rate_hz once a reader is registered."""
    def body():
        deadline = time.monotonic() + 30
        while not s.readers() and time.monotonic() < deadline:
            time.sleep(0.001)
        for i in range(n):
            s.write(np.full(s.shape, i, s.dtype), source_cnt=10_000 + i, source_time_ns=i)
            time.sleep(1.0 / rate_hz)
    th = threading.Thread(target=body, daemon=True)
    th.start()
    return th


@pytest.fixture
def two_streams(tmp_path, shm):
    conf = make_conf(tmp_path, overrides={"logger.chunk_frames": 64, "logger.trigger_s": 0.2})
    a = streams.create(f"{conf.loop.name}_a", (6, 5), np.float32, history=500)
    b = streams.create(f"{conf.loop.name}_b", (19,), np.uint16, history=500)
    a.write(np.zeros(a.shape, a.dtype))  # the initial frames, before the recorder
    b.write(np.zeros(b.shape, b.dtype))
    yield conf, a, b
    for s in (a, b):
        s.close()
        streams.remove(s.name, missing_ok=True)


def test_the_recorder_keeps_every_frame_of_every_stream_and_reads_back_like_a_recording(two_streams, tmp_path):
    conf, a, b = two_streams
    root = tmp_path / "flight"
    fr = FlightRecorder(conf, ["a", "b"], root=root, provenance={"commit": "abc"})
    fr.start()
    n = 600
    writers = [_paced(a, n), _paced(b, n)]
    for th in writers:
        th.join(30)
    wait_for(lambda: fr._tracks[0].last >= a.cnt and fr._tracks[1].last >= b.cnt, 10, "the recorder to catch up")
    fr.stop()
    st = fr.stats()
    assert st["frames"] == 2 * n and st["lost"] == 0 and st["ratio"] > 1.0
    recs = rec.load(root)  # the recording loader sends a flight folder to rtc.flight.reader
    for s in (a, b):
        r = recs[s.name]
        assert len(r) == n and r.gaps == 0
        np.testing.assert_array_equal(r.data.reshape(n, -1)[:, 0], np.arange(n))
        np.testing.assert_array_equal(r.source_cnt, 10_000 + np.arange(n))
        assert r.meta["provenance"] == {"commit": "abc"}
    # a window in Unix time holds the frames written within it
    r = recs[a.name]
    t = r.write_time_ns * 1e-9 + r.meta["mono_to_unix"]
    part = reader.load(root, t[100], t[199], names=[a.name])[a.name]
    np.testing.assert_array_equal(part.cnt, r.cnt[100:200])
    with pytest.raises(RTCError, match="stream 'nope' is not recorded"):
        reader.load(root, names=["nope"])
    # the camera replay plays a flight folder like any recording: the writer's payloads and counters
    cube = replay.load_cube(root, stream=a.name)
    assert len(cube) == n and cube.shape == a.shape
    np.testing.assert_array_equal(cube.frames[:, 0, 0], np.arange(n))
    assert [cube.counter(i) for i in (0, n - 1)] == [10_000, 10_000 + n - 1]


def test_a_mark_keeps_the_frames_around_it_as_an_ordinary_recording(two_streams, tmp_path):
    conf, a, b = two_streams
    root = tmp_path / "flight"
    fr = FlightRecorder(conf, ["a"], root=root)
    fr.start()
    tail = journal.Tail(journal.journal_path(conf))
    th = _paced(a, 1500)
    wait_for(lambda: a.cnt > 600, 20, "frames before the mark")
    journal.append(conf, "mark", "seeing jumped")
    th.join(30)
    fr.stop()
    keeper = Keeper(conf, root)
    keeper.offer(tail.read())
    assert len(keeper.pending) == 1
    (folder,) = keeper.due(now=time.time() + 10)
    kept = rec.load(folder)[a.name]
    span = (kept.write_time_ns[-1] - kept.write_time_ns[0]) * 1e-9
    assert 0.3 < span <= 0.4 and kept.gaps == 0
    assert "seeing-jumped" in folder.name and (folder / "event.json").exists()


def test_the_disk_guard_stops_recording_and_counts_what_it_did_not_keep(two_streams, tmp_path):
    conf, a, b = two_streams
    huge = make_conf(tmp_path / "huge", overrides={"logger.min_free_gb": 1e6})  # more than any disk has
    fr = FlightRecorder(conf, ["a"], root=tmp_path / "flight")
    fr.min_free = huge.logger.min_free_gb * 1e9
    fr.start()
    said = fr.housekeeping()
    assert said.startswith("disk nearly full") and fr.paused
    _paced(a, 200).join(30)
    wait_for(lambda: fr.stats()["paused_frames"] >= 190, 30, "the frames to be counted as not kept")
    fr.stop()
    st = fr.stats()
    assert st["frames"] == 0 and st["lost"] == 0 and st["paused_frames"] == 200
