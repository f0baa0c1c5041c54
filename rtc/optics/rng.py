"""Seeded random numbers for the camera kernel, in numba (no allocation, no global state).

xoshiro256** (Blackman and Vigna 2018) with its 4-word state in a uint64 array owned by the
kernel, so the camera's noise is reproducible from loop.seed and independent of any other numba
or numpy generator in the process. Normal deviates by the Marsaglia polar method; Poisson
deviates by inversion (used below `POISSON_NORMAL_ABOVE` expected counts only, see kernel.py).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["seed_state", "next_u64", "uniform", "normal_pair", "poisson_small"]

SEED_STREAM_NOISE = 4  # SeedSequence([loop.seed, 4]) seeds the detector noise


def seed_state(seed: int, stream: int = SEED_STREAM_NOISE) -> np.ndarray:
    """A fresh xoshiro256** state (4 uint64, never all zero) from a seed and a stream number."""
    state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(4, np.uint64)
    if not state.any():
        state[0] = np.uint64(1)
    return state


@nb.njit(nogil=True, cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@nb.njit(nogil=True, cache=True)
def next_u64(s):
    """Next 64 random bits; advances the state array ``s`` (4 uint64) in place."""
    result = _rotl(s[1] * np.uint64(5), 7) * np.uint64(9)
    t = s[1] << np.uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@nb.njit(nogil=True, cache=True)
def uniform(s):
    """Uniform float64 in [0, 1) with 53 random bits."""
    return np.float64(next_u64(s) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(nogil=True, cache=True)
def normal_pair(s):
    """Two independent standard normal deviates (Marsaglia polar method)."""
    while True:
        u = 2.0 * uniform(s) - 1.0
        v = 2.0 * uniform(s) - 1.0
        r = u * u + v * v
        if 0.0 < r < 1.0:
            f = np.sqrt(-2.0 * np.log(r) / r)
            return u * f, v * f


@nb.njit(nogil=True, cache=True)
def poisson_small(s, lam):
    """Poisson deviate of mean ``lam`` by inversion (exact; cost ~ lam, use for small lam)."""
    u = uniform(s)
    p = np.exp(-lam)
    cdf = p
    k = 0
    while u > cdf and k < 1000:
        k += 1
        p *= lam / k
        cdf += p
    return k
