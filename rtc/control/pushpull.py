"""Response-matrix estimation from push-pull probes, and Hadamard decoding.

For each probe k a calibration applies +a then -a of mode k (after settling, averaging a few
frames each, over several cycles); the response is ``(s(+a) - s(-a)) / 2a``, which cancels the
even (quadratic) part of the sensor's response, the one that dominates the error of a single push.
"""

from __future__ import annotations

import numpy as np

__all__ = ["response_matrix", "hadamard_probes", "hadamard_decode"]


def response_matrix(plus: np.ndarray, minus: np.ndarray, amplitude: float) -> np.ndarray:
    """Response matrix from push-pull recordings.

    Parameters
    ----------
    plus, minus : ndarray, shape (nprobes, ..., nsig)
        WFS signals recorded with +amplitude and -amplitude of each probe. Any axes between
        the first and the last (cycles, frames) are averaged.
    amplitude : float
        Probe amplitude a (rad RMS of the mode), > 0.

    Returns
    -------
    ndarray, shape (nsig, nprobes)
        Signal per rad RMS of each probe.
    """
    plus, minus = np.asarray(plus, dtype=np.float64), np.asarray(minus, dtype=np.float64)
    if plus.shape != minus.shape:
        raise ValueError(f"push and pull recordings differ in shape: {plus.shape} vs {minus.shape}")
    if plus.ndim < 2:
        raise ValueError(f"recordings must be (nprobes, ..., nsig), got shape {plus.shape}")
    if not (np.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"probe amplitude {amplitude!r} must be a finite number > 0 (rad RMS)")
    for name, rec in (("push", plus), ("pull", minus)):
        if not np.all(np.isfinite(rec)):
            probe = int(np.argwhere(~np.isfinite(rec))[0][0])
            raise ValueError(f"{name} recording of probe {probe} has a non-finite signal")
    axes = tuple(range(1, plus.ndim - 1))
    diff = (plus - minus).mean(axis=axes) if axes else plus - minus
    return (diff / (2.0 * amplitude)).T


def hadamard_probes(n: int) -> np.ndarray:
    """Hadamard probe patterns for ``n`` zonal elements (actuators or modes).

    Returns
    -------
    ndarray, shape (nprobes, n)
        +-1 patterns: the first ``n`` columns of the Hadamard matrix of order
        ``nprobes`` = the smallest power of two >= n. Columns are orthogonal: P^T P = nprobes I.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"number of zonal elements n={n!r} must be an int >= 1")
    order = 1 << (int(n) - 1).bit_length()
    from scipy.linalg import hadamard  # here: ctrl imports rtc.control, never this

    return hadamard(order).astype(np.float64)[:, :n]


def hadamard_decode(R_hadamard: np.ndarray, probes: np.ndarray) -> np.ndarray:
    """Zonal response matrix from the response to Hadamard probes.

    Probe k applies the zonal pattern ``probes[k]``, so ``R_hadamard = R_zonal @ probes.T``;
    since ``probes.T @ probes = nprobes I``, ``R_zonal = R_hadamard @ probes / nprobes``.

    Parameters
    ----------
    R_hadamard : ndarray, shape (nsig, nprobes)
        Response per unit amplitude of each probe pattern.
    probes : ndarray, shape (nprobes, n)
        The patterns (``hadamard_probes(n)``).

    Returns
    -------
    ndarray, shape (nsig, n)
    """
    R_hadamard, probes = np.asarray(R_hadamard, dtype=np.float64), np.asarray(probes, dtype=np.float64)
    if R_hadamard.ndim != 2 or probes.ndim != 2 or R_hadamard.shape[1] != probes.shape[0]:
        raise ValueError(f"R_hadamard (nsig, nprobes) {R_hadamard.shape} and probes (nprobes, n) "
                         f"{probes.shape} do not match")
    gram = probes.T @ probes
    if not np.allclose(gram, probes.shape[0] * np.eye(probes.shape[1])):
        raise ValueError("probe patterns are not orthogonal +-1 columns (use hadamard_probes)")
    return R_hadamard @ probes / probes.shape[0]
