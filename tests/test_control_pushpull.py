"""Push-pull response estimation and Hadamard decoding, on a synthetic sensor with a known response."""

import numpy as np
import pytest

from rtc.control import hadamard_decode, hadamard_probes, response_matrix


def sensor(R, Q, offset):
    """A sensor with linear response R, a quadratic term Q (per mode) and a reference offset."""
    return lambda a: R @ a + Q @ (a * a) + offset


@pytest.fixture
def bench():
    rng = np.random.default_rng(7)
    R = rng.standard_normal((19, 6))
    return R, sensor(R, 0.5 * rng.standard_normal((19, 6)), rng.standard_normal(19))


def record(s, nmodes, amp, cycles=3, rng=None, noise=0.0):
    plus = np.empty((nmodes, cycles, 19))
    minus = np.empty_like(plus)
    for k in range(nmodes):
        e = np.zeros(nmodes)
        e[k] = amp
        for c in range(cycles):
            plus[k, c] = s(e) + (noise * rng.standard_normal(19) if noise else 0)
            minus[k, c] = s(-e) + (noise * rng.standard_normal(19) if noise else 0)
    return plus, minus


def test_push_pull_recovers_the_linear_response_despite_a_quadratic_term(bench):
    R, s = bench
    plus, minus = record(s, 6, 0.05)
    np.testing.assert_allclose(response_matrix(plus, minus, 0.05), R, atol=1e-12)
    push_only = (plus[:, 0] - s(np.zeros(6))).T / 0.05
    assert not np.allclose(push_only, R, atol=1e-3)  # what push-pull is for


def test_cycles_are_averaged(bench):
    R, s = bench
    rng = np.random.default_rng(8)
    plus, minus = record(s, 6, 0.05, cycles=400, rng=rng, noise=0.01)
    # noise per element of the estimate: 0.01 / sqrt(400) * sqrt(2) / (2 * 0.05) = 0.007
    err = response_matrix(plus, minus, 0.05) - R
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(0.01 * np.sqrt(2) / 20 / 0.1, rel=0.1)


def test_hadamard_probes_are_orthogonal_plus_minus_one_patterns():
    P = hadamard_probes(19)
    assert P.shape == (32, 19) and set(np.unique(P)) == {-1.0, 1.0}
    np.testing.assert_array_equal(P.T @ P, 32 * np.eye(19))


def test_hadamard_decoding_recovers_the_zonal_response():
    rng = np.random.default_rng(9)
    R_zonal = rng.standard_normal((19, 19))
    P = hadamard_probes(19)
    s = sensor(R_zonal, np.zeros((19, 19)), rng.standard_normal(19))
    plus = np.array([s(0.05 * p) for p in P])[:, None, :]
    minus = np.array([s(-0.05 * p) for p in P])[:, None, :]
    R_had = response_matrix(plus, minus, 0.05)
    np.testing.assert_allclose(hadamard_decode(R_had, P), R_zonal, atol=1e-12)


@pytest.mark.parametrize("plus,minus,amp,expect", [
    (np.zeros((3, 19)), np.zeros((3, 18)), 0.05, "differ in shape"),
    (np.zeros(19), np.zeros(19), 0.05, r"\(nprobes, ..., nsig\)"),
    (np.zeros((3, 19)), np.zeros((3, 19)), 0.0, "amplitude 0.0"),
    (np.full((3, 19), np.nan), np.zeros((3, 19)), 0.05, "push recording of probe 0"),
])
def test_bad_recordings_are_refused(plus, minus, amp, expect):
    with pytest.raises(ValueError, match=expect):
        response_matrix(plus, minus, amp)


def test_non_orthogonal_probes_are_refused():
    with pytest.raises(ValueError, match="not orthogonal"):
        hadamard_decode(np.zeros((19, 4)), np.ones((4, 3)))
