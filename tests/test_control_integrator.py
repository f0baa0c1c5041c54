"""The leaky integrator: kernels against numpy, the closed forms of the control law, and its guards."""

import numpy as np
import pytest

from rtc.control import LeakyIntegrator, all_finite, clip_stroke, integrate, modes_to_dm
from rtc.control.integrator import STATUS, control_step

K = 5


def identity_modes(k=K):
    """DM 'shapes' (k, 1, k): mode i moves actuator i by 1, so the DM output is the command itself."""
    return np.eye(k, dtype=np.float32).reshape(k, 1, k)


def test_a_constant_residual_gives_the_geometric_series():
    # cmd_n = -g m (1 - l^n) / (1 - l), per mode with g = gain * mode_gain, l = leak * mode_leak
    m = np.array([0.1, -0.2, 0.05, 0.3, 0.0])
    mode_gain = np.array([1.0, 0.5, 2.0, 1.0, 1.0])
    mode_leak = np.array([1.0, 1.0, 0.98, 0.9, 1.0])
    gain, leak = 0.2, 0.99
    cmd = np.zeros(K)
    g, l = gain * mode_gain, leak * mode_leak
    for n in range(1, 301):
        integrate(cmd, m, gain, leak, mode_gain, mode_leak)
        if n in (1, 2, 10, 300):
            np.testing.assert_allclose(cmd, -g * m * (1 - l ** n) / (1 - l), rtol=1e-12, atol=1e-15)


def test_a_pure_integrator_ramps_linearly():
    cmd = np.zeros(3)
    m = np.array([0.1, 0.2, 0.3])
    for _ in range(50):
        integrate(cmd, m, 0.1, 1.0, np.ones(3), np.ones(3))
    np.testing.assert_allclose(cmd, -50 * 0.1 * m, rtol=1e-12)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_the_closed_loop_corrects_the_fraction_g_over_1_minus_l_plus_g_of_a_static_error(delay):
    gain, leak = 0.2, 0.99
    d = np.array([0.5, -0.3, 0.1, 0.2, -0.05])  # static disturbance, rad
    li = LeakyIntegrator(K)
    dm, out = identity_modes(), np.zeros((1, K), np.float32)
    history = [np.zeros(K)] * delay  # what the sensor sees lags the DM by `delay` frames
    for _ in range(600):
        residual = d + history[-delay]
        assert li.step(residual.astype(np.float32), gain, leak, np.ones(K), np.ones(K), dm, 10.0, out) == "ok"
        history.append(out[0].astype(np.float64))
    correction = -history[-1] / d
    np.testing.assert_allclose(correction, gain / (1 - leak + gain), rtol=1e-5)  # 95.2 % for the paper


def test_modes_to_dm_is_the_weighted_sum_of_the_modes():
    rng = np.random.default_rng(0)
    dmmodes = rng.standard_normal((12, 50, 50)).astype(np.float32)
    cmd = rng.standard_normal(12)
    cmd[3] = 0.0
    out = np.full((50, 50), 99.0, np.float32)
    modes_to_dm(cmd, dmmodes, out)
    np.testing.assert_allclose(out, np.tensordot(cmd, dmmodes.astype(np.float64), axes=1), rtol=1e-5, atol=1e-5)


