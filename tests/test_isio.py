"""The project's ImageStreamIO streams against the real libImageStreamIO (../shared/peers), in real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numba
import numpy as np
import pytest
from isio_tools import isio_lib, milk, peer  # noqa: F401 - fixtures

from streams import StreamError, StreamExistsError, StreamFormatError, StreamMismatchError, StreamNotFoundError, isio
from streams import isio_fast as F
from streams import isio_layout as IL


def _pattern(cnt: int, n: int) -> np.ndarray:
    """What bench/isio_peer.c's camera writes in frame ``cnt``."""
    return ((cnt * 7 + np.arange(n)) % 4096).astype(np.float64)


def test_the_layout_is_the_real_headers(isio_lib):
    real = json.loads(subprocess.run([isio_lib.offsets], check=True, capture_output=True, text=True).stdout)
    for key, value in real.items():
        mine = getattr(IL, key.upper())
        if key == "VERSION":
            assert mine == value.encode()
        else:
            assert mine == value, key


@pytest.mark.parametrize("dtype,shape", [("uint16", (40, 40)), ("float32", (50, 50)), ("float32", (12,)),
                                         ("int32", (3, 5))])
def test_a_stream_made_here_is_well_formed_for_the_library(peer, dtype, shape):
    s = isio.create("wf", shape, dtype)
    x = (np.arange(np.prod(shape)) % 1000).reshape(shape).astype(dtype)
    t0 = time.clock_gettime_ns(IL.CLOCK_TAI)
    s.write(x, source_cnt=4242, source_time_ns=time.monotonic_ns() - 5_000_000)
    t1 = time.clock_gettime_ns(IL.CLOCK_TAI)
    info = peer.run("info", "wf")
    assert info["version"] == "2.00" and info["name"] == "wf" and info["naxis"] == len(shape)
    assert info["size"][:len(shape)] == list(reversed(shape))
    assert info["datatype"] == IL.datatype_of(dtype) and info["nelement"] == x.size
    assert info["cnt0"] == 1 and info["write"] == 0 and info["sem"] == 10 and info["creatorPID"] == os.getpid()
    assert info["memsize"] == os.path.getsize(s.path) and info["inode_ok"] == 1
    assert info["trace_cnt0"] == 4242 and info["trace_pid"] == os.getpid()
    assert t0 <= info["writetime_ns"] <= t1
    assert t0 - 5_000_000 - 1_000_000 < info["atime_ns"] < info["writetime_ns"] - 5_000_000  # the source time
    assert info["first"] == x.reshape(-1)[:4].astype(float).tolist()
    assert info["semvals"] == [1] * 10  # every semaphore posted once
    s.close()


def test_the_library_semwait_wakes_on_a_write_here(peer):
    s = isio.create("sw", (50, 50), "float32")
    p = peer.peer("info", "sw", 20)
    ready = peer.line(p, "ready")
    assert s.read_pids[ready["sem"]] == p.pid  # ImageStreamIO_getsemwaitindex took it
    s.write(np.full((50, 50), 0.25))
    out = peer.result(p)
    assert out["semwait"] == 1 and out["cnt0"] == 1 and out["first"] == [0.25] * 4
    s.close()


@numba.njit(nogil=True, cache=True)
def _take(v, semindex, last, dst, stamps, timeout_ns, ts):
    """Wait for frames after ``last`` and read them until ``stamps`` is full or a wait times out; return k."""
    stamp = np.zeros(4, np.int64)
    k = 0
    while k < stamps.shape[0]:
        if F.wait_new(v, semindex, last, timeout_ns, ts) != F.POSTED:
            break
        if not F.read(v, dst[k], stamp, ts):
            break
        stamps[k] = stamp
        last = stamp[0]
        k += 1
    return k


def _open_when_there(name: str, timeout: float = 30.0) -> isio.IsioStream:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return isio.open(name)
        except (StreamNotFoundError, StreamFormatError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.005)


@pytest.mark.multiproc
@pytest.mark.parametrize("kind,dtype", [("u16", np.uint16), ("f32", np.float32)])
def test_the_frames_of_a_library_camera_are_read_here_exact_and_counted(peer, kind, dtype):
    n = 1000
    cam = peer.peer("camera", "cam", kind, 40, 40, n, 1000, 1, "sync")  # 1 kHz
    peer.line(cam, "created")
    s = _open_when_there("cam")
    assert s.shape == (40, 40) and s.dtype == dtype
    frames = np.zeros((n, 1600), np.float32)
    stamps = np.zeros((n, 4), np.int64)
    ts = np.zeros(2, np.int64)
    _take(s.view, 0, 0, frames[:0], stamps[:0], 0, ts)  # compiled before the camera starts
    with s.reader() as rd:  # the camera starts once a semaphore is held
        k = _take(s.view, rd.semindex, rd.last, frames, stamps, 30_000_000_000, ts)  # ends at n frames
    done = peer.result(cam)
    got = stamps[:k, 0]
    assert done["cnt0"] == n and k > 0 and got[-1] == n  # up to the camera's last frame
    assert np.all(np.diff(got) >= 1)  # in order, none twice
    # a frame is lost only if this reader was off the CPU for a whole frame after its wake-up (a
    # loaded machine; the camera waits for the post to be taken): rare, and counted
    assert k >= 0.9 * n, f"{n - k} of {n} frames lost: cnt0 gaps {[(a, b) for a, b in zip(got[:-1], got[1:]) if b > a + 1]}"
    for c, f in zip(got, frames):
        assert np.array_equal(f, _pattern(c, 1600))
    now = time.monotonic_ns()
    assert np.all(np.diff(stamps[:k, 1]) > 0) and 0 < now - stamps[k - 1, 1] < 600e9
    assert np.array_equal(stamps[:k, 2], got)  # the camera's own counter is the source
    s.close()


