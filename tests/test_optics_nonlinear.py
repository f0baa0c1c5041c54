"""The nonlinear (Gauss-Newton) reconstructor on the model: its accuracy, range and linear-range correction."""

from __future__ import annotations

import numpy as np
import pytest

from rtc import config, optics
from rtc.optics import nonlinear, simloop


@pytest.fixture(scope="module")
def setup(optics_model):
    conf = config.load()
    z = optics.modes.zernike(optics_model, 5)
    chain = simloop.Chain(conf, optics.CameraKernel(optics_model, conf), z)
    return conf, z, chain, simloop.tikhonov(chain, conf.control.regularisation)


def test_the_reduced_model_follows_the_full_one_to_2_rad_within_6_percent(optics_model, setup):
    _, z, _, _ = setup
    gm, _ = nonlinear.build_gn(optics_model, z)
    rng = np.random.default_rng(11)
    for _ in range(5):
        a = rng.uniform(-1, 1, 5)
        a *= 2.0 / np.linalg.norm(a)
        p = optics_model.ports(np.tensordot(a, z, 1))
        assert np.abs(nonlinear.forward(gm, a) - p / p.sum()).max() < 0.06 * (p / p.sum()).max()


def test_gauss_newton_recovers_aberrations_from_noiseless_fluxes_in_one_frame(optics_model, setup):
    """Every single mode to +-2.4 rad, and random 5-mode combinations of 1 rad RMS norm (one frame,
    8 iterations, from 0). Beyond (2 rad of combined modes) about 1 in 5 lands on a local minimum
    in one frame: docs/model.md gives the rates."""
    _, z, _, _ = setup
    gm, st = nonlinear.build_gn(optics_model, z, iterations=8)
    out = np.zeros(5)
    cases = [np.eye(5)[i] * amp for i in range(5) for amp in (-2.4, -1.2, 1.2, 2.4)]
    rng = np.random.default_rng(12)
    cases += [v / np.linalg.norm(v) for v in rng.standard_normal((8, 5))]
    for a in cases:
        y = nonlinear.forward(gm, a)
        st.a[:] = 0.0
        nonlinear.gn_reconstruct(gm, st, (y - gm.f0).astype(np.float32), out)
        assert np.abs(out - a).max() < 2e-3, (a, out)


def test_closed_loop_range_past_the_linear_one(optics_model, setup):
    """Tilt and tip at +-2 rad RMS: the linear loop loses +2 (and +1.6) where the nonlinear one holds."""
    conf, z, chain, cmat = setup
    lin = lambda: simloop.linear_reconstructor(cmat)  # noqa: E731
    gn = lambda: simloop.nonlinear_reconstructor(optics_model, z)[0]  # noqa: E731
    for mode in (0, 1):
        for amp in (-2.0, 2.0):
            p = simloop.static_point(chain, gn, mode, amp, frames=150)
            assert p["stable"] and abs(p["correction"] - 0.9524 * amp) < 0.02, p
        assert not simloop.static_point(chain, lin, mode, 1.6, frames=150)["stable"]


def test_linear_range_correction_is_the_linear_reconstructors(optics_model, setup):
    conf, z, chain, cmat = setup
    lin = lambda: simloop.linear_reconstructor(cmat)  # noqa: E731
    gn = lambda: simloop.nonlinear_reconstructor(optics_model, z)[0]  # noqa: E731
    for mode in (0, 3):
        for amp in (-0.4, 0.4):
            a = simloop.static_point(chain, lin, mode, amp, frames=150)
            b = simloop.static_point(chain, gn, mode, amp, frames=150)
            assert abs(a["correction"] - b["correction"]) < 0.01 * abs(amp) + 0.003
            assert abs(b["correction"] / amp - 0.9524) < 0.01
