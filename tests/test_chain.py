"""The chain wfsproc -> mvm -> ctrl -> dmcomb as real processes: every output of every frame equal to
a plain-numpy reference of the chain, exact missed-frame counts, gaps and re-created inputs
handled, clean stop on SIGTERM.

The test plays the camera: it owns ``{loop}_wfsim`` and feeds seeded frames one at a time,
waiting for the DM output derived from each, so every process sees each frame exactly once.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from looptools import make_conf, process_gone, running_loop, wait_for

import streams
from rtc import optics
from rtc.calib.products import Calibration, load_into_loop
from rtc.config import controlled_modes, wfs_signals
from rtc.fast.warm import warm
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]

PROCS = ("wfsproc", "mvm", "ctrl", "dmcomb")
NFRAMES = 25


class Camera:
    """The test's stand-in for camsim: writes frames to wfsim and waits for their DM map."""

    def __init__(self, conf):
        self.conf = conf
        self.shape = tuple(conf.optics.detector.shape)
        self.wfsim = streams.create(stream_name(conf, "wfsim"), self.shape, np.float32)
        self.rng = np.random.default_rng(7)

    def attach(self):
        """Open the outputs (once the loop runs) and load a seeded calibration."""
        c = self.conf
        n = controlled_modes(c)
        na = c.optics.dm.actuators
        self.outs = {k: streams.open(name) for k, name in (
            ("wfssig", stream_name(c, "wfssig")), ("modeval", stream_name(c, "modeval")),
            ("modecmd", stream_name(c, "modecmd")), ("dm01", dm_channel(c, 1)), ("dm", dm_output(c)))}
        self.dm_reader = streams.Reader(self.outs["dm"])
        m = wfs_signals(c)
        rng = np.random.default_rng(11)
        self.cmat = rng.normal(0, 0.5, (n, m)).astype(np.float32)
        self.dmmodes = rng.normal(0, 0.1, (n, na, na)).astype(np.float32)
        self.ref = np.full(m, 1 / m, np.float32)
        load_into_loop(c, Calibration(ref=self.ref, cmat=self.cmat, dmmodes=self.dmmodes,
                                      meta={"kind": "synthetic"}))
        ParamBlock.open(c.loop.name, "ctrl").set("loop", True)

    def frame(self, settle: bool = True) -> int:
        self.last = self.rng.uniform(0, 100, self.shape).astype(np.float32)
        k = self.wfsim.write(self.last)
        if settle:
            self.wait_dm(k)
        return k

    def wait_dm(self, k: int, timeout: float = 20.0) -> None:
        """Until dm{NN}disp holds the map derived from wfsim frame k (source count *and* time:
        dmcomb's first write, of its own, also has source count 1)."""
        t = self.wfsim.write_time_ns
        deadline = time.monotonic() + timeout
        dm = self.outs["dm"]
        while dm.source_cnt != k or dm.source_time_ns != t:
            assert time.monotonic() < deadline, f"no DM map for frame {k} within {timeout} s"
            self.dm_reader.wait(0.2)

    def record(self) -> dict:
        return {k: s.read().data.copy() for k, s in self.outs.items()}

    def close(self):
        if hasattr(self, "dm_reader"):
            self.dm_reader.close()
            for s in self.outs.values():
                s.close()
        self.wfsim.close()


def _run(tmp: Path, body):
    """Run ``body(conf, camera)`` on a private loop of PROCS fed by the test's camera."""
    tmp.mkdir(parents=True, exist_ok=True)
    conf = make_conf(tmp)
    cam = None
    try:
        # dmcomb first: the first start of a loop clears its leftovers, which would take wfsim too
        with running_loop(tmp, procs=("dmcomb",), conf=conf):
            cam = Camera(conf)
            runctl.start(conf, PROCS[:-1], timeout=300.0)
            cam.attach()
            return body(conf, cam)
    finally:
        if cam is not None:
            name = cam.wfsim.name
            cam.close()
            try:
                streams.remove(name)
            except streams.StreamError:
                pass  # the loop's stop already removed it


@pytest.fixture(scope="module", autouse=True)
def compiled(tmp_path_factory):
    """Fill numba's cache first: four processes compiling at once on two cores take minutes."""
    warm(make_conf(tmp_path_factory.mktemp("warm")))


def _feed(conf, cam) -> list[tuple[np.ndarray, dict]]:
    return [(cam.frame(), (cam.last, cam.record()))[1] for _ in range(NFRAMES)]


