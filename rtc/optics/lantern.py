"""The photonic lantern: its few-mode entrance, LP modes, and the 19x19 transfer matrix.

The entrance is a step-index fiber. Its LP_lm mode is guided above the cutoff V_c(l, m): the
(m-1)-th zero of J_1 for l = 0 (V_c(0,1) = 0) and the m-th zero of J_(l-1) for l >= 1; modes with
l >= 1 come as a cos/sin pair. The model picks V in the middle of the interval where exactly
`ports` modes are guided (for 19: 8.417 < V < 8.654, so V = 8.536), then the core radius from
V = 2 pi a NA / lambda. The principal modes of the lantern (the fields in the focal plane that
each light exactly one output port) are the LP modes mixed by a unitary U: port amplitudes
a = U @ c_LP.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import special

__all__ = ["lp_cutoffs", "v_number_for", "core_radius_m", "haar_unitary", "load_unitary",
           "check_unitary", "check_transfer", "UNITARY_TOLERANCE"]

UNITARY_TOLERANCE = 1e-6  # max |U^H U - I| accepted for a transfer matrix
SEED_STREAM_UNITARY = 3   # SeedSequence([loop.seed, 3]) draws the Haar unitary


def lp_cutoffs(max_l: int = 12, max_m: int = 6) -> list[tuple[float, int, int, int]]:
    """Cutoff V numbers of the LP modes, sorted: (V_c, l, m, multiplicity)."""
    out = []
    for l in range(max_l + 1):
        for m in range(1, max_m + 1):
            if l == 0:
                vc = 0.0 if m == 1 else float(special.jn_zeros(1, m - 1)[-1])
            else:
                vc = float(special.jn_zeros(l - 1, m)[-1])
            out.append((vc, l, m, 1 if l == 0 else 2))
    return sorted(out)


def v_number_for(modes: int) -> tuple[float, float, float]:
    """The V number admitting exactly ``modes`` LP modes (orientations counted separately).

    Returns
    -------
    v : float
        The middle of the admitting interval.
    v_low, v_high : float
        The interval (cutoffs of the last admitted and the first excluded mode group).
    """
    count = 0
    cutoffs = lp_cutoffs()
    for i, (vc, _, _, mult) in enumerate(cutoffs):
        count += mult
        nxt = cutoffs[i + 1][0]
        if count == modes and nxt > vc:
            return 0.5 * (vc + nxt), vc, nxt
        if count > modes:
            break
    raise ValueError(f"optics.lantern.ports = {modes}: no step-index V number guides exactly that many "
                     "LP modes (counts go 1, 3, 6, 8, 10, 12, 15, 17, 19, 21, ...)")


def core_radius_m(v: float, wavelength_m: float, na: float) -> float:
    """Core radius, m, of a step-index fiber with normalised frequency ``v``."""
    return v * wavelength_m / (2 * np.pi * na)


def haar_unitary(n: int, seed: int) -> np.ndarray:
    """A Haar-random n x n unitary, reproducible from the loop seed (complex128)."""
    from scipy.stats import unitary_group

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SEED_STREAM_UNITARY]))
    return unitary_group.rvs(n, random_state=rng).astype(np.complex128)


def _square_finite(u: np.ndarray, n: int, what: str) -> np.ndarray:
    """A transfer matrix as complex128, checked to be (n, n) and finite."""
    u = np.asarray(u)
    if u.shape != (n, n):
        raise ValueError(f"{what}: transfer matrix has shape {u.shape}; expected ({n}, {n})")
    u = u.astype(np.complex128)
    if not np.all(np.isfinite(u)):
        raise ValueError(f"{what}: transfer matrix has non-finite entries")
    return u


def check_unitary(u: np.ndarray, n: int, what: str) -> np.ndarray:
    """Validate a transfer matrix: shape (n, n), finite, unitary to UNITARY_TOLERANCE."""
    u = _square_finite(u, n, what)
    err = float(np.abs(u.conj().T @ u - np.eye(n)).max())
    if err > UNITARY_TOLERANCE:
        raise ValueError(f"{what}: transfer matrix is not unitary (max |U^H U - I| = {err:.2e} > "
                         f"{UNITARY_TOLERANCE:g})")
    return u


def check_transfer(u: np.ndarray, n: int, what: str, lossy: bool = False) -> np.ndarray:
    """Validate a transfer matrix: unitary (``lossy`` False), or a lossy lantern's contraction (``lossy``
    True: shape (n, n), finite, largest singular value <= 1 + UNITARY_TOLERANCE: no port gains light)."""
    if not lossy:
        return check_unitary(u, n, what)
    u = _square_finite(u, n, what)
    top = float(np.linalg.norm(u, 2))
    if top > 1 + UNITARY_TOLERANCE:
        raise ValueError(f"{what}: transfer matrix amplifies light (largest singular value {top:.6f} > 1)")
    return u


def load_unitary(path: str | Path, n: int) -> np.ndarray:
    """Read a transfer matrix from a .npy file and validate it."""
    p = Path(path)
    try:
        u = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"optics.lantern.transfer = {str(path)!r}: cannot read a .npy array ({exc})") from None
    return check_unitary(u, n, f"optics.lantern.transfer = {str(path)!r}")
