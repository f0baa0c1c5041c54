"""The AR(1) disturbance: stationary RMS and autocorrelation, checked statistically with fixed seeds."""

import numpy as np
import pytest

from rtc.control import AR1


@pytest.fixture(scope="module")
def series():
    # t_c = 10 frames so 200 000 frames hold 20 000 correlation times: the estimates below have
    # standard errors ~0.2 % (RMS) and ~0.0004 (lag-1), far inside the tolerances, which a
    # wrong drive term (sqrt(1 - e^{-1/tc}): RMS 30 % off) or decay (1 - 1/tc: lag-1 0.0048 off) breaks.
    return AR1(7, 10.0, 0.05, seed=20240601).run(200_000)


def test_each_mode_has_the_requested_stationary_rms(series):
    rms = np.sqrt(np.mean(series ** 2, axis=0))
    np.testing.assert_allclose(rms, 0.05, rtol=0.02)
    assert np.sqrt(np.mean(series ** 2)) == pytest.approx(0.05, rel=0.01)


@pytest.mark.parametrize("lag", [1, 5, 20])
def test_the_autocorrelation_decays_as_exp_minus_lag_over_tc(series, lag):
    a, b = series[:-lag], series[lag:]
    rho = np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b))
    assert rho == pytest.approx(np.exp(-lag / 10.0), abs=0.003)


def test_the_process_starts_stationary_not_from_zero():
    starts = np.array([AR1(1, 1000.0, 0.05, seed=s).step()[0] for s in range(2000)])
    assert np.std(starts) == pytest.approx(0.05, rel=0.05)  # 2000 draws: std error ~1.6 %


def test_per_mode_amplitudes_are_respected():
    amp = np.array([0.01, 0.03, 0.07])
    x = AR1(3, 5.0, amp, seed=1).run(100_000)
    np.testing.assert_allclose(np.sqrt(np.mean(x ** 2, axis=0)), amp, rtol=0.03)


def test_the_papers_slow_process_has_lag1_correlation_exp_minus_one_thousandth():
    x = AR1(7, 1000.0, 0.05, seed=2).run(20_000)
    dx = np.diff(x, axis=0)
    # increments of a stationary AR(1): var = 2 a^2 (1 - e^{-1/tc}), independent of the slow wander
    expected = np.sqrt(2 * 0.05 ** 2 * (1 - np.exp(-1 / 1000.0)))
    assert np.sqrt(np.mean(dx ** 2)) == pytest.approx(expected, rel=0.02)


def test_the_same_seed_gives_the_same_sequence_and_another_does_not():
    a = AR1(7, 1000.0, 0.05, seed=3).run(10)
    np.testing.assert_array_equal(a, AR1(7, 1000.0, 0.05, seed=3).run(10))
    assert not np.allclose(a, AR1(7, 1000.0, 0.05, seed=4).run(10))


def test_step_writes_into_the_given_buffer():
    ar = AR1(4, 100.0, 0.05, seed=5)
    out = np.zeros(4, np.float32)
    assert ar.step(out) is out
    np.testing.assert_allclose(out, ar.z, rtol=1e-6)


@pytest.mark.parametrize("args,expect", [
    ((0, 10.0, 0.05), "n=0"),
    ((3, 0.0, 0.05), "tc_frames=0.0"),
    ((3, 10.0, -0.05), "amplitude_rad=-0.05"),
    ((3, 10.0, [0.1, 0.2]), "one value or n=3 values"),
])
def test_bad_arguments_are_refused(args, expect):
    with pytest.raises(ValueError, match=expect):
        AR1(*args, seed=0)
