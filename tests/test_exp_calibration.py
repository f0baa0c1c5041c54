"""Which calibration an experiment runs on: measured by default, refused without one, synthetic only when asked and labelled."""

import numpy as np
import pytest
from looptools import make_conf

import streams
from rtc import cli, optics
from rtc.calib import products
from rtc.calib.products import Calibration, write_products
from rtc.exp.common import ExperimentError, calibration_fields, load_calibration, save_figure
from rtc.runtime.proc import stream_name


@pytest.fixture
def conf(tmp_path):
    """A private LWE conf; the calibration streams a load creates are removed after the test."""
    c = make_conf(tmp_path, overrides={"control.basis": "lwe", "control.nmodes": 12})
    yield c
    for short in (*products.STREAMS.values(), products.CALGEN):
        streams.remove(stream_name(c, short), missing_ok=True)


@pytest.fixture(scope="module")
def model():
    from rtc.config import load

    return optics.load_model(load(), build=True)


def _measured(conf, with_rm: bool) -> Calibration:
    want = products.expected_shapes(conf)
    cal = Calibration(**{k: np.full(s, 0.01, np.float32) for k, s in want.items()}, meta={"kind": "measured"})
    if with_rm:
        cal.rm = np.full((19, conf.control.nmodes), 0.1, np.float32)
    return cal


def test_rtc_exp_lwe_without_a_measured_calibration_refuses_and_says_what_to_do(conf, capsys):
    # the fault: it fell back to the model and reported the model's sensed-mode count as the loop's
    code = cli.main(["exp", "lwe", "--conf", str(conf.path), "--quick"])
    err = capsys.readouterr().err
    assert code != 0
    assert "no measured calibration" in err and str(conf.loop.calib_dir) in err
    assert "rtc calib all" in err and "--calib synthetic" in err


def test_a_stored_synthetic_calibration_is_not_taken_for_a_measured_one(conf, model):
    from rtc.calib.synthetic import synthetic_calibration

    write_products(conf, synthetic_calibration(conf, model))
    with pytest.raises(ExperimentError, match="control matrix is synthetic"):
        load_calibration(conf, model)


def test_an_lwe_calibration_without_its_response_matrix_is_refused_naming_the_file(conf, model):
    write_products(conf, _measured(conf, with_rm=False))
    with pytest.raises(ExperimentError, match=r"no rm\.fits"):
        load_calibration(conf, model, need=("cmat", "dmmodes", "rm"))


def test_a_stored_measured_calibration_is_loaded_and_labelled_measured(conf, model):
    write_products(conf, _measured(conf, with_rm=True))
    cal = load_calibration(conf, model)
    f = calibration_fields(cal)
    assert f["calibration"] == "measured" and f["calibration_source"] == str(conf.loop.calib_dir)
    assert f["calibration_generation"] == products.current(conf)[0].gen
    assert "MEASURED" in f["calibration_label"]


def test_a_synthetic_run_says_so_in_its_json_fields_and_on_its_figure(conf, model, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal = load_calibration(conf, model, "synthetic")
    res = calibration_fields(cal)
    assert res["calibration"] == "synthetic" and "model" in res["calibration_source"]
    fig, _ = plt.subplots()
    save_figure(fig, tmp_path / "x.png", res)
    texts = [t.get_text() for t in fig.texts]
    plt.close(fig)
    assert any("SYNTHETIC" in t and "not a measurement" in t for t in texts), texts
    assert (tmp_path / "x.png").stat().st_size > 0
