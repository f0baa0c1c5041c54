"""camsim with the band camera (optics.camera: band, 4 DM samples per exposure), a real process:
its frames, noise and extra pupil phase included, are the in-process `BandCamera`'s bit for bit.

dmcomb sums a seeded DM surface and the test writes a seeded ``{loop}_pupphase`` before camsim
starts, so every exposure holds one DM state and one pupil phase; the in-process camera, from the
same seed, renders the same frames in the same order (its noise state advances by one frame each).
"""

from __future__ import annotations

import numpy as np
import pytest
from looptools import make_conf, wait_for

import streams
from processes import camsim, dmcomb
from rtc import optics
from rtc.optics import broadband
from rtc.optics.bandkernel import BandCamera
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(900)]

NFRAMES = 4


def test_camsim_renders_the_in_process_band_cameras_frames(tmp_path):
    conf = make_conf(tmp_path, overrides={"optics.camera": "band", "optics.exposure_samples": 4,
                                          "loop.rate_hz": 200.0, "logger.streams": ["wfsim"],
                                          "logger.history": 1000})
    model = optics.load_model(conf)
    band = broadband.load_band(conf, build=True, mono=model)  # camsim loads it from the cache
    for proc in (dmcomb, camsim):  # fill numba's cache first (a compile in a starting process can overrun its wait)
        proc.warm(conf)
    rng = np.random.default_rng(11)
    surface = (0.05 * rng.standard_normal(model.dm_shape)).astype(np.float32)
    cam = BandCamera(band, conf)
    pup = (0.3 * rng.standard_normal(cam.camera.phase.shape)).astype(np.float32)
    pupphase = wfsim = None
    try:
        runctl.start(conf, ("dmcomb",), timeout=300.0)
        ch = streams.open(dm_channel(conf, 0))
        ch.write(surface)
        ch.close()
        dm = streams.open(dm_output(conf))
        wait_for(lambda: np.array_equal(dm.read().data, surface), 10, "dmcomb to sum the seeded surface")
        dm.close()
        pupphase = streams.create(stream_name(conf, "pupphase"), pup.shape, np.float32)
        pupphase.write(pup)
        runctl.start(conf, ("camsim",), timeout=300.0)
        wfsim = streams.open(stream_name(conf, "wfsim"))
        wait_for(lambda: wfsim.cnt >= NFRAMES, 30, f"camsim to make {NFRAMES} frames")
        got = np.empty((NFRAMES, *wfsim.shape), wfsim.dtype)
        h = wfsim.read_history(0, got)
        assert h.first == 1 and h.count == NFRAMES
    finally:
        if wfsim is not None:
            wfsim.close()
        runctl.stop(conf, quiet=True)
        if pupphase is not None:
            pupphase.close()
            streams.remove(stream_name(conf, "pupphase"), missing_ok=True)
    assert cam.symmetric and cam.noise
    want = np.empty(cam.shape, cam.dtype)
    for i in range(NFRAMES):
        cam.render(surface, want, pup=pup)
        np.testing.assert_array_equal(got[i], want, err_msg=f"frame {i + 1}")
    with_pup = cam.spot_flux.copy()
    cam.render(surface, want)
    assert np.abs(cam.spot_flux - with_pup).max() > 0.01 * with_pup.max()  # the pupil phase is in the frames
