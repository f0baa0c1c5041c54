"""The loop on ImageStreamIO edges (conf/cacao.yaml, conf/cacao-hw.yaml) with a camera and a DM driver
that use the real libImageStreamIO (bench/isio_peer.c), in real processes."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from isio_tools import isio_lib, milk, peer  # noqa: F401 - fixtures
from looptools import TILT, ClosedLoop, make_conf, running_loop, wait_for, wait_processed

import streams
from rtc import config, edges
from rtc.control import static_residual
from rtc.exp.common import project
from rtc.params import StatusBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output
from streams import isio

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]


def isio_conf(tmp: Path, camera: dict, dm: bool = True) -> config.Section:
    """A private loop conf (tests/looptools.make_conf) with ImageStreamIO edges."""
    c = make_conf(Path(tmp))
    data = config.raw(c.path)
    data["camera"] = camera
    data["dm"] = {"isio": dm}
    Path(c.path).write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(c.path)


def _status(conf, proc: str) -> dict:
    st = StatusBlock.open(conf.loop.name, proc)
    try:
        return st.snapshot()
    finally:
        st.close()


def _procs(conf) -> tuple:
    return tuple(p for p in runctl.loop_procs(conf) if p != "gateway")


def test_the_shipped_confs_name_their_edges():
    sim, hw = config.load(config.PROJECT_ROOT / "conf" / "cacao.yaml"), config.load(config.PROJECT_ROOT / "conf" / "cacao-hw.yaml")
    assert edges.camera_isio(sim) == edges.camera_isio(hw) == "plcam"
    assert edges.runs_camsim(sim) and not edges.runs_camsim(hw)
    assert edges.dm_isio(sim) and edges.dm_isio(hw) and dm_output(sim) == "dm00disp"
    assert tuple(sim.optics.detector.shape) == (40, 40) and sim.optics.dm.actuators == 50


def test_cacao_hw_runs_on_a_library_camera_and_drives_a_library_dm(peer, tmp_path):
    conf = isio_conf(tmp_path, {"source": "isio", "simulate": False, "stream": "plcam"})
    dmname = dm_output(conf)
    stroke = conf.optics.dm.stroke_um
    with running_loop(tmp_path, procs=_procs(conf), conf=conf):
        snap = _status(conf, "wfsproc")  # no camera yet: wfsproc is up and says what it waits for
        assert snap["state"] == "waiting" and "plcam" in snap["reason"], snap
        n = 2000
        cam = peer.peer("camera", "plcam", "f32", 40, 40, n, 1000, 1, "signal")  # a 1 kHz camera driver
        peer.line(cam, "created")
        wait_for(lambda: _status(conf, "wfsproc")["state"] == "running", 120, "wfsproc on the camera")
        drv = peer.peer("dm", dmname, 10 ** 6, 20, stroke)  # woken by every write of the ImageStreamIO DM
        peer.line(drv, "ready")
        cam.send_signal(signal.SIGUSR1)  # frames from now on: wfsproc holds a semaphore and runs
        done = peer.result(cam, timeout=120)
        assert done["cnt0"] == n
        # counted by both sides: every camera frame processed or counted missed by wfsproc
        wait_for(lambda: (s := _status(conf, "wfsproc"))["loop_count"] + s["missed_frames"] >= n, 30,
                 "wfsproc to account for every camera frame")
        snap = _status(conf, "wfsproc")
        assert snap["loop_count"] + snap["missed_frames"] == n, snap
        print(f"camera frames {n}: processed {snap['loop_count']}, missed {snap['missed_frames']} (loaded machine)")

        # a CACAO tool offsets the DM through an ImageStreamIO channel: seen in the sum (loop open)
        peer.run("write", dm_channel(conf, 2), 0.05)
        with isio.open(dmname) as dm:
            wait_for(lambda: abs(float(dm.read()[0].mean()) - 0.05) < 1e-6, 10, "the offset in the ImageStreamIO DM")

        # a driver restart re-creates the camera stream: wfsproc follows it (the new camera writes
        # once wfsproc holds a semaphore of the new file, as a CACAO camera's readers would find it)
        before = _status(conf, "wfsproc")["loop_count"]
        peer.result(peer.peer("camera", "plcam", "f32", 40, 40, 300, 1000, 1, "sync"), timeout=120)
        wait_for(lambda: _status(conf, "wfsproc")["loop_count"] > before + 100, 30, "frames of the new camera stream")
        with isio.open(dmname) as dm:
            last = dm.cnt
    out = peer.result(drv, timeout=90)  # it ends 20 s after the last post
    # the DM driver was woken by its semaphore for the loop's DM writes (each camera frame makes one),
    # saw the last one, and every map it read was finite and within the stroke
    assert out["last_cnt0"] == last and out["frames"] > 0.5 * n, out
    assert out["bad"] == 0 and out["max_abs"] <= stroke
    files = set(peer.files())
    assert "plcam.im.shm" in files  # the camera driver's: never removed by the loop's stop
    assert not any(f.startswith(dmname) for f in files)  # the loop's own: removed


def mean_isio_map(name: str, frames: int, timeout: float) -> np.ndarray:
    """The mean of the next ``frames`` maps of ImageStreamIO stream ``name``, each woken by its semaphore."""
    with isio.open(name) as s, s.reader() as rd:
        buf, acc, n = np.empty(s.shape, np.float64), np.zeros(s.shape, np.float64), 0
        deadline = time.monotonic() + timeout
        while n < frames:
            assert time.monotonic() < deadline, f"{n} of {frames} frames of {name} in {timeout} s"
            if rd.wait(1.0) is isio.OK:
                s.read_into(buf)
                acc += buf
                n += 1
    return acc / n


def test_cacao_closes_on_a_static_tilt_to_the_integrators_residual(milk, tmp_path):
    conf = make_conf(tmp_path, base=config.PROJECT_ROOT / "conf" / "cacao.yaml")  # private names and $MILK_SHM_DIR
    assert edges.camera_isio(conf) == "plcam" and edges.runs_camsim(conf) and edges.dm_isio(conf)
    with running_loop(tmp_path, procs=_procs(conf), conf=conf):
        loop = ClosedLoop(conf)  # calibrated, a static tilt on channel 02, the loop closed and converging
        try:
            cal, model = loop.cal, loop.model
            with streams.open(dm_channel(conf, 2)) as ch2:
                a = project(ch2.read().data, cal.dmmodes)  # the aberration in the control modes
            gain, leak = float(loop.ctrl.get("gain")), float(loop.ctrl.get("leak"))
            # the integrator's fixed point on the loop's own control matrix and interaction matrix
            predicted = model.phase_rms(np.tensordot(static_residual(gain, leak, cal.cmat, cal.rm, a), cal.dmmodes, 1))
            wait_processed(conf, "ctrl", 500)  # settled: the residual decays by (1 - l + g) a frame
            with isio.open("plcam") as cam:
                k0 = cam.cnt
                dm = mean_isio_map(dm_output(conf), 500, 30)  # the map the DM driver sees, noise averaged out
                assert cam.cnt > k0 + 400  # the ImageStreamIO camera drove those frames
            measured = model.phase_rms(dm)
            print(f"static tilt {TILT} rad: residual {measured:.5f} rad, the integrator's {predicted:.5f} rad")
            assert measured == pytest.approx(predicted, rel=0.1)
            assert np.all(np.isfinite(dm)) and np.abs(dm).max() <= conf.optics.dm.stroke_um
        finally:
            loop.close()
    assert not list(milk.dir.iterdir())  # every ImageStreamIO stream was the loop's: all removed
