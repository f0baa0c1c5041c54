"""The PSD-ratio estimate of the rejection, on a simulated closed loop driven by the AR(1) disturbance."""

import numpy as np
import pytest

from rtc.control import AR1, LeakyIntegrator, psd, rejection, rejection_from_psd, zero_db_frequency

RATE = 1000.0
DELAY = 2  # frames from a command to the sensor; the model's Te/2 + tau
TAU = (DELAY - 0.5) / RATE


@pytest.fixture(scope="module")
def loop_run():
    """Open- and closed-loop modal series of 3 modes: the integrator runs on d + delayed command."""
    n, nframes = 3, 1 << 15
    d = AR1(n, 20.0, 0.05, seed=11).run(nframes)
    li = LeakyIntegrator(n)
    dm, out = np.eye(n, dtype=np.float32).reshape(n, 1, n), np.zeros((1, n), np.float32)
    cmds = np.zeros((nframes, n))
    closed = np.zeros((nframes, n))
    ones = np.ones(n)
    for k in range(nframes):
        closed[k] = d[k] + (cmds[k - DELAY] if k >= DELAY else 0.0)
        assert li.step(closed[k].astype(np.float32), 0.2, 0.99, ones, ones, dm, 10.0, out) == "ok"
        cmds[k] = out[0]
    return d[1024:], closed[1024:]  # drop the start-up transient


def test_the_psd_ratio_of_a_simulated_loop_follows_the_model(loop_run):
    f, ratio = rejection_from_psd(*loop_run, RATE, nperseg=1024)
    band = (f >= 3) & (f <= 150)
    model = np.abs(rejection(f[band], 0.2, 0.99, 1 / RATE, TAU)) ** 2
    np.testing.assert_allclose(ratio[band].mean(axis=1), model, rtol=0.1)


def test_the_measured_zero_db_crossing_is_the_models(loop_run):
    f, ratio = rejection_from_psd(*loop_run, RATE, nperseg=1024)
    first_above = f[np.argmax(ratio.mean(axis=1) >= 1.0)]
    assert first_above == pytest.approx(zero_db_frequency(0.2, 0.99, 1 / RATE, TAU), abs=2.0)


def test_the_psd_integrates_to_the_variance():
    x = AR1(2, 5.0, [0.05, 0.1], seed=12).run(1 << 15)
    f, p = psd(x, RATE, nperseg=2048)
    np.testing.assert_allclose(np.sum(p, axis=0) * (f[1] - f[0]), np.var(x, axis=0), rtol=0.02)


@pytest.mark.parametrize("x,expect", [
    (np.zeros(100), "at least nperseg=1024"),
    (np.full(2048, np.nan), "non-finite"),
])
def test_bad_series_are_refused(x, expect):
    with pytest.raises(ValueError, match=expect):
        psd(x, RATE)


def test_open_and_closed_series_must_have_the_same_modes():
    with pytest.raises(ValueError, match="differ in modes"):
        rejection_from_psd(np.ones((2048, 2)), np.ones((2048, 3)), RATE)