@pytest.mark.multiproc
def test_a_fast_library_writer_is_never_read_torn(peer):
    """At 20 kHz of 128x128 frames, every frame read matches its own cnt0 exactly."""
    cam = peer.peer("camera", "fast", "f32", 128, 128, 20000, 20000, 0, "signal")
    peer.line(cam, "created")
    s = _open_when_there("fast")
    out = np.zeros(128 * 128, np.float32)
    s.read_into(out)  # compiled and mapped before the camera starts
    cam.send_signal(signal.SIGUSR1)  # its 20000 frames (1 s) from now, all while this reader reads
    checked = torn = 0
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and cam.poll() is None:
        st = s.read_into(out)
        if st.cnt == 0:
            continue
        checked += 1
        torn += not np.array_equal(out, _pattern(st.cnt, out.size))
    peer.result(cam)
    assert checked > 100 and torn == 0
    s.close()


@pytest.mark.multiproc
def test_a_library_dm_driver_is_woken_once_per_frame(peer):
    n = 300
    dm = isio.create("dmd", (50, 50), "float32")
    drv = peer.peer("dm", "dmd", n, 10, 1.5, 1, "echo")
    ready = peer.line(drv, "ready")
    assert dm.read_pids[ready["sem"]] == drv.pid
    rng = np.random.default_rng(3)
    last = None
    for i in range(n):
        last = rng.uniform(-1, 1, (50, 50)).astype(np.float32)
        dm.write(last, source_cnt=i + 1)
        peer.line(drv, "read", timeout=30)  # the driver woke and read (which frame: its counts say)
    out = peer.result(drv)
    assert out["wakes"] == n and out["frames"] == n and out["same"] == 0 and out["missed"] == 0
    assert out["bad"] == 0 and out["max_abs"] <= 1.0 and out["last_cnt0"] == n
    assert out["mean"] == pytest.approx(float(last.astype(np.float64).mean()), abs=1e-6)
    dm.close()


@pytest.mark.multiproc
def test_the_reader_protocol_is_the_librarys(peer):
    s = isio.create("rp", (4,), "float32")
    with s.reader(semindex=1) as mine:
        assert mine.semindex == 1 and s.read_pids[1] == os.getpid()
        assert s.sem_status[1] & IL.SEM_STATUS_CONNECTED
        assert s.reader().semindex == 1  # this process already holds 1
        p = peer.peer("info", "rp", 10)
        theirs = peer.line(p, "ready")["sem"]
        assert theirs == 0  # asked for 0 (free); 1 is held by a live process
        s.write(np.ones(4))
        assert mine.wait(5) is isio.OK and mine.last == 1 and mine.missed == 0
        assert peer.result(p)["semwait"] == 1
    assert s.read_pids[1] == 0 and s.sem_status[1] == 0  # given back
    s.read_pids[:] = 999_999_999  # dead pids count as free (as getpgid() < 0 does for the library)
    with s.reader(semindex=7) as rd:
        assert rd.semindex == 7
    s.read_pids[:] = os.getppid()  # every semaphore held by a live process
    s.read_pids[0] = os.getppid()
    with pytest.raises(StreamError, match="all 10 semaphores are held"):
        s.reader()
    s.close()


def test_a_reader_sees_frames_written_after_it_only_and_counts_misses(milk):
    s = isio.create("cnt", (3,), "float32")
    s.write(np.zeros(3))
    rd = s.reader()
    assert rd.wait(0.05) is isio.TIMEOUT  # the frame before the reader is not news
    for k in range(3):
        s.write(np.full(3, k))
    assert rd.wait(1) is isio.OK and rd.last == 4 and rd.missed == 2
    x, st = s.read()
    assert st.cnt == 4 and x.tolist() == [2.0] * 3
    rd.close()
    s.close()


def test_a_reader_follows_a_recreated_and_a_removed_stream(milk):
    s = isio.create("rc", (4,), "float32")
    other = isio.open("rc", (4,), "float32")
    rd = other.reader()
    isio.create("rc", (4,), "float32").close()  # a driver restart
    assert rd.wait(0.1) is isio.RECREATED
    rd.close()
    other.reattach()
    assert other.inode != s.inode and other.cnt == 0
    rd = other.reader()
    isio.remove("rc")
    assert rd.wait(0.1) is isio.GONE
    rd.close()
    other.close()
    s.close()


