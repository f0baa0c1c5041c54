"""The loop's camera written from Python with the real library's own module, ImageStreamIOWrap (what
pyMilk's ``SHM.set_data`` calls), in both of the write orders that module allows; and readers of a
writer found mid-write (dead or stopped) that give up after WRITER_STUCK_S and recover."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from isio_tools import REPO, isio_python, milk  # noqa: F401 - fixtures
from looptools import json_event, json_result, running_loop, wait_for
from test_isio_loop import _procs, _status, isio_conf

import streams
from streams import isio
from streams.segment import WRITER_STUCK_S

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

WRITER = REPO / "tests" / "isio_pywriter.py"
N = 2000  # frames of each run, at 1 kHz


def pywriter(site, name: str, n: int, rate: float, order: str, cb: int = 0) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(WRITER), str(site), name, "40", "40", str(n), str(rate), order,
                             str(cb)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("order", ["write", "update"])
def test_every_frame_of_a_1khz_imagestreamiowrap_camera_is_processed(isio_python, milk, tmp_path, order):
    conf = isio_conf(tmp_path, {"source": "isio", "simulate": False, "stream": "plcam"})
    w = pywriter(isio_python, "plcam", N, 1000, order)
    try:
        json_event(w, "created", 120, "isio_pywriter")
        with running_loop(tmp_path, procs=_procs(conf), conf=conf):
            pid = wait_for(lambda: _status(conf, "wfsproc")["pid"], 60, "wfsproc's pid")
            with isio.open("plcam") as cam:  # wfsproc holds a semaphore of the camera: it waits for frames
                wait_for(lambda: pid in cam.read_pids and _status(conf, "wfsproc")["state"] in ("running", "waiting"),
                         120, "wfsproc on the camera")
            w.send_signal(signal.SIGUSR1)
            done = json_result(w, 120, "isio_pywriter")
            cnt0 = done["cnt0"]
            assert cnt0 == N + 1  # Image.create wrote the first frame, before wfsproc was there
            try:
                wait_for(lambda: (s := _status(conf, "wfsproc"))["loop_count"] + s["missed_frames"] >= N, 30,
                         "wfsproc to account for every camera frame")
            except AssertionError:
                raise AssertionError(f"camera cnt0 {cnt0}; wfsproc {_status(conf, 'wfsproc')}") from None
            snap, comb = _status(conf, "wfsproc"), _status(conf, "dmcomb")
            untimed = snap["extra"]["untimed_frames"]
            lat = comb["extra"]["latency_us_median"]
            print(f"ImageStreamIOWrap {order}: {N} frames written, {snap['loop_count']} processed, "
                  f"{snap['missed_frames']} missed; wfsproc iteration median {snap['iter_us_median']:.1f} us, "
                  f"p99 {snap['iter_us_p99']:.1f} us; e2e latency median {lat:.0f} us "
                  f"({'from wfsproc take' if untimed else 'from the camera writetime'}); load {os.getloadavg()[0]:.2f}")
            # counted on both sides: every frame written was processed, none missed
            assert snap["loop_count"] == N and snap["missed_frames"] == 0, snap
            # Image.write sets no writetime: such frames are flagged, and their latency is never huge
            assert (untimed > 0) == (order == "write"), snap["extra"]
            assert 0 < lat < 100_000, comb["extra"]
    finally:
        if w.poll() is None:
            os.kill(w.pid, signal.SIGCONT)
            w.kill()
        w.communicate(timeout=10)


def _gives_up(read, match: str) -> None:
    """``read()`` raises StreamError matching ``match`` after WRITER_STUCK_S (by the clock), not much later."""
    t0 = time.monotonic()
    with pytest.raises(streams.StreamError, match=match) as exc:
        read()
    took = time.monotonic() - t0
    print(f"gave up after {took:.2f} s: {exc.value}")
    assert WRITER_STUCK_S <= took < WRITER_STUCK_S + 1.0


def _stuck_writer(name: str) -> subprocess.Popen:
    """A child that claims ``name`` and stops itself (SIGSTOP) in the middle of a write."""
    code = ("import os, signal, streams\n"
            f"s = streams.open({name!r}); s.claim()\n"
            "with s.writing() as buf:\n"
            "    buf[:] = 2.0; print('mid', flush=True); os.kill(os.getpid(), signal.SIGSTOP)\n"
            "print('done', flush=True)\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)


def test_a_reader_gives_up_on_a_stopped_writer_after_the_documented_time_and_recovers(tmp_path):
    name = f"t26stuck{os.getpid()}"
    s = streams.create(name, (4,), "float32")
    s.write(np.ones(4, np.float32))
    s.close()  # hands the claim over
    p = _stuck_writer(name)
    try:
        assert p.stdout.readline().strip() == "mid"
        wait_for(lambda: open(f"/proc/{p.pid}/stat").read().split(")")[-1].split()[0] == "T", 10, "the stop")
        with streams.open(name) as r:
            _gives_up(r.read, "was stopped")
            os.kill(p.pid, signal.SIGCONT)  # it goes on: the frame it was writing is read
            assert p.stdout.readline().strip() == "done"
            assert r.read().data.tolist() == [2.0] * 4
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)
            p.kill()
        p.communicate(timeout=10)
        streams.remove(name)


def test_an_isio_reader_gives_up_on_a_stopped_writer_and_recovers(isio_python, milk):
    w = pywriter(isio_python, "cam", 1, 1000, "update")
    try:
        json_event(w, "created", 120, "isio_pywriter")
        with isio.open("cam") as s:
            s.read()  # compiled before the clock starts
            os.kill(w.pid, signal.SIGSTOP)  # the writer stopped in the middle of a write: its flag up
            s.view.b[isio.IL.MD_WRITE] = 1
            _gives_up(s.read, "write flag stayed up.*is stopped")
            os.kill(w.pid, signal.SIGCONT)
            w.send_signal(signal.SIGUSR1)  # it goes on: a frame written through the library clears the flag
            json_result(w, 60, "isio_pywriter")
            data, stamp = s.read()
            assert stamp.cnt == 2 and data[0, 0] == 2.0
    finally:
        if w.poll() is None:
            os.kill(w.pid, signal.SIGCONT)
            w.kill()
        w.communicate(timeout=10)
