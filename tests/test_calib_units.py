"""Calibration pieces without a running loop: Hadamard decoding, settings, refusals."""

import numpy as np
import pytest
from looptools import make_conf

from rtc import optics
from rtc.calib import measured, products
from rtc.calib.acquire import Settings
from rtc.calib.products import Calibration, write_products
from rtc.calib.session import LoopSession
from rtc.calib.zonal import HadamardPlan, pupil_actuators
from rtc.config import load as load_conf
from rtc.errors import CalibrationError


@pytest.fixture(scope="module")
def model():
    return optics.load_model(load_conf(), build=True)


@pytest.fixture(scope="module")
def plan(model):
    return HadamardPlan(model)


def test_the_pupil_actuators_are_the_ones_over_the_pupil_and_its_edge(model):
    from rtc.optics.dm import pupil_coordinates

    acts = pupil_actuators(model)
    x, y = optics.modes.actuator_grid(model)
    px = pupil_coordinates(model.pupil_samples, model.meta["pupil_diameter_m"])
    col = np.abs(px[None, :] - x.ravel()[:, None]).argmin(axis=1)
    row = np.abs(px[None, :] - y.ravel()[:, None]).argmin(axis=1)
    on_grid = (np.abs(x.ravel()) <= px[-1]) & (np.abs(y.ravel()) <= px[-1])
    lit = on_grid & (model.amplitude[row, col] > 0.5)  # the actuator's centre is on a lit pupil pixel
    assert set(np.flatnonzero(lit)) <= set(acts)  # every actuator over the pupil is probed
    r = np.hypot(x, y).ravel() / (model.meta["pupil_diameter_m"] / 2)
    pitch = 2 / model.actuators_across_pupil  # in pupil radii
    assert r[acts].max() < 1 + 3 * pitch  # none far outside


@pytest.fixture(scope="module")
def probe_response(model, plan):
    """The Hadamard probes' response, computed as the model's (linear) Jacobian."""
    return model.jacobian(plan.surfaces())


@pytest.mark.slow
@pytest.mark.parametrize("basis", ["zernike", "lwe", "hadamard"])
def test_hadamard_probes_decode_to_the_response_of_any_basis(model, plan, probe_response, basis):
    # decoded and projected on a basis, the probes' response must give that basis's own
    # Jacobian (an independent computation)
    n = {"zernike": 20, "lwe": 12, "hadamard": 8}[basis]
    modes = optics.modes.basis(model, basis, n)
    got = plan.basis_rm(plan.zonal(probe_response), modes)
    want = model.jacobian(modes)
    err = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert err < 0.015, err


def test_hadamard_probes_stay_within_a_small_fraction_of_the_stroke(model, plan):
    amp = load_conf().calibration.amplitude_rad
    assert amp * np.abs(plan.surfaces()).max() < 0.05 * model.stroke_um
    assert plan.nprobes == 2048 and plan.actuators.size <= plan.nprobes


@pytest.mark.parametrize("override, key", [({"amplitude_rad": 0.0}, "amplitude"), ({"cycles": 0}, "cycles"),
                                           ({"average_frames": 0}, "average_frames"),
                                           ({"settle_frames": -1}, "settle_frames")])
def test_bad_push_pull_settings_are_refused_naming_the_setting(override, key):
    with pytest.raises(CalibrationError, match=key):
        Settings.from_conf(load_conf(), **override)


def test_settings_come_from_the_conf_unless_a_flag_overrides_them():
    conf = load_conf()
    s = Settings.from_conf(conf, cycles=7, settle_frames=None)
    assert s.cycles == 7 and s.settle_frames == conf.calibration.settle_frames
    assert s.amplitude_rad == conf.calibration.amplitude_rad


def test_a_session_on_a_loop_that_is_not_running_says_so(tmp_path):
    conf = make_conf(tmp_path)
    with pytest.raises(CalibrationError, match="not running"):
        with LoopSession(conf):
            pass


def test_a_response_matrix_of_another_basis_is_refused_naming_the_file(tmp_path):
    conf = make_conf(tmp_path, "rmz")
    lwe = make_conf(tmp_path / "lwe", "rmz", {"control.basis": "lwe", "control.nmodes": 12})
    write_products(lwe, Calibration(rm=np.ones((19, 12), np.float32), meta={"kind": "measured"}), tmp_path / "c")
    with pytest.raises(CalibrationError, match=r"rm\.fits.*'lwe'"):
        measured.read_rm(conf, tmp_path / "c")


def test_a_response_matrix_of_another_conf_is_refused(tmp_path):
    conf = make_conf(tmp_path)
    other = make_conf(tmp_path, overrides={"optics.wavelength_um": 1.6})
    write_products(other, Calibration(rm=np.ones((19, conf.control.nmodes), np.float32),
                                      meta={"kind": "measured"}), tmp_path / "c")
    with pytest.raises(CalibrationError, match="another conf"):
        measured.read_rm(conf, tmp_path / "c")


def test_control_products_from_a_stored_response_matrix_carry_its_header(tmp_path, model):
    conf = make_conf(tmp_path, overrides={"control.nmodes": 20, "control.svd_modes": 12})
    modes = measured.basis_modes(conf, model)
    rm = model.jacobian(modes).astype(np.float32)
    folder = tmp_path / "c"
    write_products(conf, Calibration(rm=rm, meta={"amplrad": 0.05, "kind": "measured"}), folder)
    cal = measured.run_cm(conf, folder, model=model, load=False)
    assert cal.cmat.shape == (12, 19) and cal.dmmodes.shape == (12, 50, 50)
    # the 12 control modes are sensed back as themselves through the response matrix
    coeffs = np.stack([np.linalg.lstsq(modes.reshape(20, -1).T, m.ravel(), rcond=None)[0] for m in cal.dmmodes])
    assert cal.cmat @ rm @ coeffs.T == pytest.approx(np.eye(12), abs=1e-3)
    from astropy.io import fits
    h = fits.getheader(folder / "cmat.fits")
    assert h["BASIS"] == "zernike" and h["AMPLRAD"] == 0.05 and h["NMODES"] == 12 and "DATE" in h and "CONFHASH" in h
    assert h["SVDMODES"] == 12 and h["NBASIS"] == 20 and h["KIND"] == "measured" and h["LOOP"] == conf.loop.name
    assert h["CTLHASH"] == products.control_hash(conf)


@pytest.mark.parametrize("step", ["run_dark", "run_ref"])
def test_averaging_no_frame_is_refused_before_touching_the_loop(tmp_path, step):
    conf = make_conf(tmp_path)
    with pytest.raises(CalibrationError, match="0 frames"):
        getattr(measured, step)(conf, nframes=0)