def test_bad_input_is_refused_naming_what_is_wrong(milk):
    with pytest.raises(StreamNotFoundError, match="nope"):
        isio.open("nope")
    with pytest.raises(StreamError, match="no datatype for 'bool'"):
        isio.create("b", (3,), "bool")
    with pytest.raises(StreamError, match="1 to 3 axes"):
        isio.create("b", (2, 2, 2, 2), "float32")
    with pytest.raises(StreamError, match="invalid ImageStreamIO stream name"):
        isio.create("a/b", (3,), "float32")
    s = isio.create("m", (40, 40), "uint16")
    with pytest.raises(StreamMismatchError, match=r"shape \(40, 40\) dtype uint16, expected shape \(50, 50\)"):
        isio.open("m", (50, 50), "float32")
    with pytest.raises(StreamMismatchError, match="1600 elements"):
        s.write(np.zeros(10))
    with pytest.raises(TypeError, match="same-kind"):
        s.write(np.zeros((40, 40), np.float32))
    with pytest.raises(StreamExistsError, match="already exists"):
        isio.create("m", (40, 40), "uint16", replace=False)
    s.close()
    (milk.dir / "junk.im.shm").write_bytes(b"\0" * 1000)
    with pytest.raises(StreamFormatError, match="format version"):
        isio.open("junk")
    raw = bytearray((milk.dir / "m.im.shm").read_bytes())
    raw[IL.MD_SEM] = 3  # metadata that does not match the file's size
    (milk.dir / "bent.im.shm").write_bytes(raw)
    with pytest.raises(StreamFormatError, match="make"):
        isio.open("bent")



def test_the_loops_stop_removes_the_streams_it_created_and_never_one_it_only_opened(milk, tmp_path):
    from looptools import make_conf

    from rtc import edges

    conf = make_conf(tmp_path)
    theirs = isio.create("dm98disp02", (5, 5), "float32")  # a CACAO tool's channel, made before the loop
    ours = [edges.open_or_create_isio(conf, n, (5, 5), np.float32) for n in ("dm98disp02", "dm98disp03")]
    ours.append(edges.create_isio(conf, "dm98disp", (5, 5), np.float32))
    ours.append(edges.create_isio(conf, "cam", (4, 4), np.uint16))
    again = isio.create("cam", (4, 4), "uint16", replace=True)  # a driver re-created it since: no longer the loop's
    for s in (theirs, *ours, again):
        s.close()
    removed = edges.remove_created(conf)
    assert sorted(os.path.basename(p) for p in removed) == ["dm98disp.im.shm", "dm98disp03.im.shm"]
    assert milk.files() == ["cam.im.shm", "dm98disp02.im.shm"]
    assert edges.remove_created(conf) == []  # the list went with them


def test_the_directory_is_chosen_as_the_library_chooses_it(monkeypatch, tmp_path):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    assert IL.shm_dir() == str(tmp_path) and IL.path("x") == str(tmp_path / "x.im.shm")
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "missing"))
    assert IL.shm_dir() == (IL.DEFAULT_DIR if os.path.isdir(IL.DEFAULT_DIR) else IL.FALLBACK_DIR)


def _open_when_there_as(name: str, shape, dtype, timeout: float = 30.0) -> isio.IsioStream:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return isio.open(name, shape, dtype)
        except (StreamNotFoundError, StreamFormatError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.005)


@pytest.mark.multiproc
def test_a_circular_buffer_camera_is_read_slice_by_slice(peer):
    n, slices = 300, 4
    cam = peer.peer("camera", "cbcam", "f32", 40, 30, n, 1000, 1, "sync", slices)  # 40 x 30 x 4, CIRCULAR_BUFFER
    peer.line(cam, "created")
    s = _open_when_there_as("cbcam", (30, 40), np.float32)  # opened with a slice's shape: the frame
    assert s.slices == slices and s.shape == (30, 40)
    frames = np.zeros((n, 1200), np.float32)
    stamps = np.zeros((n, 4), np.int64)
    ts = np.zeros(2, np.int64)
    _take(s.view, 0, 0, frames[:0], stamps[:0], 0, ts)  # compiled before the camera starts
    with s.reader() as rd:
        k = _take(s.view, rd.semindex, rd.last, frames, stamps, 30_000_000_000, ts)
    done = peer.result(cam)
    got = stamps[:k, 0]
    assert done["cnt0"] == n and k >= 0.9 * n and got[-1] == n
    for c, f in zip(got, frames):  # frame c from slice (c - 1) % 4, which cnt1 named
        assert np.array_equal(f, _pattern(c, 1200)), c
    whole = isio.open("cbcam")  # opened without a shape: the whole cube, as written
    assert whole.shape == (slices, 30, 40) and whole.slices == 0
    cube = whole.read()[0]
    assert np.array_equal(cube[(n - 1) % slices].reshape(-1), _pattern(n, 1200))
    whole.close()
    s.close()
