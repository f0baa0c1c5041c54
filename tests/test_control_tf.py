"""The rejection transfer-function model against its static limit, a time-domain loop and the paper."""

import numpy as np
import pytest

from rtc.control import integrate, rejection, static_rejection, static_residual, tikhonov_pinv, zero_db_frequency

TE = 1e-3  # s, 1 kHz frames


@pytest.mark.parametrize("gain,leak", [(0.2, 0.99), (0.03, 0.99), (0.5, 0.9), (0.1, 1.0)])
def test_at_zero_frequency_it_is_the_static_rejection(gain, leak):
    assert rejection(0.0, gain, leak, TE, 2.7e-3) == pytest.approx((1 - leak) / (1 - leak + gain), abs=1e-15)
    assert static_rejection(gain, leak) == pytest.approx((1 - leak) / (1 - leak + gain))


def test_the_papers_loop_leaves_under_five_percent_of_a_static_error():
    assert 1 - static_rejection(0.2, 0.99) == pytest.approx(0.952, abs=1e-3)  # ~95% correction


def test_the_modal_static_residual_is_the_fixed_point_of_the_integrator_on_the_loops_matrices():
    rng = np.random.default_rng(7)
    rm = rng.normal(size=(19, 5)) * np.array([1.0, 0.8, 0.5, 0.3, 0.2])  # weak modes: the regularisation shows
    cmat = tikhonov_pinv(rm, 0.3)
    a = rng.normal(size=5) * 0.2
    gain, leak = 0.2, 0.99
    cmd, ones = np.zeros(5), np.ones(5)
    for _ in range(5000):  # the loop: measure the residual through rm, reconstruct through cmat, integrate
        integrate(cmd, cmat @ (rm @ (a + cmd)), gain, leak, ones, ones)
    r = static_residual(gain, leak, cmat, rm, a)
    np.testing.assert_allclose(a + cmd, r, rtol=1e-9, atol=1e-12)
    assert not np.allclose(r, static_rejection(gain, leak) * a, rtol=0.05)  # cmat rm != I leaves more
    np.testing.assert_allclose(static_residual(gain, leak, np.linalg.pinv(rm), rm, a), static_rejection(gain, leak) * a)
    with pytest.raises(ValueError, match="must be square"):
        static_residual(gain, leak, cmat, rm, a[:3])


def test_with_svd_control_modes_the_static_residual_is_the_fixed_point_of_the_truncated_loop():
    from rtc.control.cmat import svd_control_modes

    rng = np.random.default_rng(11)
    rm = rng.normal(size=(19, 8)) * np.linspace(1.0, 0.1, 8)
    cm = svd_control_modes(rm, np.zeros((8, 2, 2)), keep=5)  # 5 control modes of 8 basis modes
    d = cm.coefficients
    a = rng.normal(size=8) * 0.2  # in the basis: partly outside the kept modes
    gain, leak = 0.2, 0.99
    cmd, ones = np.zeros(5), np.ones(5)
    for _ in range(5000):  # the loop: the DM adds the control modes D^T c to the aberration
        integrate(cmd, cm.cmat @ (rm @ (a + d.T @ cmd)), gain, leak, ones, ones)
    r = static_residual(gain, leak, cm.cmat, rm, a, coefficients=d)
    np.testing.assert_allclose(a + d.T @ cmd, r, rtol=1e-9, atol=1e-12)
    kept = d.T @ (d @ a)  # the part in the kept span is rejected as by a full-rank loop, the rest stays
    np.testing.assert_allclose(r, a - (1 - static_rejection(gain, leak)) * kept, atol=1e-12)
    with pytest.raises(ValueError, match="coefficients"):
        static_residual(gain, leak, cm.cmat, rm, a[:5], coefficients=d)


