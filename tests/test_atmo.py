"""AO residuals (rtc.atmo): turbulence statistics, the first stage's residual and Strehl, seeding, flow."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.atmo import AOResidual, AtmoParams, FirstStage, pupil_rms, strehl, strip_screen, theory_variance
from rtc.atmo.screens import vk_psd

D = 7.95
N = 128
PIXEL = D / N


def _disk(n=N, obstruction=0.307):
    yy, xx = np.mgrid[:n, :n]
    r = np.hypot(xx - (n - 1) / 2, yy - (n - 1) / 2) / n
    return ((r < 0.5) & (r > obstruction / 2)).astype(float)


def _params(**kw):
    base = dict(r0_m=0.2, L0_m=10.0, heights_m=(500.0, 4000.0, 8000.0), cn2_weights=(0.4, 0.3, 0.3),
                wind_mps=(8.0, 12.0, 20.0), wind_deg=(0.0, 90.0, 270.0),
                stage=FirstStage(1590, 2000.0, 0.5, 0.99, 1.5, D), ncpa_modes=0, ncpa_rms_nm=0.0, ncpa_tc_s=30.0,
                length_px=4096, width_px=256)
    base.update(kw)
    return AtmoParams(**base)


def test_psd_is_hcipys():
    import hcipy

    f = np.array([0.01, 0.1, 0.5, 2.0, 7.9])
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([2 * np.pi * f, np.zeros(5)]))
    ref = np.asarray(hcipy.power_spectral_density_von_karman(0.5, 10.0)(grid))
    np.testing.assert_allclose(vk_psd(np.r_[f, 1e-3, 8.0], 0.5, 10.0)[:5], ref, rtol=1e-5)


def test_structure_function_matches_von_karman():
    """D(r) of the raw screens (no first stage) against hcipy's von Karman structure function."""
    import hcipy

    r0, L0 = 0.5, 10.0
    lags = np.array([2, 4, 8, 16])
    d = np.zeros((2, len(lags)))
    rng = np.random.default_rng(7)
    nscreens = 6
    for _ in range(nscreens):
        s = strip_screen(rng, 2048, 256, PIXEL, r0, L0, 10.0, None).astype(np.float64)
        for i, k in enumerate(lags):
            d[0, i] += np.mean((s[k:] - s[:-k]) ** 2) / nscreens                # along the wind
            d[1, i] += np.mean((s[:, k:] - s[:, :-k]) ** 2) / nscreens          # across it
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([lags * PIXEL, np.zeros(len(lags))]))
    theory = np.asarray(hcipy.phase_structure_function_von_karman(r0, L0)(grid))
    np.testing.assert_allclose(d[0], theory, rtol=0.10)
    np.testing.assert_allclose(d[1], theory, rtol=0.10)


def test_screen_variance_matches_its_spectrum():
    """The FFT screen holds exactly the von Karman power of its frequency grid (normalisation check)."""
    rng = np.random.default_rng(3)
    s = strip_screen(rng, 4096, 256, PIXEL, 0.5, 10.0, 10.0, None)
    expect = theory_variance(0.5, 10.0, 10.0, None, nyquist=0.5 / PIXEL)
    assert abs(s.var() / expect - 1) < 0.15, (s.var(), expect)  # one screen: large-scale fluctuation


@pytest.fixture(scope="module")
def residual():
    return AOResidual(_params(), _disk(), D, 1.55, 1000.0, seed=11)


def test_first_stage_residual_and_strehl_match_theory(residual):
    g = residual
    ph = g.run(3000)[::5]
    var = np.mean([pupil_rms(f, g.weight) ** 2 for f in ph])
    expect = g.expected_variance(sampled=True)
    assert abs(var / expect - 1) < 0.10, (var, expect)
    s = np.mean([strehl(f, g.weight) for f in ph])
    assert abs(s - np.exp(-expect)) < 0.02, (s, np.exp(-expect))
    # and the first stage does correct: the raw turbulence is far stronger
    raw = theory_variance(g.r0, 10.0, (8.0, 12.0, 20.0), None, nyquist=0.5 / g.pixel_m)
    assert raw > 20 * expect


