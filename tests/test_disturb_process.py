"""processes.disturb beside a private loop: one seeded step per camera frame, true coefficients, flat when off."""

import numpy as np
import pytest
from looptools import make_conf, running_loop, wait_for

import streams
from rtc import optics
from rtc.control.disturb import ModalDisturbance
from rtc.ops.record import record
from rtc.params import ParamBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(400)]

TC, AMP, NMODES = 20.0, 0.1, 4


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("disturb")
    conf = make_conf(tmp, overrides={"disturb.nmodes": NMODES, "disturb.modes": 3, "disturb.tc_frames": TC,
                                     "disturb.amplitude_rad": AMP})
    with running_loop(tmp, conf=conf, procs=("dmcomb", "camsim", "disturb")):
        pb = ParamBlock.open(conf.loop.name, "disturb")
        yield conf, pb
        pb.close()


@pytest.fixture(scope="module")
def basis(loop):
    conf, _ = loop
    return optics.modes.zernike(optics.load_model(conf), NMODES)


def test_the_disturbance_channel_is_the_modal_sum_of_the_coefficients_it_reports(loop, basis):
    conf, _ = loop
    recs = record(conf, ["distmodes", dm_channel(conf, 3)], frames=200)
    coeffs, chan = recs[f"{conf.loop.name}_distmodes"], recs[dm_channel(conf, 3)]
    by_src = {int(c): i for i, c in enumerate(chan.source_cnt)}
    matched = 0
    for i, c in enumerate(coeffs.source_cnt):
        j = by_src.get(int(c))
        if j is None:
            continue
        expected = np.tensordot(coeffs.data[i].astype(np.float64), basis.astype(np.float64), axes=1)
        np.testing.assert_allclose(chan.data[j], expected, rtol=1e-4, atol=1e-6)
        matched += 1
    assert matched > 150
    assert np.all(coeffs.data[:, 3] == 0)             # the 4th mode is not driven
    assert np.all(np.ptp(coeffs.data[:, :3], axis=0) > 0)


def test_each_camera_frame_advances_the_seeded_process_by_exactly_one_step(loop, basis):
    conf, pb = loop
    pb.set("restart", True)
    # taken once the process clears the flag: no frame of the old sequence is written after that
    wait_for(lambda: not pb.get("restart"), 30, "the restart to be taken")
    rec = record(conf, ["distmodes"], frames=400)[f"{conf.loop.name}_distmodes"]
    amp = np.zeros(NMODES)
    amp[:3] = AMP
    seq = _sequence(ModalDisturbance(basis, TC, amp, seed=conf.loop.seed), 20000)
    start = None
    for j in range(min(len(rec), 20)):  # a recorded step of the restarted process
        hits = np.nonzero(np.all(np.isclose(seq, rec.data[j], rtol=1e-6, atol=1e-9), axis=1))[0]
        if len(hits):
            start = (j, int(rec.source_cnt[j]) - int(hits[0]))
            break
    assert start is not None, "the restarted sequence never appeared in distmodes"
    j0, k0 = start
    idx = rec.source_cnt[j0:].astype(int) - k0
    assert idx.max() < len(seq)
    np.testing.assert_allclose(rec.data[j0:], seq[idx], rtol=1e-6, atol=1e-9)
    assert len(rec) - j0 > 300


def _sequence(dist, n):
    c = np.zeros((n, dist.n))
    surf = np.zeros(dist.shape, np.float32)
    for i in range(n):
        dist.step(c[i], surf)
    return c.astype(np.float32)


def test_switched_off_the_channel_is_flat_and_stopping_the_process_leaves_it_flat(loop):
    conf, pb = loop
    chan = streams.open(dm_channel(conf, 3))
    try:
        pb.set("on", False)
        wait_for(lambda: np.abs(chan.read().data).max() == 0, 10, "the channel to go flat")
        pb.set("on", True)
        wait_for(lambda: np.abs(chan.read().data).max() > 0, 10, "the disturbance to come back")
        pb.set("static", [0.2, 0, 0, 0])
        pb.set("amplitude", 0.0)
        model = optics.load_model(conf)
        wait_for(lambda: abs(model.phase_rms(chan.read().data) - 0.2) < 1e-3, 10, "a static 0.2 rad tilt")
        runctl.stop(conf, ("disturb",))
        wait_for(lambda: np.abs(chan.read().data).max() == 0, 10, "the channel flat after the stop")
    finally:
        chan.close()
