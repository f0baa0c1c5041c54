"""Control matrices: Tikhonov pseudo-inverse and SVD control modes, against independent formulas."""

import numpy as np
import pytest

from rtc.control import svd_control_modes, tikhonov_pinv


def matrix_with_singular_values(s, nsig=19, nmodes=None, seed=0):
    """R = U diag(s) V^T with random orthonormal U, V: its SVD is known by construction."""
    rng = np.random.default_rng(seed)
    nmodes = nmodes or len(s)
    U, _ = np.linalg.qr(rng.standard_normal((nsig, nsig)))
    V, _ = np.linalg.qr(rng.standard_normal((nmodes, nmodes)))
    S = np.zeros((nsig, nmodes))
    S[:len(s), :len(s)] = np.diag(s)
    return U @ S @ V.T, U, V


def test_without_regularisation_it_is_the_moore_penrose_inverse():
    R = np.random.default_rng(1).standard_normal((19, 5))
    np.testing.assert_allclose(tikhonov_pinv(R, reg=0.0), np.linalg.pinv(R), atol=1e-12)
    np.testing.assert_allclose(tikhonov_pinv(R, reg=0.0) @ R, np.eye(5), atol=1e-12)


@pytest.mark.parametrize("reg,relative", [(0.1, True), (0.3, True), (0.05, False)])
def test_it_equals_the_regularised_normal_equations(reg, relative):
    R = np.random.default_rng(2).standard_normal((19, 12)) * np.linspace(1, 0.01, 12)
    lam = reg * np.linalg.norm(R, 2) if relative else reg
    expected = np.linalg.solve(R.T @ R + lam ** 2 * np.eye(12), R.T)
    np.testing.assert_allclose(tikhonov_pinv(R, reg=reg, relative=relative), expected, atol=1e-10)


def test_weak_modes_are_attenuated_by_the_filter_s_over_s2_plus_lambda2():
    s = np.array([2.0, 1.0, 0.02])
    R, U, V = matrix_with_singular_values(s, nmodes=3)
    C = tikhonov_pinv(R, reg=0.1)  # lam = 0.2
    got = np.linalg.svd(C, compute_uv=False)
    np.testing.assert_allclose(np.sort(got), np.sort(s / (s ** 2 + 0.04)), rtol=1e-12)


def test_relative_regularisation_scales_with_the_response_and_absolute_does_not():
    R = np.random.default_rng(3).standard_normal((19, 5))
    np.testing.assert_allclose(tikhonov_pinv(10 * R, 0.1), tikhonov_pinv(R, 0.1) / 10, rtol=1e-10)
    assert not np.allclose(tikhonov_pinv(10 * R, 0.5, relative=False), tikhonov_pinv(R, 0.5, relative=False) / 10)


@pytest.mark.parametrize("R,reg,expect", [
    (np.zeros(19), 0.1, "2-D"),
    (np.full((19, 5), np.nan), 0.1, r"non-finite value at \[0, 0\]"),
    (np.zeros((19, 5)), 0.1, "all zeros"),
    (np.ones((19, 5)), -0.1, "regularisation -0.1"),
    (np.ones((19, 5)), np.nan, "regularisation nan"),
])
def test_bad_inputs_are_refused_by_name(R, reg, expect):
    with pytest.raises(ValueError, match=expect):
        tikhonov_pinv(R, reg)


@pytest.fixture
def rank12():
    """A 19 x 20 response of rank 12 (like 20 Zernikes on the 19-port lantern) and its DM basis."""
    rng = np.random.default_rng(4)
    R = rng.standard_normal((19, 12)) @ rng.standard_normal((12, 20))
    modes = rng.standard_normal((20, 50, 50)).astype(np.float32)
    return R, modes


def test_svd_keeps_every_non_null_mode_by_default(rank12):
    R, modes = rank12
    cm = svd_control_modes(R, modes)
    assert cm.kept == 12 and cm.cmat.shape == (12, 19) and cm.dmmodes.shape == (12, 50, 50)
    assert cm.singular_values.shape == (19,)


def test_the_control_matrix_returns_the_amplitude_of_each_control_mode(rank12):
    R, modes = rank12
    cm = svd_control_modes(R, modes)
    # applying control mode i with amplitude a means basis coefficients a * coefficients[i]
    amplitudes = np.random.default_rng(5).standard_normal(12)
    signal = R @ (cm.coefficients.T @ amplitudes)
    np.testing.assert_allclose(cm.cmat @ signal, amplitudes, atol=1e-10)
    np.testing.assert_allclose(cm.coefficients @ cm.coefficients.T, np.eye(12), atol=1e-12)


def test_control_modes_are_the_right_singular_vectors_as_dm_shapes(rank12):
    R, modes = rank12
    cm = svd_control_modes(R, modes, keep=3)
    for i in range(3):
        expected = np.einsum("j,jyx->yx", cm.coefficients[i], modes.astype(np.float64))
        np.testing.assert_allclose(cm.dmmodes[i], expected, rtol=1e-5, atol=1e-5)
        # a right singular vector: R^T R v = s^2 v
        v = cm.coefficients[i]
        np.testing.assert_allclose(R.T @ R @ v, cm.singular_values[i] ** 2 * v, rtol=1e-9, atol=1e-9)
    assert cm.dmmodes.dtype == np.float32


def test_a_threshold_keeps_singular_values_above_a_fraction_of_the_largest():
    s = np.array([1.0, 0.5, 0.2, 0.09, 0.01])
    R, _, _ = matrix_with_singular_values(s, nmodes=5)
    modes = np.ones((5, 4, 4))
    assert svd_control_modes(R, modes, threshold=0.1).kept == 3
    assert svd_control_modes(R, modes, threshold=0.1, keep=2).kept == 2
    with pytest.raises(ValueError, match="keep=4 .*only 3"):
        svd_control_modes(R, modes, threshold=0.1, keep=4)


@pytest.mark.parametrize("kwargs,expect", [
    (dict(keep=0), r"keep=0 .*\[1, 5\]"),
    (dict(keep=2.0), "keep=2.0"),
    (dict(threshold=1.5), "threshold 1.5"),
])
def test_bad_svd_selections_are_refused(kwargs, expect):
    R = np.random.default_rng(6).standard_normal((19, 5))
    with pytest.raises(ValueError, match=expect):
        svd_control_modes(R, np.ones((5, 4, 4)), **kwargs)


def test_a_basis_that_does_not_match_the_response_is_refused():
    with pytest.raises(ValueError, match=r"nmodes = 5 .*\(4, 4, 4\)"):
        svd_control_modes(np.ones((19, 5)), np.ones((4, 4, 4)))
