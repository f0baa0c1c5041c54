"""processes.psfcam beside a private loop: the focal-plane image of the DM and its Strehl ratio."""

import numpy as np
import pytest
from looptools import make_conf, running_loop, wait_for

import streams
from rtc import optics
from rtc.control.inject import modal_surface, write_channel
from rtc.params import StatusBlock
from rtc.runtime.proc import dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(400)]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("psfcam")
    conf = make_conf(tmp)
    with running_loop(tmp, conf=conf, procs=("dmcomb", "psfcam")):
        st = StatusBlock.open(conf.loop.name, "psfcam")
        yield conf, st, optics.load_model(conf)
        st.close()


def _settled(st, model, dm, target):
    """The psfcam status once it reports the DM's current residual."""
    def ok():
        snap = st.snapshot()["extra"]
        return snap if abs(snap["residual_rad"] - target) < 1e-4 else None
    return wait_for(ok, 30, f"psfcam to see a residual of {target:.3f} rad")


def test_a_flat_dm_gives_the_diffraction_limited_psf_and_strehl_1(loop):
    conf, st, model = loop
    write_channel(conf, 2, np.zeros(model.dm_shape, np.float32))
    snap = _settled(st, model, None, 0.0)
    assert snap["strehl"] == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("noll, rms", [(4, 0.2), (5, 0.3)])
def test_the_strehl_ratio_of_a_small_aberration_follows_marechal(loop, noll, rms):
    conf, st, model = loop
    zern = optics.modes.zernike(model, noll - 1)
    write_channel(conf, 2, modal_surface(zern, {noll: rms}, first_index=2))
    snap = _settled(st, model, None, model.phase_rms(modal_surface(zern, {noll: rms}, first_index=2)))
    # Marechal: S ~ exp(-sigma^2) for a small phase RMS sigma (an independent, analytic answer)
    assert snap["strehl"] == pytest.approx(np.exp(-rms**2), rel=0.01)
    img_s = streams.open(stream_name(conf, "psfim"))
    dm = streams.open(dm_output(conf))
    try:
        img = img_s.read().data
        assert img.shape == tuple(conf.psfcam.shape)
        assert img.max() == pytest.approx(snap["strehl"], rel=1e-6)
        np.testing.assert_allclose(img, model.psf(dm.read().data), rtol=1e-4, atol=1e-7)
    finally:
        img_s.close()
        dm.close()
        write_channel(conf, 2, np.zeros(model.dm_shape, np.float32))
