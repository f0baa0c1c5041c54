"""Measured calibration on a running loop: real processes, real shared memory, real signals.

Two private loops per module (noise off, default noise), each started once and stopped even if a
test fails. Acquisitions are kept short through conf overrides.
"""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from looptools import make_conf, next_frames, running_loop, wait_for

import streams
from rtc import cli, optics
from rtc.calib import measured
from rtc.calib.acquire import Settings
from rtc.calib.products import FILES, Calibration, load_into_loop, product_hdu, write_products, write_set
from rtc.calib.synthetic import synthetic_calibration
from rtc.config import PROJECT_ROOT
from rtc.control.inject import modal_surface, write_channel
from rtc.params import ParamBlock
from rtc.runtime.proc import dm_channel, dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(600)]

SHORT = {"calibration.dark_frames": 200, "calibration.ref_frames": 200, "calibration.cycles": 2,
         "calibration.average_frames": 10, "calibration.settle_frames": 5}


@pytest.fixture(scope="module")
def quiet_loop(tmp_path_factory):
    """A loop whose detector has no noise (the measured matrix should be the model's Jacobian)."""
    tmp = tmp_path_factory.mktemp("calq")
    with running_loop(tmp, overrides={**SHORT, "optics.detector.noise": False}) as conf:
        yield conf


@pytest.fixture(scope="module")
def noisy_loop(tmp_path_factory):
    """A loop with the default photon and read noise."""
    tmp = tmp_path_factory.mktemp("caln")
    with running_loop(tmp, overrides=SHORT) as conf:
        yield conf


def _calibrate(conf) -> None:
    measured.run_dark(conf)
    measured.run_ref(conf)
    measured.run_rm(conf, Settings.from_conf(conf), quiet=True)
    measured.run_cm(conf)


def _cmat(conf) -> tuple[int, np.ndarray]:
    with streams.open(stream_name(conf, "cmat")) as s:
        f = s.read()
    return f.cnt, f.data


def test_noiseless_measured_response_matrix_is_the_models_jacobian(quiet_loop):
    conf = quiet_loop
    _calibrate(conf)
    model = optics.load_model(conf)
    jac = model.jacobian(measured.basis_modes(conf, model))
    rm, header = measured.read_rm(conf)
    assert header["BASIS"] == conf.control.basis and header["AMPLRAD"] == conf.calibration.amplitude_rad
    err = np.linalg.norm(rm - jac, axis=0) / np.linalg.norm(jac, axis=0)
    assert err.max() < 0.03, err
    # and the dark and the reference are the bench's
    with streams.open(stream_name(conf, "wfsdark")) as s:
        assert s.read().data == pytest.approx(conf.optics.detector.dark_e, rel=1e-4)
    flat = model.ports(np.zeros(model.dm_shape))
    with streams.open(stream_name(conf, "wfsref")) as s:
        assert s.read().data == pytest.approx(flat / flat.sum(), rel=1e-3, abs=1e-6)


def _residual_fraction(conf, model, dm, ctrl) -> float:
    """Close the loop on a static 0.2 rad tilt (channel 02); the converged true residual / injected."""
    zern = optics.modes.zernike(model, 3)
    write_channel(conf, 2, modal_surface(zern, {2: 0.2}, first_index=2))
    ctrl.set("loop", False)
    ctrl.set("zero", True)
    wait_for(lambda: model.phase_rms(dm.read().data) > 0.19, 30, "the injection to reach the DM")
    before = model.phase_rms(dm.read().data)
    ctrl.set("loop", True)
    wait_for(lambda: model.phase_rms(dm.read().data) < 0.15 * before, 30, "the loop to converge")
    resid = np.mean([model.phase_rms(f) for f in next_frames(dm, 50)])
    ctrl.set("loop", False)
    ctrl.set("zero", True)
    write_channel(conf, 2, np.zeros(model.dm_shape, np.float32))
    return resid / before


def test_measured_calibration_closes_the_loop_as_well_as_the_synthetic_one(noisy_loop):
    conf = noisy_loop
    model = optics.load_model(conf)
    _calibrate(conf)
    dm = streams.open(dm_output(conf))
    ctrl = ParamBlock.open(conf.loop.name, "ctrl")
    try:
        meas = _residual_fraction(conf, model, dm, ctrl)
        load_into_loop(conf, synthetic_calibration(conf, model))
        syn = _residual_fraction(conf, model, dm, ctrl)
    finally:
        dm.close()
        ctrl.close()
    expected = (1 - conf.control.leak) / (1 - conf.control.leak + conf.control.gain)
    assert syn == pytest.approx(expected, abs=0.02)
    assert meas == pytest.approx(syn, abs=0.02), (meas, syn)