def test_residual_grows_with_wind_and_weaker_loop():
    base = _params()
    slow = theory_variance(np.array([0.8]), 10.0, (5.0,), base.stage)
    fast = theory_variance(np.array([0.8]), 10.0, (40.0,), base.stage)
    weak = theory_variance(np.array([0.8]), 10.0, (40.0,), base.stage._replace(gain=0.1))
    assert slow < fast < weak


def test_seeded_and_reproducible():
    amp = _disk(64)
    p = _params(length_px=512, width_px=128, ncpa_modes=5, ncpa_rms_nm=30.0)
    a = AOResidual(p, amp, D, 1.55, 1000.0, seed=5).run(40)
    b = AOResidual(p, amp, D, 1.55, 1000.0, seed=5).run(40)
    c = AOResidual(p, amp, D, 1.55, 1000.0, seed=6).run(40)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).mean() > 0.1 * np.abs(a).mean()


@pytest.mark.parametrize("deg, axis, sign", [(0.0, 1, 1), (90.0, 0, 1), (180.0, 1, -1), (270.0, 0, -1)])
def test_frozen_flow_moves_with_the_wind(deg, axis, sign):
    """One layer at exactly one pixel per frame: frame k+1 is frame k moved one pixel downwind."""
    n = 64
    amp = np.ones((n, n))
    p = _params(cn2_weights=(1.0,), heights_m=(1000.0,), wind_mps=(D / n * 1000.0,), wind_deg=(deg,),
                length_px=512, width_px=128, stage=FirstStage(0, 2000.0, 0.5, 0.99, 1.5, D))
    g = AOResidual(p, amp, D, 1.55, 1000.0, seed=1)
    f0, f1 = np.zeros((n, n), np.float32), np.zeros((n, n), np.float32)
    g.step(f0)
    g.step(f1)
    moved = np.roll(f0, sign, axis=axis)
    inner = (slice(1, -1), slice(1, -1))
    np.testing.assert_allclose(f1[inner], moved[inner], atol=1e-5)
    assert not np.allclose(f1[inner], np.roll(f0, -sign, axis=axis)[inner], atol=1e-3)


def test_subpixel_flow_is_exact_between_pixels():
    """At 1/4 pixel per frame, frame 4 equals frame 0 moved one pixel; frame 2 is the exact half-pixel copy."""
    n = 64
    p = _params(cn2_weights=(1.0,), heights_m=(1000.0,), wind_mps=(0.25 * D / n * 1000.0,), wind_deg=(0.0,),
                length_px=512, width_px=128, stage=FirstStage(0, 2000.0, 0.5, 0.99, 1.5, D))
    g = AOResidual(p, np.ones((n, n)), D, 1.55, 1000.0, seed=2)
    frames = g.run(5).reshape(5, n, n)
    np.testing.assert_allclose(frames[4][:, 1:], frames[0][:, :-1], atol=1e-5)
    # the half-pixel frame keeps the power (no interpolation smoothing)
    assert abs(frames[2].var() / frames[0].var() - 1) < 0.02


def test_bad_conf_values_are_named():
    with pytest.raises(ValueError, match="aores.wind_mps has 2 values but aores.cn2_weights has 3"):
        AOResidual(_params(wind_mps=(1.0, 2.0)), _disk(), D, 1.55, 1000.0, seed=1)
    with pytest.raises(ValueError, match="aores.screen_width_px = 100"):
        AOResidual(_params(width_px=100), _disk(), D, 1.55, 1000.0, seed=1)
    with pytest.raises(ValueError, match="aores.wind_deg .* multiple of 90 deg .*45.0 is not"):
        AOResidual(_params(wind_deg=(0.0, 45.0, 90.0)), _disk(), D, 1.55, 1000.0, seed=1)
