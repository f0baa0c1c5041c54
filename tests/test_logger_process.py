"""processes.logger beside a private loop: a recording on request, frames that line up with their sources."""

import numpy as np
import pytest
from looptools import make_conf, running_loop, wait_for

from rtc import optics
from rtc.frame.wfs import Photometry
from rtc.ops.record import load
from rtc.params import ParamBlock, StatusBlock

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(400)]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("logger")
    conf = make_conf(tmp, overrides={"logger.streams": ["wfsim", "wfssig"], "logger.seconds": 1.0})
    with running_loop(tmp, conf=conf, procs=("dmcomb", "camsim", "wfsproc", "logger")):
        pb = ParamBlock.open(conf.loop.name, "logger")
        st = StatusBlock.open(conf.loop.name, "logger")
        yield conf, pb, st
        pb.close()
        st.close()


def _folders(conf):
    root = conf.loop.run_dir / "rec"
    return sorted(p for p in root.iterdir() if (p / "meta.json").exists()) if root.exists() else []


def test_a_requested_recording_holds_wfs_signals_that_are_the_photometry_of_the_recorded_frames(loop):
    conf, pb, st = loop
    n0 = pb.get("recordings")
    pb.set("record", True)
    wait_for(lambda: pb.get("recordings") == n0 + 1 and not pb.get("record"), 60, "the recording to end")
    recs = load(_folders(conf)[-1])
    im, sig = recs[f"{conf.loop.name}_wfsim"], recs[f"{conf.loop.name}_wfssig"]
    span = (sig.write_time_ns[-1] - sig.write_time_ns[0]) * 1e-9
    assert 0.5 < span <= 1.0
    # the logged streams have history rings (logger.history): every frame wfsproc wrote is there
    np.testing.assert_array_equal(np.diff(sig.cnt), 1)
    np.testing.assert_array_equal(np.diff(im.cnt), 1)
    assert st.snapshot()["extra"]["last_gaps"] == 0
    # each wfssig row is wfsproc's photometry of the wfsim frame its source stamp names
    phot = Photometry(optics.spot_masks(conf))
    frame_of = {int(c): i for i, c in enumerate(im.cnt)}
    zeros_dark = np.zeros(im.data.shape[1:], np.float32)
    out = np.zeros(19, np.float32)
    checked = 0
    for j, c in enumerate(sig.source_cnt):
        i = frame_of.get(int(c))
        if i is None:
            continue
        phot.compute_into(np.array(im.data[i]), zeros_dark, np.zeros(19, np.float32), out)
        np.testing.assert_allclose(sig.data[j], out, rtol=1e-5, atol=1e-7)
        checked += 1
    assert checked > 0.8 * len(sig)


def test_setting_record_false_ends_a_recording_early_and_keeps_what_was_taken(loop):
    conf, pb, st = loop
    n0 = pb.get("recordings")
    pb.set("seconds", 120.0)
    pb.set("record", True)
    wait_for(lambda: st.snapshot()["extra"]["recording"] == 1, 30, "the recording to start")
    pb.set("record", False)
    wait_for(lambda: pb.get("recordings") == n0 + 1, 30, "the recording to end early")
    pb.set("seconds", 1.0)
    sig = load(_folders(conf)[-1])[f"{conf.loop.name}_wfssig"]
    assert 0 < len(sig) and (sig.write_time_ns[-1] - sig.write_time_ns[0]) * 1e-9 < 60