def test_clip_stroke_clips_to_the_stroke_and_counts():
    x = np.random.default_rng(1).standard_normal((50, 50)).astype(np.float32)
    expected = np.clip(x, -1.0, 1.0)
    n = clip_stroke(x, 1.0)
    assert n == np.count_nonzero(np.abs(expected) == 1.0) and n > 0
    np.testing.assert_array_equal(x, expected)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, None], ids=["nan", "inf", "-inf", "finite"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_all_finite_agrees_with_numpy(bad, dtype):
    x = np.zeros((7, 3), dtype)
    if bad is not None:
        x[6, 2] = bad
    assert all_finite(x) == bool(np.all(np.isfinite(x)))


@pytest.fixture
def running():
    """An integrator that has run a few frames, with random control modes and a 50x50 output."""
    rng = np.random.default_rng(2)
    li = LeakyIntegrator(12, divergence=3.0)
    dmmodes = (0.01 * rng.standard_normal((12, 50, 50))).astype(np.float32)
    out = np.zeros((50, 50), np.float32)
    for _ in range(5):
        li.step(rng.standard_normal(12).astype(np.float32) * 0.1, 0.2, 0.99, np.ones(12), np.ones(12),
                dmmodes, 1.0, out)
    return li, dmmodes, out


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_residual_is_reported_and_changes_nothing(running, bad):
    li, dmmodes, out = running
    before, before_out = li.cmd.copy(), out.copy()
    modeval = np.full(12, 0.1, np.float32)
    modeval[4] = bad
    assert li.step(modeval, 0.2, 0.99, np.ones(12), np.ones(12), dmmodes, 1.0, out) == "nonfinite"
    np.testing.assert_array_equal(li.cmd, before)
    np.testing.assert_allclose(out, before_out, rtol=1e-6, atol=1e-7)  # the held command's DM map
    assert np.all(np.isfinite(out))


def test_non_finite_control_modes_never_reach_the_dm(running):
    li, dmmodes, out = running
    dmmodes = dmmodes.copy()
    dmmodes[0, 10, 10] = np.nan
    assert li.step(np.zeros(12, np.float32), 0.2, 0.99, np.ones(12), np.ones(12), dmmodes, 1.0, out) == "nonfinite"
    np.testing.assert_array_equal(out, 0.0)
    assert li.hold(dmmodes, 1.0, out) == 0 and np.all(out == 0.0)


def test_a_diverging_command_is_refused_and_reported(running):
    li, dmmodes, out = running
    before = li.cmd.copy()
    big = np.full(12, 100.0, np.float32)  # one step would put the command at ~20 rad RMS > 3
    assert li.step(big, 0.2, 0.99, np.ones(12), np.ones(12), dmmodes, 1.0, out) == "diverged"
    np.testing.assert_array_equal(li.cmd, before)
    assert li.rms <= 3.0


def test_an_output_beyond_the_stroke_is_clipped_and_reported(running):
    li, dmmodes, out = running
    status = li.step(np.full(12, 0.5, np.float32), 0.2, 0.99, np.ones(12), np.ones(12), dmmodes * 100, 0.05, out)
    assert status == "clipped"
    assert np.abs(out).max() == pytest.approx(0.05)


def test_hold_keeps_the_command_and_zero_flattens_the_dm(running):
    li, dmmodes, out = running
    before = li.cmd.copy()
    li.hold(dmmodes, 1.0, out)
    np.testing.assert_array_equal(li.cmd, before)
    np.testing.assert_allclose(out, np.tensordot(before, dmmodes.astype(np.float64), axes=1), atol=1e-6)
    li.zero()
    li.hold(dmmodes, 1.0, out)
    assert li.rms == 0.0 and np.all(out == 0.0)


def test_the_fused_step_equals_the_separate_kernels():
    rng = np.random.default_rng(3)
    cmd = rng.standard_normal(12) * 0.1
    modeval = rng.standard_normal(12).astype(np.float32)
    mg, ml = rng.uniform(0.5, 1.5, 12), rng.uniform(0.95, 1.0, 12)
    dmmodes = rng.standard_normal((12, 50, 50)).astype(np.float32)
    ref_cmd, ref_out = cmd.copy(), np.zeros((50, 50), np.float32)
    integrate(ref_cmd, modeval, 0.3, 0.99, mg, ml)
    modes_to_dm(ref_cmd, dmmodes, ref_out)
    n = clip_stroke(ref_out, 0.5)
    out = np.zeros((50, 50), np.float32)
    code = control_step(cmd, np.zeros(12), modeval, 0.3, 0.99, mg, ml, dmmodes, 0.5, 10.0, out)
    assert STATUS[code] == ("clipped" if n else "ok")
    np.testing.assert_array_equal(cmd, ref_cmd)
    np.testing.assert_array_equal(out, ref_out)


def test_shapes_that_do_not_match_the_integrator_are_refused():
    li = LeakyIntegrator(12)
    with pytest.raises(ValueError, match=r"dmmodes shape \(5, 50, 50\) does not match 12 modes"):
        li.step(np.zeros(12), 0.2, 0.99, np.ones(12), np.ones(12), np.zeros((5, 50, 50)), 1.0, np.zeros((50, 50)))
    with pytest.raises(ValueError, match=r"shape \(11,\) does not match 12 modes"):
        li.step(np.zeros(11), 0.2, 0.99, np.ones(12), np.ones(12), np.zeros((12, 50, 50)), 1.0, np.zeros((50, 50)))
    with pytest.raises(ValueError, match="nmodes 0"):
        LeakyIntegrator(0)
    with pytest.raises(ValueError, match="divergence"):
        LeakyIntegrator(3, divergence=np.nan)
