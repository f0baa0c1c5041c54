"""Control matrices from a response matrix: Tikhonov pseudo-inverse and SVD control modes.

Conventions: a response matrix ``R`` (nsig x nmodes) maps modal amplitudes (rad RMS of each
basis mode) to WFS signals (normalised, reference-subtracted lantern fluxes); a control
matrix (nmodes x nsig) maps a signal back to modal amplitudes (what mvm computes per frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["tikhonov_pinv", "svd_control_modes", "ControlModes"]


def _check_rmat(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 2 or 0 in R.shape:
        raise ValueError(f"response matrix must be 2-D (nsig x nmodes) and non-empty, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        bad = np.argwhere(~np.isfinite(R))[0]
        raise ValueError(f"response matrix has a non-finite value at [{bad[0]}, {bad[1]}] (signal, mode)")
    if not np.any(R):
        raise ValueError("response matrix is all zeros: no mode moved the sensor")
    return R


def tikhonov_pinv(R: np.ndarray, reg: float = 0.1, relative: bool = True) -> np.ndarray:
    """Tikhonov-regularised pseudo-inverse of a response matrix.

    Computes ``(R^T R + lam^2 I)^-1 R^T`` through the SVD ``R = U S V^T`` as
    ``V diag(s / (s^2 + lam^2)) U^T``: singular values well above ``lam`` are inverted
    (1/s), those well below are attenuated (s/lam^2) instead of amplified.

    Parameters
    ----------
    R : ndarray, shape (nsig, nmodes)
        Response matrix, signal per rad RMS of each mode.
    reg : float
        Regularisation. With ``relative`` (the default, the conf's ``control.regularisation``),
        ``lam = reg * s_max``: reg = 0.1 (Lin et al.) damps modes whose singular value is
        below a tenth of the largest. Otherwise ``lam = reg`` in the units of ``R``.
    relative : bool
        Whether ``reg`` is relative to the largest singular value.

    Returns
    -------
    ndarray, shape (nmodes, nsig)
        Control matrix, rad RMS of each mode per unit signal.
    """
    R = _check_rmat(R)
    if not np.isfinite(reg) or reg < 0:
        raise ValueError(f"regularisation {reg!r} must be a finite number >= 0")
    U, s, Vt = np.linalg.svd(R, full_matrices=False)
    lam = reg * s[0] if relative else reg
    with np.errstate(divide="ignore", invalid="ignore"):
        filt = np.where(s > 0, s / (s * s + lam * lam), 0.0)
    if lam == 0:  # plain pseudo-inverse: drop numerically null directions
        filt[s <= s[0] * max(R.shape) * np.finfo(float).eps] = 0.0
    return (Vt.T * filt) @ U.T


@dataclass(frozen=True)
class ControlModes:
    """SVD control modes of a response matrix.

    Attributes
    ----------
    cmat : ndarray, shape (k, nsig)
        Maps a WFS signal to control-mode amplitudes (rad RMS).
    dmmodes : ndarray, shape (k, ny, nx)
        Each control mode as a DM surface for unit amplitude (units of ``modes_dm``, um).
    coefficients : ndarray, shape (k, nmodes)
        Each control mode as coefficients of the input basis (rows of V^T; orthonormal).
    singular_values : ndarray, shape (min(nsig, nmodes),)
        All singular values of ``R``, descending.
    kept : int
        Number of control modes k.
    """

    cmat: np.ndarray
    dmmodes: np.ndarray
    coefficients: np.ndarray
    singular_values: np.ndarray
    kept: int


def svd_control_modes(R: np.ndarray, modes_dm: np.ndarray, keep: int | None = None,
                      threshold: float | None = None) -> ControlModes:
    """Control modes: the right singular vectors of ``R``, as DM shapes, with their control matrix.

    With ``R = U S V^T``, control mode i is the basis combination ``V[:, i]``: its DM shape is
    ``sum_j V[j, i] modes_dm[j]`` and the sensor sees it as ``s_i U[:, i]``, so the control
    matrix ``diag(1/s_i) U_k^T`` returns its amplitude exactly. Lin et al. keep 12 modes of 20
    Zernikes.

    Parameters
    ----------
    R : ndarray, shape (nsig, nmodes)
        Response matrix of the basis ``modes_dm``.
    modes_dm : ndarray, shape (nmodes, ny, nx)
        The basis modes as DM surfaces per rad RMS, um.
    keep : int, optional
        Keep the ``keep`` largest singular values.
    threshold : float, optional
        Keep singular values >= ``threshold * s_max`` (0 < threshold <= 1). With ``keep`` too,
        the smaller of the two counts. With neither, every non-null singular value.

    Returns
    -------
    ControlModes
    """
    R = _check_rmat(R)
    modes_dm = np.asarray(modes_dm)
    if modes_dm.ndim != 3 or modes_dm.shape[0] != R.shape[1]:
        raise ValueError(f"modes_dm must be (nmodes, ny, nx) with nmodes = {R.shape[1]} (columns of R), "
                         f"got shape {modes_dm.shape}")
    U, s, Vt = np.linalg.svd(R, full_matrices=False)
    k = int(np.count_nonzero(s > s[0] * max(R.shape) * np.finfo(float).eps))
    if threshold is not None:
        if not (0 < threshold <= 1):
            raise ValueError(f"SVD threshold {threshold!r} must be in (0, 1] (fraction of the largest singular value)")
        k = min(k, int(np.count_nonzero(s >= threshold * s[0])))
    if keep is not None:
        if isinstance(keep, bool) or not isinstance(keep, (int, np.integer)) or not 1 <= keep <= len(s):
            raise ValueError(f"keep={keep!r} control modes: must be an int in [1, {len(s)}] (min(nsig, nmodes))")
        if keep > k:
            raise ValueError(f"keep={keep} control modes but only {k} singular values are above the "
                             f"threshold / numerically non-zero (s/s_max = {np.round(s / s[0], 4).tolist()})")
        k = keep
    coeffs = Vt[:k]
    cmat = U[:, :k].T / s[:k, None]
    out_dtype = np.result_type(modes_dm.dtype, np.float32)
    dmmodes = np.tensordot(coeffs, modes_dm.astype(np.float64), axes=1).astype(out_dtype, copy=False)
    return ControlModes(cmat=cmat, dmmodes=dmmodes, coefficients=coeffs, singular_values=s, kept=k)