def simulate_rejection(f, gain, leak, delay_frames, nframes=20000):
    """Steady-state |residual / disturbance| of the discrete loop driven by a sinusoid of f Hz.

    Frame n: the sensor sees s_n = d_n + c_{n - delay}; the controller sets
    c_n = leak c_{n-1} - gain s_n. The amplitudes are fitted on the last half of the run.
    """
    n = np.arange(nframes)
    d = np.cos(2 * np.pi * f * n * TE)
    c = np.zeros(nframes)
    s = np.zeros(nframes)
    for k in range(nframes):
        s[k] = d[k] + (c[k - delay_frames] if k >= delay_frames else 0.0)
        c[k] = leak * (c[k - 1] if k else 0.0) - gain * s[k]
    tail = slice(nframes // 2, None)
    phasor = np.exp(-2j * np.pi * f * n[tail] * TE)
    return abs(np.sum(s[tail] * phasor)) / abs(np.sum(d[tail] * phasor))


@pytest.mark.parametrize("f", [2.0, 10.0, 25.0, 40.0, 80.0])
@pytest.mark.parametrize("gain,delay", [(0.2, 3), (0.1, 2)])
def test_the_model_matches_a_time_domain_simulation_of_the_discrete_loop(f, gain, delay):
    # a c_n applied `delay` frames later, seen through a frame-integrating detector, is the model's
    # exp(-i pi f (Te + 2 tau)) with Te/2 + tau = delay * Te. The model's sinc(f Te) (<= 0.3 % off 1
    # up to 80 Hz) is the only difference, so the two agree to 1 %.
    tau = (delay - 0.5) * TE
    model = abs(rejection(f, gain, 0.99, TE, tau))
    assert simulate_rejection(f, gain, 0.99, delay) == pytest.approx(model, rel=0.01)


def test_the_time_domain_check_would_catch_a_model_without_latency():
    wrong = abs(rejection(40.0, 0.2, 0.99, TE, 0.0))
    assert simulate_rejection(40.0, 0.2, 0.99, 3) != pytest.approx(wrong, rel=0.05)


@pytest.mark.parametrize("gain,paper_hz", [(0.03, 15.0), (0.1, 23.0), (0.2, 32.0)])
def test_zero_db_frequencies_match_the_papers_measurements(gain, paper_hz):
    # Lin et al.: 0 dB at 15, 23 and 32 Hz (leak 0.99, Te = 1 ms, latency 2.7 ms)
    f0 = zero_db_frequency(gain, 0.99, TE, 2.7e-3)
    assert f0 == pytest.approx(paper_hz, rel=0.05)
    assert abs(rejection(f0, gain, 0.99, TE, 2.7e-3)) == pytest.approx(1.0, abs=1e-9)
    assert abs(rejection(0.5 * f0, gain, 0.99, TE, 2.7e-3)) < 1.0


def test_more_gain_pushes_the_zero_db_frequency_up():
    f = [zero_db_frequency(g, 0.99, TE, 2.7e-3) for g in (0.03, 0.1, 0.2, 0.4)]
    assert f == sorted(f)


def test_rejection_is_vectorised_over_frequency():
    f = np.array([0.0, 1.0, 10.0])
    h = rejection(f, 0.2, 0.99, TE, 2.7e-3)
    assert h.shape == (3,) and h[1] == rejection(1.0, 0.2, 0.99, TE, 2.7e-3)


@pytest.mark.parametrize("args,expect", [
    ((0.0, 0.99, TE, 0.0), "gain 0.0"),
    ((0.2, 1.2, TE, 0.0), "leak 1.2"),
    ((0.2, 0.99, 0.0, 0.0), "Te=0.0"),
    ((0.2, 0.99, TE, -1.0), "tau=-1.0"),
])
def test_bad_loop_parameters_are_refused(args, expect):
    with pytest.raises(ValueError, match=expect):
        rejection(1.0, *args)


@pytest.mark.parametrize("gain,leak,tau", [(0.2, 0.99, 2.7e-3), (0.03, 0.99, 3.1e-3), (0.5, 1.0, 0.4e-3)])
def test_the_default_exposure_is_appendix_b_as_written(gain, leak, tau):
    # Lin et al., appendix B: h = [1 + g sinc(Te f) exp(-pi i f (Te + 2 tau)) / (1 - l exp(-2 pi i Te f))]^-1
    f = np.array([0.3, 1.0, 15.0, 32.0, 70.0, 400.0])
    paper = 1 / (1 + gain * np.sin(np.pi * TE * f) / (np.pi * TE * f) * np.exp(-np.pi * 1j * f * (TE + 2 * tau))
                 / (1 - leak * np.exp(-2 * np.pi * 1j * TE * f)))
    np.testing.assert_allclose(rejection(f, gain, leak, TE, tau), paper, rtol=1e-12)


@pytest.mark.parametrize("samples", [1, 2, 4, 7])
def test_the_exposure_of_s_samples_is_their_mean_and_tends_to_the_sinc(samples):
    from rtc.control.tf import exposure
    f = np.array([0.0, 3.0, 30.0, 250.0, 499.0])
    mean = np.mean([np.exp(-2j * np.pi * f * j * TE / samples) for j in range(samples)], axis=0)  # t - j Te / S
    np.testing.assert_allclose(exposure(f, TE, samples), mean, atol=1e-12)
    assert exposure(30.0, TE, 1) == 1.0
    cont = np.sinc(TE * f) * np.exp(-1j * np.pi * f * TE)
    np.testing.assert_allclose(exposure(f, TE, 4096), cont, atol=1e-3)  # the phase: O(1/S)
    np.testing.assert_allclose(exposure(f, TE), cont, atol=1e-15)
    with pytest.raises(ValueError, match="exposure samples=0"):
        exposure(f, TE, 0)


def test_without_its_sinc_appendix_b_is_a_one_sample_exposure_half_a_frame_later():
    f = np.array([1.0, 30.0, 200.0])
    no_sinc = 1 / (1 + 0.2 * np.exp(-np.pi * 1j * f * (TE + 2 * 2.7e-3)) / (1 - 0.99 * np.exp(-2 * np.pi * 1j * TE * f)))
    np.testing.assert_allclose(rejection(f, 0.2, 0.99, TE, 2.7e-3 + TE / 2, samples=1), no_sinc, rtol=1e-12)
    assert zero_db_frequency(0.2, 0.99, TE, 2.7e-3 + TE / 2, samples=1) > zero_db_frequency(0.2, 0.99, TE, 2.7e-3)
