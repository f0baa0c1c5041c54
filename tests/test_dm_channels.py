"""The DM's channels as milk's DMcomb has them (conf dm.channels, 12 by default) and a flat loaded into
channel 00 from a FITS file (conf dm.flat), refused when it is wrong."""

from __future__ import annotations

import numpy as np
import pytest
from looptools import make_conf, running_loop, wait_for

import streams
from rtc import config
from rtc.errors import RTCError
from rtc.frame.flat import load_flat
from rtc.runtime.proc import dm_channel, dm_output, nchannels


def _flat_conf(tmp_path, flat: np.ndarray | None, **dm):
    from astropy.io import fits
    over = {f"dm.{k}": v for k, v in dm.items()}
    if flat is not None:
        fits.PrimaryHDU(flat).writeto(tmp_path / "flat.fits", overwrite=True)
        over["dm.flat"] = str(tmp_path / "flat.fits")
    return make_conf(tmp_path, overrides=over)


def test_the_dm_has_12_channels_by_default_and_as_many_as_the_conf_says(tmp_path):
    conf = config.load()
    assert nchannels(conf) == 12 and dm_channel(conf, 11).endswith("disp11")
    with pytest.raises(ValueError, match=r"channels are 0..11 \(conf dm.channels\)"):
        dm_channel(conf, 12)
    eight = make_conf(tmp_path, overrides={"dm.channels": 8})
    assert nchannels(eight) == 8
    with pytest.raises(ValueError, match="channels are 0..7"):
        dm_channel(eight, 8)


def _ramp(n, peak):
    return np.linspace(-peak, peak, n * n).reshape(n, n)


@pytest.mark.parametrize("fault, make, match", [
    ("shape", lambda n, s: np.zeros((n, n + 1)), r"shape \(50, 51\); the DM's is \(50, 50\)"),
    ("non-finite", lambda n, s: np.where(np.eye(n) > 0, np.nan, 0.0), r"50 non-finite values \(the first at \[0, 0\]"),
    ("stroke", lambda n, s: _ramp(n, 1.5 * s), r"beyond the stroke"),
])
def test_a_bad_flat_is_refused_naming_the_file_and_the_fault(tmp_path, fault, make, match):
    conf = make_conf(tmp_path)
    n, s = conf.optics.dm.actuators, conf.optics.dm.stroke_um
    bad = _flat_conf(tmp_path, make(n, s))
    with pytest.raises(RTCError, match=rf"dm.flat: .*flat.fits: .*{match}"):
        load_flat(bad)


def test_a_missing_flat_is_refused(tmp_path):
    conf = make_conf(tmp_path, overrides={"dm.flat": str(tmp_path / "nope.fits")})
    with pytest.raises(RTCError, match="dm.flat: .*nope.fits: cannot read it as FITS"):
        load_flat(conf)


@pytest.mark.multiproc
@pytest.mark.slow
def test_dmcomb_loads_the_flat_into_channel_00_and_sums_all_12_channels(tmp_path):
    probe = make_conf(tmp_path)
    n, s = probe.optics.dm.actuators, probe.optics.dm.stroke_um
    flat = _ramp(n, 0.5 * s).astype(np.float32)
    conf = _flat_conf(tmp_path, flat)
    with running_loop(tmp_path, procs=("dmcomb",), conf=conf):
        with streams.open(dm_channel(conf, 0)) as ch0, streams.open(dm_output(conf)) as dm:
            assert np.array_equal(ch0.read().data, flat)  # written before dmcomb said it runs
            wait_for(lambda: np.allclose(dm.read().data, flat), 30, "the flat in the DM")
            with streams.open(dm_channel(conf, 11)) as ch11:  # the last of DMcomb's 12: summed too
                ch11.write(np.full((n, n), 0.01, np.float32))
                ch11.release()
            wait_for(lambda: np.allclose(dm.read().data, flat + np.float32(0.01)), 30, "channel 11 in the sum")