def _probing(child: subprocess.Popen, probe) -> bool:
    """True once the child wrote a probe; fail at once if it died first."""
    if child.poll() is not None:
        out, err = child.communicate()
        raise AssertionError(f"the acquisition exited ({child.returncode}) before probing: {err}")
    return bool(np.abs(probe.read().data).max() > 0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_an_interrupted_acquisition_leaves_the_probe_flat_and_the_old_calibration_in_force(noisy_loop, tmp_path, sig):
    conf = noisy_loop
    model = optics.load_model(conf)
    load_into_loop(conf, synthetic_calibration(conf, model))
    ctrl = ParamBlock.open(conf.loop.name, "ctrl")
    wfsproc = ParamBlock.open(conf.loop.name, "wfsproc")
    ctrl.set("loop", True)
    cnt0, cmat0 = _cmat(conf)
    probe = streams.open(dm_channel(conf, 4))
    folder = tmp_path / "interrupted"
    child = subprocess.Popen([sys.executable, "-m", "rtc.cli", "calib", "rm", "--conf", str(conf.path),
                              "--dir", str(folder), "--cycles", "500", "--quiet"],
                             cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: _probing(child, probe), 300, "the acquisition to write a probe", 0.05)
        assert not ctrl.get("loop")  # the loop is open while the response matrix is measured
        os.kill(child.pid, sig)
        out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == 130, err
    assert "interrupted" in err
    assert not np.any(probe.read().data)
    assert _cmat(conf)[0] == cnt0 and np.array_equal(_cmat(conf)[1], cmat0)
    assert ctrl.get("loop") and wfsproc.get("use_ref")
    assert not (folder / "rm.fits").exists()
    ctrl.set("loop", False)
    probe.close()
    ctrl.close()
    wfsproc.close()


def _bad_folders(conf, tmp_path) -> dict:
    """Folders that must be refused: a wrong shape, another conf's hash, nothing in it.

    The wrong shape carries this conf's own header (written past `write_products`, which would
    refuse it), so the header check passes and the shape check is what refuses it."""
    from astropy.io import fits

    n = conf.control.nmodes
    shape = tmp_path / "shape"
    wrong = fits.HDUList([product_hdu(conf, "cmat", np.ones((n + 1, 19), np.float32), {"kind": "measured"})])
    write_set(shape, {FILES["cmat"]: wrong})
    other = make_conf(tmp_path, conf.loop.name, overrides={"optics.lantern.f_number": 6.0})
    foreign = tmp_path / "foreign"
    write_products(other, Calibration(cmat=np.ones((n, 19), np.float32), meta={"kind": "measured"}), foreign)
    empty = tmp_path / "empty"
    empty.mkdir()
    return {"shape": (shape, f"shape ({n + 1}, 19) does not fit this loop; expected ({n}, 19)"),
            "foreign": (foreign, "another conf"), "empty": (empty, "none of")}


@pytest.mark.parametrize("case", ["shape", "foreign", "empty"])
def test_a_bad_calibration_folder_is_refused_and_changes_nothing(noisy_loop, tmp_path, capsys, case):
    conf = noisy_loop
    folder, why = _bad_folders(conf, tmp_path)[case]
    cnt0, cmat0 = _cmat(conf)
    code = cli.main(["calib", "load", str(folder), "--conf", str(conf.path)])
    err = capsys.readouterr().err
    assert code == 1 and why in err, err
    assert _cmat(conf)[0] == cnt0 and np.array_equal(_cmat(conf)[1], cmat0)


def test_rtc_calib_cm_refuses_a_response_matrix_of_another_basis(noisy_loop, tmp_path, capsys):
    conf = noisy_loop
    lwe = make_conf(tmp_path / "lwe", conf.loop.name, {"control.basis": "lwe", "control.nmodes": 12})
    write_products(lwe, Calibration(rm=np.ones((19, 12), np.float32), meta={"kind": "measured"}), tmp_path / "c")
    cnt0, _ = _cmat(conf)
    code = cli.main(["calib", "cm", "--conf", str(conf.path), "--dir", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 1 and "rm.fits" in err and "lwe" in err, err
    assert _cmat(conf)[0] == cnt0


def test_mvm_takes_a_calibration_loaded_into_a_re_created_cmat_stream(noisy_loop):
    # the fault: mvm holds the old segment of {loop}_cmat; a later calibration in a re-created
    # stream is silently ignored (its counter never moves in mvm's mapping)
    conf = noisy_loop
    mvm = ParamBlock.open(conf.loop.name, "mvm")
    try:
        n0 = mvm.get("cmat_updates")
        streams.remove(stream_name(conf, "cmat"))
        load_into_loop(conf, synthetic_calibration(conf, optics.load_model(conf)))
        wait_for(lambda: mvm.get("cmat_updates") > n0, 10, "mvm to take the control matrix of the new generation")
    finally:
        mvm.close()
