"""The static scan: correction fraction, stable range and cross-talk, on a real loop and on made-up points."""

import numpy as np
import pytest
from looptools import make_conf, running_loop

from rtc import config, optics
from rtc.exp import static
from rtc.exp.common import expected_fraction, project


def _point(noll, amp, corr, tripped=False, nmodes=5):
    mean = np.zeros(nmodes)
    mean[noll - 2] = corr
    return {"noll": noll, "amp": amp, "mean": mean, "std": np.zeros(nmodes), "tripped": tripped}


def test_analysis_finds_the_fraction_and_cuts_the_stable_range_at_the_first_bad_point():
    f = expected_fraction(0.2, 0.99)
    amps = [-1.0, -0.5, -0.25, 0.25, 0.5, 1.0, 1.5]
    pts = [_point(2, a, 0.9 * a) for a in amps[:-2]]
    pts.append(_point(2, 1.0, -0.3))                 # converged to the wrong point: off the line
    pts.append(_point(2, 1.5, 1.4, tripped=True))    # watchdog
    res = {"expected_fraction": f, "modes": [2], "points": pts}
    out = static.analyse(res)["per_mode"]["2"]
    assert out["fraction"] == pytest.approx(0.9)
    assert out["stable_range_rad"] == [-1.0, 0.5]
    assert out["unstable_amplitudes"] == [1.0, 1.5]


def test_analysis_measures_cross_talk_into_the_pair_mode():
    pts = []
    for a in (-0.4, -0.2, 0.2, 0.4):
        p = _point(5, a, 0.95 * a)
        p["mean"][4] = 0.1 * a                       # 10% leaks into Z6
        pts.append(p)
    out = static.analyse({"expected_fraction": 0.95, "modes": [5], "points": pts})["per_mode"]["5"]
    assert out["crosstalk_into"] == 6 and out["crosstalk"] == pytest.approx(0.1)


def test_analysis_judges_each_mode_against_its_own_fixed_point():
    pts = [_point(5, a, 0.61 * a) for a in (-1.0, -0.5, 0.5, 1.0)]  # SVD modes keep ~64% of this astigmatism
    res = {"expected_fraction": expected_fraction(0.2, 0.99), "modes": [5], "points": pts}
    assert static.analyse(res)["per_mode"]["5"]["unstable_amplitudes"] == [-1.0, 1.0]  # against 0.952: off the line
    res["expected"] = {"5": {"fraction": 0.614, "crosstalk": -0.048}}
    out = static.analyse(res)["per_mode"]["5"]
    assert out["stable_range_rad"] == [-1.0, 1.0] and out["unstable_amplitudes"] == []
    assert out["expected_fraction"] == 0.614 and out["expected_crosstalk"] == -0.048


def test_on_svd_control_modes_the_scan_reads_a_static_tilt_as_the_loop_corrects_it(tmp_path):
    """conf/dynamic.yaml (12 SVD modes of 20 Zernikes): the loop's correction of a static tilt, found
    in-process by running the leaky integrator on the model's optics, is read by the scan's basis as
    the fixed point on the loop's matrices says, not folded into Z3 (a 5-Zernike fit read -0.22 into
    Z2 and +0.82 into Z3)."""
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.control import integrate
    from rtc.control.inject import modal_surface

    conf = make_conf(tmp_path, base=config.PROJECT_ROOT / "conf" / "dynamic.yaml")
    assert conf.control.svd_modes == 12 and conf.control.nmodes == 20
    model = optics.load_model(conf, build=True)
    cal = synthetic_calibration(conf, model)
    basis = static.reading_basis(conf, model, (2,))
    gain, leak, amp = conf.control.gain, conf.control.leak, 0.3
    inject = modal_surface(basis, {2: amp}, first_index=2)

    def signal(surface):  # the sensor: normalised port fluxes minus the flat reference (wfsproc's)
        p = model.ports(surface.astype(np.float32))
        return p / p.sum() - cal.ref

    cmd, ones = np.zeros(len(cal.dmmodes)), np.ones(len(cal.dmmodes))
    dmmodes = cal.dmmodes.astype(np.float64)
    for _ in range(80):  # the loop settles by l - g = 0.79 a frame
        integrate(cmd, cal.cmat @ signal(inject + np.tensordot(cmd, dmmodes, 1)), gain, leak, ones, ones)
    read = -project(np.tensordot(cmd, dmmodes, 1), basis) / amp  # the scan's reading, sign flipped
    exp = static.expected_static(gain, leak, cal, basis, (2,))["2"]
    assert 0.8 < exp["fraction"] < expected_fraction(gain, leak)  # tilt is ~90% in the kept modes' span
    assert read[0] == pytest.approx(exp["fraction"], abs=0.01)
    assert read[1] == pytest.approx(exp["crosstalk"], abs=0.01) and abs(read[1]) < 0.05


@pytest.mark.multiproc
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_loop_corrects_static_tilt_by_the_fraction_and_the_nonlinear_reconstructor_goes_further(tmp_path):
    amps = static.QUICK_AMPLITUDES + (static.QUICK_BEYOND,)
    quick = dict(modes=(2,), amplitudes=amps, settle_s=0.4, samples=10, sample_s=0.5, calib="synthetic")
    with running_loop(tmp_path) as conf:
        res = static.run_static(conf, **quick)
        nl = static.run_static(conf, reconstructor="nonlinear", **quick)  # same loop, mvm switched live
    expected = expected_fraction(conf.control.gain, conf.control.leak)
    m = res["per_mode"]["2"]
    assert res["reconstructor"] == "linear"
    assert m["fraction"] == pytest.approx(expected, rel=0.02)
    assert m["stable_range_rad"] == [min(static.QUICK_AMPLITUDES), max(static.QUICK_AMPLITUDES)]  # +1.6 lost
    assert abs(m["crosstalk"]) < 0.05
    n = nl["per_mode"]["2"]
    assert nl["reconstructor"] == "nonlinear"
    assert n["stable_range_rad"] == [min(amps), static.QUICK_BEYOND]
    assert n["fraction"] == pytest.approx(m["fraction"], rel=0.01)  # the linear range's correction unchanged
