"""The dynamic experiment: the measured rejection transfer function against the appendix-B model."""

import numpy as np
import pytest

from rtc.control.tf import rejection
from rtc.exp import dynamic


def test_log_binned_zero_db_crossing_of_the_model_is_the_models_zero_db_frequency():
    f = np.linspace(0.05, 500, 20000)
    ratio = np.abs(rejection(f, 0.2, 0.99, 1e-3, 2.5e-3)) ** 2
    fb, rb = dynamic.log_bins(f, ratio, nbins=200)
    from rtc.control.tf import zero_db_frequency
    assert dynamic.zero_db_crossing(fb, rb) == pytest.approx(zero_db_frequency(0.2, 0.99, 1e-3, 2.5e-3), rel=0.03)


def test_a_ratio_that_never_reaches_one_has_no_zero_db_frequency():
    f = np.geomspace(0.1, 500, 50)
    assert np.isnan(dynamic.zero_db_crossing(f, np.full_like(f, 0.5)))


def test_without_a_latency_measurement_tau_comes_from_the_conf_and_says_so(tmp_path):
    from looptools import make_conf
    conf = make_conf(tmp_path)
    tau, src = dynamic.loop_latency(conf)
    assert tau == pytest.approx((conf.loop.readout_latency_frames + 0.5) / conf.loop.rate_hz)
    assert "conf" in src


@pytest.mark.slow
@pytest.mark.multiproc
@pytest.mark.timeout(1600)  # the first test to ask for it runs reproduce --quick
@pytest.mark.xdist_group("reproduce")  # under pytest -n, on the worker that ran it
def test_measured_zero_db_frequency_is_within_15_percent_of_the_model(reproduced):
    """On conf/dynamic.yaml's loop (reproduce --quick: gain 0.2, 20 s, 2048-frame segments)."""
    res = reproduced.result("dynamic", "dynamic")
    pg = res["per_gain"]["0.2"]
    assert pg["zero_db_hz"] == pytest.approx(pg["zero_db_hz_model"], rel=0.15)
    # the loop rejects the slow disturbance: at 1 Hz at least half the model's amplitude rejection
    assert pg["rejection_1hz_amplitude"] > 0.5 * pg["rejection_1hz_model_amplitude"]
    print(f"recorder filled {res['filled_frames']['open']} open-loop frames of {res['seconds'] * res['rate_hz']:.0f}")


def test_the_tau_fitted_to_a_zero_db_frequency_is_the_one_that_gives_it():
    from rtc.control.tf import zero_db_frequency
    f0 = zero_db_frequency(0.2, 0.99, 1e-3, 2.7e-3)
    assert dynamic.fit_tau(f0, 0.2, 0.99, 1e-3) == pytest.approx(2.7e-3, abs=1e-7)
    assert np.isnan(dynamic.fit_tau(float("nan"), 0.2, 0.99, 1e-3))


def test_on_an_integrating_camera_tau_is_the_measured_latency_not_the_sampling_cameras_model(tmp_path):
    import json

    from looptools import make_conf
    latency = {"latency_ms": 3.3, "model_tau_ms": 2.5}
    for camera, samples, key in (("mono", 1, "model_tau_ms"), ("band", 4, "latency_ms")):
        conf = make_conf(tmp_path / camera, overrides={"optics.camera": camera, "optics.exposure_samples": samples})
        path = tmp_path / camera / conf.loop.name / "exp" / "latency" / "latency.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(latency))
        assert dynamic.exposure_samples(conf) == samples
        tau, src = dynamic.loop_latency(conf)
        assert tau == pytest.approx(latency[key] * 1e-3) and key in src
