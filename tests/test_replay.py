"""Camera replay (rtc.replay): cubes from a recording, a .npy and a FITS file, paced once or looping."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from looptools import make_conf, running_loop

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.ops import record
from rtc.replay import Replay, load_cube
from rtc.runtime import runctl


def _frames(n=6, shape=(4, 5), dtype=np.uint16, seed=5):
    return np.random.default_rng(seed).integers(0, 4000, (n, *shape)).astype(dtype)


def _stamps(n, t0=1_000_000_000, dt=2_000_000, cnt0=100, tag0=1000):
    """(n, 5) stamps as the recorder writes them (rtc.ops.record.STAMP_COLUMNS: the tag last)."""
    cnt = np.arange(cnt0, cnt0 + n, dtype=np.int64)
    t = t0 + dt * np.arange(n, dtype=np.int64)
    return np.stack([cnt, t, cnt, t, tag0 + np.arange(n, dtype=np.int64)], axis=1)


class Sleeps:
    """time.sleep that records what it was asked (the replay's schedule)."""

    def __init__(self):
        self.asked = []

    def __call__(self, s):
        self.asked.append(s)
        time.sleep(s)


def test_a_recording_folder_is_replayed_with_the_frames_own_counters(tmp_path):
    f = _frames(8)
    recs = {"pl0_wfsim": record.Recording("pl0_wfsim", f, _stamps(8)),
            "pl0_wfssig": record.Recording("pl0_wfssig", f[:, 0, :].astype(np.float32), _stamps(8))}
    folder = record.save(config.load(), recs, tmp_path / "rec")
    cube = load_cube(folder)  # the *_wfsim stream, found by name
    assert cube.shape == (4, 5) and len(cube) == 8 and cube.source.endswith("pl0_wfsim")
    played = list(Replay(cube, 500.0, loop=False, shape=(4, 5)).frames(sleep=Sleeps()))
    assert [p.source_cnt for p in played] == list(range(100, 108))
    assert all(np.array_equal(p.data, f[p.index]) for p in played)
    assert np.all(np.diff([p.time_ns for p in played]) >= 0)
    with pytest.raises(RTCError, match="no stream 'nope'.*pl0_wfsim"):
        load_cube(folder, stream="nope")


def test_a_npy_cube_loops_and_keeps_the_conf_rate(tmp_path):
    f = _frames(5, dtype=np.float32)
    np.save(tmp_path / "cube.npy", f)
    cube = load_cube(tmp_path / "cube.npy")
    assert cube.stamps is None
    sl = Sleeps()
    it = Replay(cube, 1000.0, loop=True).frames(sleep=sl)
    played = [next(it) for _ in range(12)]
    assert [p.index for p in played] == [0, 1, 2, 3, 4] * 2 + [0, 1]
    assert [p.lap for p in played] == [0] * 5 + [1] * 5 + [2] * 2
    assert [p.source_cnt for p in played[:6]] == [1, 2, 3, 4, 5, 1]  # index + 1 without stamps
    assert all(0 < s <= 1e-3 for s in sl.asked)  # deadlines one period apart, never more


def test_the_recorded_intervals_pace_a_replay_without_a_rate(tmp_path):
    f = _frames(4)
    np.save(tmp_path / "c.npy", f)
    st = _stamps(4, dt=50_000_000)  # 50 ms apart
    st[3, 1] += 100_000_000         # the last one 150 ms after the third
    np.save(tmp_path / "c_stamps.npy", st)
    sl = Sleeps()
    played = list(Replay(load_cube(tmp_path / "c.npy"), None, loop=False).frames(sleep=sl))
    assert len(played) == 4 and len(sl.asked) == 3
    assert 0.04 < sl.asked[0] <= 0.05 and 0.14 < sl.asked[2] <= 0.15


def test_a_version_1_cube_without_tags_plays_with_tag_0(tmp_path):
    np.save(tmp_path / "v1.npy", _frames(4))
    np.save(tmp_path / "v1_stamps.npy", _stamps(4)[:, :4])  # version-1 recordings: (N, 4)
    cube = load_cube(tmp_path / "v1.npy")
    assert cube.stamps.shape == (4, 5) and not cube.stamps[:, 4].any()
    assert [cube.counter(i) for i in range(4)] == [100, 101, 102, 103]


MILK_TIMING = """# Telemetry stream timing data
# File written by function save_telemetry_fits_function in file logshmim.c
#
# col1 : datacube frame index
# col2 : Main index
# col3 : Time since cube origin (logging)
# col4 : Absolute time (logging)
# col5 : Absolute time (acquisition)
# col6 : stream cnt0 index
# col7 : stream cnt1 index
#
"""


def _milk_line(k, cnt, t_log_ns, t_acq_us):
    """One line as milk writes it (logshmim.c: "%10ld  %10lu  %15.9lf   %20.9lf  %17.6lf   %10ld   %10ld")."""
    t_log = f"{t_log_ns // 10 ** 9}.{t_log_ns % 10 ** 9:09d}"
    t_acq = f"{t_acq_us // 10 ** 6}.{t_acq_us % 10 ** 6:06d}"
    return f"{k:10d}  {cnt:10d}  {k * 4e-4:15.9f}   {t_log:>20s}  {t_acq:>17s}   {cnt:10d}   {0:10d}\n"


def test_a_cube_of_milks_logger_plays_with_its_timing_file(tmp_path):
    from astropy.io import fits
    f = _frames(5, shape=(6, 8))
    # milk-streamFITSlog: NAXIS1 = x, NAXIS2 = y, NAXIS3 = frame, which astropy reads as (N, ny, nx)
    fits.PrimaryHDU(f).writeto(tmp_path / "plcam_10:20:00.509403978.fits")
    lines = [_milk_line(k, 7196847 + k, 1762424400_509419918 + 400_000 * k, 1762424400_509073 + 400 * k)
             for k in range(5)]
    (tmp_path / "plcam_10:20:00.509403978.txt").write_text(MILK_TIMING + "".join(lines))
    cube = load_cube(tmp_path / "plcam_10:20:00.509403978.fits")
    assert cube.shape == (6, 8) and np.array_equal(cube.frames, f)
    assert [cube.counter(i) for i in range(5)] == list(range(7196847, 7196852))
    assert cube.stamps[0, 1] == 1762424400_509419918 and cube.stamps[0, 3] == 1762424400_509073000
    assert np.all(cube.intervals_ns() == 400_000)  # paced as logged, to the ns
    played = list(Replay(cube, None, loop=False).frames(sleep=Sleeps()))
    assert [p.source_cnt for p in played] == list(range(7196847, 7196852))
    (tmp_path / "plcam_10:20:00.509403978.txt").write_text(MILK_TIMING + lines[0] + "  1  2  3\n")
    with pytest.raises(RTCError, match=r"509403978.txt, line 13: not a milk timing line.*3 columns"):
        load_cube(tmp_path / "plcam_10:20:00.509403978.fits")


def test_a_fits_cube_of_lantern_frames(tmp_path):
    from astropy.io import fits
    f = _frames(3, shape=(40, 40))
    fits.PrimaryHDU(f).writeto(tmp_path / "lantern.fits")
    cube = load_cube(tmp_path / "lantern.fits")
    assert cube.shape == (40, 40) and np.array_equal(cube.frames, f)


def test_bad_cubes_are_refused_naming_the_file_and_the_fault(tmp_path):
    with pytest.raises(RTCError, match="does not exist"):
        load_cube(tmp_path / "none.npy")
    np.save(tmp_path / "flat.npy", np.zeros((4, 5)))
    with pytest.raises(RTCError, match=r"flat.npy: a camera cube is \(N, ny, nx\)"):
        load_cube(tmp_path / "flat.npy")
    np.save(tmp_path / "s.npy", _frames(3))
    np.save(tmp_path / "s_stamps.npy", np.zeros((2, 5), np.int64))
    with pytest.raises(RTCError, match=r"stamps of shape \(2, 5\); expected \(3, 5\)"):
        load_cube(tmp_path / "s.npy")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(RTCError, match="neither a recording folder"):
        load_cube(tmp_path / "x.txt")
    np.save(tmp_path / "ok.npy", _frames(3))
    cube = load_cube(tmp_path / "ok.npy")
    with pytest.raises(RTCError, match=r"frames of \(4, 5\), but the camera's are \(40, 40\)"):
        Replay(cube, 1000.0, loop=False, shape=(40, 40))
    with pytest.raises(RTCError, match="no recorded stamps"):
        Replay(cube, None, loop=False)
    with pytest.raises(RTCError, match="rate_hz=-1"):
        Replay(cube, -1, loop=False)


@pytest.mark.multiproc
@pytest.mark.slow
def test_a_loop_runs_on_a_replayed_cube(tmp_path):
    """camera.source replay: processes.replay takes camsim's place; wfsproc processes the cube's frames."""
    import sys
    from pathlib import Path

    import yaml

    import streams
    sys.path.insert(0, str(Path(__file__).parent))
    from looptools import make_conf, running_loop, wait_for

    f = np.random.default_rng(9).uniform(0, 50, (50, 40, 40)).astype(np.float32)
    np.save(tmp_path / "cube.npy", f)
    np.save(tmp_path / "cube_stamps.npy", _stamps(50, cnt0=7000))
    c = make_conf(tmp_path)
    data = config.raw(c.path)
    data["camera"] = {"source": "replay", "replay": str(tmp_path / "cube.npy"), "replay_loop": True}
    Path(c.path).write_text(yaml.safe_dump(data, sort_keys=False))
    conf = config.load(c.path)
    from rtc.runtime import runctl
    procs = runctl.loop_procs(conf)
    assert "camsim" not in procs and "replay" in procs
    with running_loop(tmp_path, procs=tuple(p for p in procs if p != "gateway"), conf=conf):
        with streams.open(f"{conf.loop.name}_wfsim") as cam, streams.open(f"{conf.loop.name}_wfssig") as sig:
            wait_for(lambda: cam.cnt > 120 and sig.cnt > 100, 60, "replayed frames through wfsproc")
            fr = cam.read()
            assert 7000 <= fr.source_cnt < 7050  # the frame's own counter in the recording
            assert np.array_equal(fr.data, f[fr.source_cnt - 7000])
            assert 7000 <= sig.read().source_cnt < 7050  # carried on by wfsproc


@pytest.mark.parametrize("history", [0, 64])
def test_streams_with_and_without_a_ring_record_the_same_stamps_the_tag_included(tmp_path, shm, history):
    conf = make_conf(tmp_path)
    name = shm.name("tagged")
    s = streams.create(name, (3,), np.float32, history=history)
    n = 50

    def write_all():  # each frame once the recorder took the previous one (a ring-less stream keeps only the latest)
        deadline = time.monotonic() + 30
        while not s.readers() and time.monotonic() < deadline:
            time.sleep(0.001)
        for i in range(n):
            s.write(np.full(3, i, np.float32), source_cnt=500 + i, source_time_ns=7 * i, tag=1000 + i)
            while s.readers() and s.readers()[0].last_cnt < s.cnt and time.monotonic() < deadline:
                time.sleep(0.0002)
            time.sleep(0.01)

    th = threading.Thread(target=write_all, daemon=True)
    th.start()
    r = record.record(conf, [name], frames=n, timeout=60)[name]
    th.join()
    s.close()
    assert len(r) == n and r.stamps.shape == (n, 5)
    np.testing.assert_array_equal(r.tag, 1000 + np.arange(n))
    np.testing.assert_array_equal(r.source_cnt, 500 + np.arange(n))
    np.testing.assert_array_equal(r.data[:, 0], np.arange(n))


@pytest.mark.multiproc
@pytest.mark.slow
def test_a_recording_of_a_loop_replays_into_a_second_loop_to_the_same_signals(tmp_path):
    """wfsim recorded from a running loop with the project's recorder, played as a second loop's camera
    (camera.source replay, same calibration): the second loop's wfssig equals the first's, frame by frame."""
    c1 = make_conf(tmp_path / "a")
    conf1 = config.load(c1.path)
    n = 400
    rt = lambda conf: tuple(p for p in runctl.loop_procs(conf) if p != "gateway")  # noqa: E731
    with running_loop(tmp_path / "a", procs=rt(conf1), conf=conf1):
        folder = tmp_path / "rec"
        recs = record.record(conf1, ["wfsim", "wfssig"], frames=n, folder=folder, timeout=120)
    cam1, sig1 = recs[f"{conf1.loop.name}_wfsim"], recs[f"{conf1.loop.name}_wfssig"]
    assert len(cam1) == n and cam1.stamps.shape == (n, 5)
    by_frame = {int(c): sig1.data[i] for i, c in enumerate(sig1.source_cnt)}  # wfssig of each camera frame

    c2 = make_conf(tmp_path / "b")
    data = config.raw(c2.path)
    data.setdefault("camera", {}).update({"source": "replay", "replay": str(folder), "replay_loop": True})
    Path(c2.path).write_text(yaml.safe_dump(data, sort_keys=False))
    conf2 = config.load(c2.path)  # the same bench and calibration (none: both loops' dark and reference alike)
    with running_loop(tmp_path / "b", procs=rt(conf2), conf=conf2):
        got = record.record(conf2, ["wfssig"], frames=n // 2, timeout=120)[f"{conf2.loop.name}_wfssig"]
    compared = [(int(c), got.data[i]) for i, c in enumerate(got.source_cnt) if int(c) in by_frame]
    equal = sum(np.array_equal(v, by_frame[c]) for c, v in compared)
    print(f"replay round trip: {len(compared)} frames compared, {equal} equal")
    assert len(compared) >= n // 4 and equal == len(compared)