def _reference(conf, cam, frames):
    """The chain's outputs for each frame, in plain numpy: photometry, matrix product, integrator, sum."""
    masks = optics.spot_masks(conf).astype(np.float64)
    masks = np.where(masks > 1e-3 * masks.max(axis=(1, 2), keepdims=True), masks, 0.0)  # wfsproc's sparse masks
    gain, leak, stroke = conf.control.gain, conf.control.leak, conf.optics.dm.stroke_um
    cmd = np.zeros(controlled_modes(conf))
    for frame in frames:
        flux = np.tensordot(masks, frame.astype(np.float64), axes=2)
        sig = flux / flux.sum() - cam.ref
        modeval = cam.cmat.astype(np.float64) @ sig.astype(np.float32)
        cmd = leak * cmd - gain * modeval.astype(np.float32)
        dm01 = np.clip(np.tensordot(cmd, cam.dmmodes.astype(np.float64), axes=1), -stroke, stroke)
        yield {"wfssig": sig, "modeval": modeval, "modecmd": cmd, "dm01": dm01, "dm": dm01}


def _feed_and_compare(conf, cam):
    fed = _feed(conf, cam)
    assert np.ptp(np.array([r["dm"] for _, r in fed])) > 0  # the loop moved: the comparison can fail
    for k, ((_, got), want) in enumerate(zip(fed, _reference(conf, cam, [f for f, _ in fed]))):
        for name, value in want.items():
            np.testing.assert_allclose(got[name].reshape(value.shape), value, rtol=1e-4, atol=1e-6,
                                       err_msg=f"frame {k + 1}: {name}")


def test_every_output_of_every_frame_is_the_numpy_reference_of_the_chain(tmp_path):
    _run(tmp_path, _feed_and_compare)


def _accounted(st, k: int) -> dict:
    """wfsproc's status once it has counted camera frames 1..k, each processed or missed (it ticks
    after its post, so the DM map of frame k can come before the count)."""
    return wait_for(lambda: (s := st.snapshot())["loop_count"] + s["missed_frames"] >= k and s, 20,
                    f"wfsproc to count frame {k}")


def _stall_and_resume(conf, cam):
    k0 = cam.frame()
    pid = runctl.loop_pids(conf)["wfsproc"]
    st = StatusBlock.open(conf.loop.name, "wfsproc")
    before = _accounted(st, k0)
    os.kill(pid, signal.SIGSTOP)
    try:
        for _ in range(5):
            k = cam.frame(settle=False)
    finally:
        os.kill(pid, signal.SIGCONT)
    cam.wait_dm(k)
    after = _accounted(st, k)
    return after["loop_count"] - before["loop_count"], after["missed_frames"] - before["missed_frames"]


def test_frames_overwritten_while_wfsproc_is_stopped_count_as_missed_exactly(tmp_path):
    done, missed = _run(tmp_path, _stall_and_resume)
    assert (done, missed) == (1, 4), f"processed {done}, missed {missed}"


def _gap_then_back(conf, cam):
    cam.frame()
    st = StatusBlock.open(conf.loop.name, "wfsproc")
    wait_for(lambda: st.snapshot()["state"] == "waiting", 10, "wfsproc to report the gap")
    reason = st.snapshot()["reason"]
    cam.frame()
    wait_for(lambda: st.snapshot()["state"] == "running", 10, "wfsproc to report frames are back")
    # re-created input: the camera replaces its stream; wfsproc re-attaches and goes on
    old = cam.wfsim
    cam.wfsim = streams.create(old.name, cam.shape, np.float32)
    old.close()
    k = cam.frame()
    # running again (polled: a stall of this test past wfsproc's input timeout shows it waiting)
    return reason, k, wait_for(lambda: (s := st.snapshot())["state"] == "running" and s, 10, "wfsproc running")


def test_a_gap_is_reported_and_a_re_created_input_followed(tmp_path):
    reason, k, snap = _run(tmp_path, _gap_then_back)
    assert "no input frame" in reason
    assert k == 1 and snap["state"] == "running"  # frame 1 of the new segment reached the DM


def _sigterm(conf, cam):
    cam.frame()
    pids = runctl.loop_pids(conf)
    for proc in PROCS:
        os.kill(pids[proc], signal.SIGTERM)
    for proc in PROCS:
        pid = pids[proc]
        wait_for(lambda pid=pid: process_gone(pid), 30, f"{proc} to exit on SIGTERM")
    logs = {p: (Path(conf.loop.run_dir) / "logs" / f"{p}.log").read_text() for p in PROCS}
    return logs


def test_every_process_stops_cleanly_on_sigterm(tmp_path):
    logs = _run(tmp_path, _sigterm)
    for proc, text in logs.items():
        assert text.rstrip().endswith("stopped"), f"{proc} log ends: {text[-300:]}"
        assert "ignored SIGTERM" not in text and "Traceback" not in text
