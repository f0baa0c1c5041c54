"""A slow drift of the lantern: its transfer matrix turning away from the calibrated one.

``U(t) = U0 expm(i r t H)``, with ``H`` a seeded Hermitian matrix of unit Frobenius norm (drawn
from the Gaussian unitary ensemble), ``r`` the drift rate (conf ``optics.lantern.drift_per_day``,
rad per day) and ``t`` the simulated time in days. It stands for what temperature and alignment do
to a real lantern over days; the stability experiment sets ``t`` and measures the miscalibration.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["drift_generator", "drifted_transfer"]


def drift_generator(n: int, seed: int) -> np.ndarray:
    """A seeded Hermitian (n, n) matrix with unit Frobenius norm."""
    rng = np.random.default_rng([seed, 0xD21F7])
    a = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    h = (a + a.conj().T) / 2
    return h / np.linalg.norm(h)


def drifted_transfer(u0: np.ndarray, rate_per_day: float, days: float, seed: int) -> np.ndarray:
    """The transfer matrix after `days` of drift at `rate_per_day` (rad/day) from `u0`."""
    if not (np.isfinite(days) and np.isfinite(rate_per_day)):
        raise ValueError(f"drift: days {days!r} and rate {rate_per_day!r} must be finite")
    h = drift_generator(u0.shape[0], seed)
    return u0 @ expm(1j * rate_per_day * days * h)
