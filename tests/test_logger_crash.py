"""Recordings survive their recorder: a real logger process on a real stream, killed with SIGKILL or stopped.

After SIGKILL every frame up to the last flush is read back with its stamps and the recording is
marked partial; a clean stop (SIGTERM) marks it complete; a full disk queue drops chunks, counted.
"""

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from looptools import make_conf, wait_for

import streams
from rtc.errors import RTCError
from rtc.ops import record as rec
from rtc.params import ParamBlock
from rtc.runtime import runctl
from rtc.runtime.proc import stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(300)]

SHORT = "crashsig"


@pytest.fixture
def bench(tmp_path):
    """A private conf whose logger records {loop}_crashsig; everything removed after."""
    conf = make_conf(tmp_path, overrides={"logger.streams": [SHORT], "logger.seconds": 120.0, "logger.history": 500})
    box = {}
    try:
        yield conf, box
    finally:
        if "stop" in box:
            box["stop"].set()
            box["thread"].join()
        runctl.stop(conf, quiet=True)
        if "stream" in box:
            box["stream"].close()
        streams.remove(stream_name(conf, SHORT), missing_ok=True)


def _start_recording(conf, box) -> tuple[int, Path]:
    """Start the logger (scripts/start.sh CONF logger), a paced writer on the stream, then a recording."""
    runctl.start(conf, ("logger",), timeout=120.0)  # start cleans the loop's leftovers: the stream comes after
    pid = runctl.loop_pids(conf)["logger"]
    s = box["stream"] = streams.create(stream_name(conf, SHORT), (4,), np.float32, history=500)
    stop = box["stop"] = threading.Event()

    def write():  # payload: the frame's own counter, so every row can be checked against its stamps
        k = 0
        while not stop.is_set():
            k += 1
            s.write(np.array([k, 2 * k, 3 * k, -k], np.float32), source_cnt=10_000 + k, source_time_ns=7 * k)
            time.sleep(0.001)
    box["thread"] = threading.Thread(target=write, daemon=True)
    box["thread"].start()
    pb = ParamBlock.open(conf.loop.name, "logger")
    pb.set("record", True)
    pb.close()
    root = conf.loop.run_dir / "rec"
    folder = wait_for(lambda: next((p for p in root.glob("*") if (p / "meta.json").exists()), None) if root.exists()
                      else None, 120, "the recording's meta.json")
    return pid, folder


def _flushed(folder, name) -> int:
    """Frames the data and stamps files say they hold now (read as an outside reader would)."""
    try:
        return min(len(np.load(folder / f"{name}.npy", mmap_mode="r")),
                   len(np.load(folder / f"{name}_stamps.npy", mmap_mode="r")))
    except (OSError, ValueError):
        return 0


def _check_rows(r) -> None:
    """Each row is the frame its stamps name: payload from the counter, source stamps from the writer."""
    cnt = r.cnt.astype(np.float64)
    np.testing.assert_array_equal(r.data[:, 0], cnt)
    np.testing.assert_array_equal(r.data[:, 3], -cnt)
    np.testing.assert_array_equal(r.source_cnt, r.cnt + 10_000)
    np.testing.assert_array_equal(r.source_time_ns, 7 * r.cnt)
    assert np.all(np.diff(r.cnt) > 0) and np.all(np.diff(r.write_time_ns) > 0)


def test_a_logger_killed_mid_recording_leaves_every_flushed_frame_with_its_stamps_marked_partial(bench):
    conf, box = bench
    name = stream_name(conf, SHORT)
    pid, folder = _start_recording(conf, box)
    assert json.loads((folder / "meta.json").read_text())["complete"] is False  # written first
    seen = wait_for(lambda: (n := _flushed(folder, name)) >= 1500 and n, 120, "1500 frames on disk")
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: not runctl.loop_pids(conf).get("logger"), 30, "the logger to die")
    r = rec.load(folder)[name]
    assert not r.complete
    assert len(r) >= seen  # everything flushed before the kill is there
    _check_rows(r)
    # the writer wrote every counter from the first row to the last: the ring lets the logger take them all
    np.testing.assert_array_equal(r.data[:, 0], np.arange(r.data[0, 0], r.data[0, 0] + len(r)))


def test_a_logger_stopped_cleanly_marks_its_recording_complete_with_the_totals(bench):
    conf, box = bench
    name = stream_name(conf, SHORT)
    pid, folder = _start_recording(conf, box)
    wait_for(lambda: _flushed(folder, name) >= 500, 120, "500 frames on disk")
    runctl.stop(conf, quiet=True)  # SIGTERM: the recording ends early and is closed
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["complete"] is True and meta["ended_early"] and meta["dropped"] == 0
    r = rec.load(folder)[name]
    assert r.complete and len(r) == meta["streams"][name]["frames"] >= 500
    _check_rows(r)


def test_a_full_disk_queue_drops_whole_chunks_and_counts_them(tmp_path):
    shape = (10,)
    sink = rec._DiskSink(tmp_path, "x", np.dtype(np.float32), shape, queue_bytes=3 * 40 * 10, start=False)
    for k in range(6):  # the writer has not started: the queue fills after three chunks of 10 frames
        cnt = np.arange(10 * k + 1, 10 * k + 11)
        stamps = np.stack([cnt] * len(rec.STAMP_COLUMNS), axis=1).astype(np.int64)
        sink.put(np.repeat(cnt[:, None], 10, axis=1).astype(np.float32), stamps)
    assert sink.dropped == 30
    data, stamps = sink.close()
    assert len(data) == len(stamps) == 30
    np.testing.assert_array_equal(stamps[:, 0], np.arange(1, 31))
    np.testing.assert_array_equal(data[:, 0], np.arange(1, 31))


def test_a_recording_folder_is_never_written_over(tmp_path, shm):
    conf = make_conf(tmp_path)
    name = shm.name("o")
    s = streams.create(name, (2,), np.float32)
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "meta.json").write_text("{}")
    with pytest.raises(RTCError, match="already holds a recording"):
        rec.record(conf, [name], frames=1, folder=tmp_path / "r")
    s.close()
