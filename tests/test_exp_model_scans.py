"""rtc exp flux and rtc exp alignment: the model-chain experiments, their physics and their CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtc import config
from rtc.exp import alignment, flux
from rtc.optics import simloop


@pytest.fixture(scope="module")
def conf_file(tmp_path_factory, optics_cache):
    d = tmp_path_factory.mktemp("scan")
    raw = yaml.safe_load(config.DEFAULT_CONF.read_text())
    raw["loop"].update(run_dir=str(d / "run"), calib_dir=str(d / "run" / "calib"), cache_dir=str(optics_cache))
    p = d / "conf.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


@pytest.fixture(scope="module")
def flux_result(conf_file):
    return flux.run_flux(conf_file, fluxes=[1e3, 1e5], frames=300, record=200, noise_frames=400)


def test_signal_noise_model_matches_the_measured_variance(flux_result):
    for p in flux_result["points"]:
        assert abs(p["signal_var_measured"] / p["signal_var_model"] - 1) < 0.1


def test_closed_loop_noise_follows_the_propagation_model_and_the_flux(flux_result):
    lo, hi = flux_result["points"]
    for p in (lo, hi):
        assert p["corrects"] and not p["tripped"]
        assert abs(p["noise_rad"] / p["model_noise_rad"] - 1) < 0.3
    # photon noise alone would give sqrt(100) = 10; the dark and read noise raise it at low flux
    ratio, model = lo["noise_rad"] / hi["noise_rad"], lo["model_noise_rad"] / hi["model_noise_rad"]
    assert ratio > 10 and abs(ratio / model - 1) < 0.3


def test_noise_gain_of_a_pure_integrator_without_delay():
    assert abs(simloop.noise_gain(0.5, 1.0, delay=1) - 0.5 / (2 - 0.5)) < 1e-9


def test_magnitude_of_a_zero_magnitude_star():
    zero = flux.H_ZERO_PHOTONS * 0.1 * 45.0 * 0.1 * 1e-3
    assert abs(flux.magnitude_of(zero, 1e-3, 0.1, 45.0, 0.1)) < 1e-9
    assert abs(flux.magnitude_of(zero / 100, 1e-3, 0.1, 45.0, 0.1) - 5.0) < 1e-9


def test_defocus_moves_the_coupling_as_a_pupil_defocus_does(optics_model):
    from rtc import optics

    z4 = optics.modes.zernike(optics_model, 3)[2]
    m = alignment.defocused(optics_model, 0.7)
    np.testing.assert_allclose(m.ports(np.zeros(m.dm_shape)), optics_model.ports(0.7 * z4), rtol=1e-6)
    np.testing.assert_allclose(m.ports(-0.7 * z4), optics_model.ports(np.zeros(m.dm_shape)), rtol=1e-6)  # float32 mode shapes


def test_the_clis_write_their_numbers_and_figures(conf_file):
    assert flux.main(["--conf", str(conf_file), "--quick"]) == 0
    assert alignment.main(["--conf", str(conf_file), "--quick"]) == 0
    c = config.load(conf_file)
    for name in ("flux", "alignment"):
        d = Path(c.loop.run_dir) / "exp" / name
        res = json.loads((d / "result.json").read_text())
        assert (d / f"{name}.png").is_file()
        assert res


def test_band_cli_and_the_dispersed_chain_uses_19_k_signals(conf_file, optics_model):
    from rtc import optics
    from rtc.exp import band
    from rtc.optics import broadband
    from rtc.optics.bandkernel import BandCamera

    c = band.dispersed_conf(conf_file, 2)
    bm = broadband.load_band(c, build=True, mono=optics_model)
    chain = simloop.Chain(c, BandCamera(bm, c), optics.modes.zernike(optics_model, 3))
    assert chain.nsig == 38 and simloop.tikhonov(chain).shape == (3, 38)
    assert band.main(["--conf", str(conf_file), "--quick", "--modes", "21"]) == 0
    res = json.loads((Path(config.load(conf_file).loop.run_dir) / "exp" / "band" / "result.json").read_text())
    k1, k5 = res["many_modes"]["points"]
    assert k5["signals"] == 95 and k5["sensed"] > k1["sensed"]
