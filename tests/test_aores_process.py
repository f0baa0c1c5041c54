"""processes.aores beside a private camera: one seeded residual step per camera frame on {loop}_pupphase."""

import numpy as np
import pytest
from looptools import make_conf, running_loop, wait_for, wait_written

import streams
from rtc import optics
from rtc.atmo import AOResidual, params_from_conf
from rtc.ops.record import record
from rtc.params import ParamBlock, StatusBlock

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(600)]

SMALL = {"r0_m": 0.2, "L0_m": 10.0, "heights_m": [500.0, 4000.0], "cn2_weights": [0.6, 0.4],
         "wind_mps": [10.0, 20.0], "wind_deg": [0.0, 90.0], "ncpa_modes": 4, "ncpa_rms_nm": 20.0,
         "screen_length_px": 1024, "screen_width_px": 128}


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("aores")
    conf = make_conf(tmp, overrides={"aores": SMALL})
    with running_loop(tmp, conf=conf, procs=("dmcomb", "camsim", "aores")):
        pb = ParamBlock.open(conf.loop.name, "aores")
        yield conf, pb
        pb.close()


def test_each_camera_frame_gets_the_next_seeded_step(loop):
    conf, pb = loop
    model = optics.load_model(conf)
    gen = AOResidual(params_from_conf(conf), model.amplitude, conf.optics.pupil_diameter_m, model.wavelength_um,
                     conf.loop.rate_hz, conf.loop.seed)
    seq = gen.run(3000)
    pb.set("restart", True)
    # taken once the process clears the flag: no frame of the old sequence is written after that
    wait_for(lambda: not pb.get("restart"), 30, "the restart to be taken")
    rec = record(conf, ["pupphase"], frames=300)[f"{conf.loop.name}_pupphase"]
    assert rec.data.shape[1:] == (conf.optics.pupil_samples,) * 2 and rec.data.dtype == np.float32
    got = rec.data.reshape(len(rec), -1)[:, gen.index]
    start = None
    for j in range(min(len(rec), 30)):  # a recorded step of the restarted sequence
        hits = np.nonzero(np.all(got[j] == seq, axis=1))[0]
        if len(hits):
            start = (j, int(rec.source_cnt[j]) - int(hits[0]))
            break
    assert start is not None, "the restarted sequence never appeared in pupphase"
    j0, k0 = start
    idx = rec.source_cnt[j0:].astype(int) - k0
    assert idx.max() < len(seq)
    np.testing.assert_array_equal(got[j0:], seq[idx])       # frame k0 + n is step n, even across missed frames
    assert len(rec) - j0 > 250
    outside = np.ones(rec.data.shape[1] * rec.data.shape[2], bool)
    outside[gen.index] = False
    assert np.all(rec.data.reshape(len(rec), -1)[:, outside] == 0)


def test_status_reports_the_strehl_and_off_writes_zeros(loop):
    conf, pb = loop
    st = StatusBlock.open(conf.loop.name, "aores")
    out = streams.open(f"{conf.loop.name}_pupphase")
    try:
        snap = wait_for(lambda: (s := st.snapshot()["extra"]).get("strehl") and s, 20.0, "aores strehl in status")
        assert 0.5 < snap["strehl"] <= 1.0 and 0.5 < snap["expected_strehl"] <= 1.0, snap
        assert abs(snap["strehl"] - snap["expected_strehl"]) < 0.1, snap
        pb.set("on", False)
        wait_for(lambda: not np.any(out.read().data), 10.0, "a zero pupil phase after on = false")
        cnt = out.cnt
        with streams.open(f"{conf.loop.name}_wfsim") as cam:
            wait_written(cam, 100)  # 100 camera frames: aores, paced by them, had its chances
        assert out.cnt == cnt  # held: nothing more written
    finally:
        pb.set("on", True)
        out.close()
        st.close()
