"""camsim's loop with real processes: every grid slot made or counted missed, the parameters, a
clean stop. (Its frames are the kernel's: tests/test_optics_kernel.py checks them against numpy.)

dmcomb runs first (the first start of a loop clears its leftovers); the test writes a seeded
surface into a DM channel, so camsim samples the same non-zero DM map on both paths.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from looptools import make_conf, process_gone, wait_for

import streams
from rtc.fast.warm import warm
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(600)]

RATE = 200.0  # Hz
NFRAMES = 30


@pytest.fixture(scope="module", autouse=True)
def compiled(tmp_path_factory):
    """Fill numba's cache first (a compile inside a starting process can overrun its ready wait)."""
    warm(make_conf(tmp_path_factory.mktemp("warm")))


class CamLoop:
    """dmcomb and camsim on a private conf, a seeded DM surface, and a reader of wfsim."""

    def __init__(self, tmp: Path, rate: float = RATE):
        tmp.mkdir(parents=True, exist_ok=True)
        # wfsim gets a history ring (as a logged stream): the frames are read from it, none missed
        self.conf = make_conf(tmp, overrides={"loop.rate_hz": rate,
                                              "logger.streams": ["wfsim"], "logger.history": 1000})
        self.reader = self.wfsim = None

    def __enter__(self):
        c = self.conf
        try:
            runctl.start(c, ("dmcomb",), timeout=300.0)
            ch = streams.open(dm_channel(c, 0))
            surface = np.random.default_rng(5).normal(0, 0.05, ch.shape).astype(np.float32)
            ch.write(surface)
            ch.close()
            dm = streams.open(dm_output(c))
            wait_for(lambda: np.array_equal(dm.read().data, surface), 10, "dmcomb to sum the seeded surface")
            dm.close()
            runctl.start(c, ("camsim",), timeout=300.0)
            self.wfsim = streams.open(stream_name(c, "wfsim"))
            self.reader = streams.Reader(self.wfsim)
            self.status = StatusBlock.open(c.loop.name, "camsim")
            self.params = ParamBlock.open(c.loop.name, "camsim")
        except BaseException:
            self.__exit__()
            raise
        return self

    def frames(self, n: int, first: int | None = None) -> dict[int, np.ndarray]:
        """`n` frames by frame counter: the next ones, or from frame `first` on (read from wfsim's
        history ring, so none is lost to a late read)."""
        after = self.wfsim.cnt if first is None else first - 1
        deadline = time.monotonic() + 30
        while self.wfsim.cnt < after + n:
            assert time.monotonic() < deadline, f"camsim made {self.wfsim.cnt - after} of {n} frames in 30 s"
            self.reader.wait(1.0)
        out = np.empty((n, *self.wfsim.shape), self.wfsim.dtype)
        h = self.wfsim.read_history(after, out)
        return {h.first + i: out[i].copy() for i in range(h.count)}

    def __exit__(self, *exc):
        if self.reader is not None:
            self.reader.close()
            self.wfsim.close()
            self.status.close()
            self.params.close()
        runctl.stop(self.conf, quiet=True)


def _span(loop: CamLoop, rate: float, during) -> tuple[int, int, float]:
    """(frames made, frames missed, grid slots) while `during()` runs, timed by camsim's own
    wfsim write times (not this process's clock, which a busy machine can preempt)."""
    s0, f0 = loop.status.snapshot(), loop.wfsim.read()
    during()
    s1, f1 = loop.status.snapshot(), loop.wfsim.read()
    made = s1["loop_count"] - s0["loop_count"]
    missed = s1["missed_frames"] - s0["missed_frames"]
    return made, missed, (f1.write_time_ns - f0.write_time_ns) * 1e-9 * rate


def _stall(loop: CamLoop, seconds: float) -> tuple[int, int, float]:
    """SIGSTOP camsim for `seconds`; return (frames made, frames missed, grid slots) over the span."""
    pid = runctl.loop_pids(loop.conf)["camsim"]

    def stop_and_go():
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)
        loop.frames(20)  # frames after the stall: the span ends on a fresh write

    return _span(loop, RATE, stop_and_go)


def test_every_grid_slot_is_made_or_counted_missed(tmp_path):
    with CamLoop(tmp_path) as loop:
        loop.frames(5)
        made, missed, slots = _stall(loop, 0.5)
        assert missed >= 0.4 * RATE, f"stopped 0.5 s, only {missed} missed"
        assert abs(made + missed - slots) <= 3, f"{made} made + {missed} missed != {slots:.1f}"


def test_camsim_follows_its_parameters(tmp_path):
    with CamLoop(tmp_path) as loop:
        lit = np.mean([f.mean() for f in loop.frames(5).values()])
        loop.params.set("source", False)
        wait_for(lambda: loop.wfsim.read().data.mean() < 0.5 * lit, 10, "dark frames after source off")
        dark = loop.conf.optics.detector.dark_e
        assert abs(np.mean([f.mean() for f in loop.frames(5).values()]) - dark) < 1.0  # the dark level, no light
        loop.params.set("source", True)
        loop.params.set("drift_days", 100.0)
        log = Path(loop.conf.loop.run_dir) / "logs" / "camsim.log"
        wait_for(lambda: "lantern drifted to 100.000 days" in log.read_text(), 10, "the drift to be applied")
        loop.params.set("rate_hz", 100.0)
        loop.frames(3)
        made, missed, slots = _span(loop, 100.0, lambda: loop.frames(10))
        assert abs(made + missed - slots) <= 3, f"at 100 Hz: {made} made + {missed} missed in {slots:.1f} slots"


def test_camsim_stops_cleanly_on_sigterm(tmp_path):
    with CamLoop(tmp_path) as loop:
        loop.frames(3)
        pid = runctl.loop_pids(loop.conf)["camsim"]
        os.kill(pid, signal.SIGTERM)
        wait_for(lambda: process_gone(pid), 30, "camsim to exit on SIGTERM")
        text = (Path(loop.conf.loop.run_dir) / "logs" / "camsim.log").read_text()
    assert text.rstrip().endswith("stopped"), f"camsim log ends: {text[-300:]}"
    assert "Traceback" not in text
