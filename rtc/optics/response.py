"""The linear response of the lantern at a flat DM: its linear range and its rank.

The quantities the model reports, as functions both the tests and docs/model.md use.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["linear_range", "singular_values", "sensed_count"]


def linear_range(model: Any, mode: np.ndarray, tol: float = 0.1, step: float = 0.02,
                 kind: str = "estimate") -> float:
    """Largest amplitude, rad RMS, up to which the sensor stays within ``tol`` of linear.

    With f the normalised port fluxes, f0 at a flat DM and j = df/da the Jacobian column:

    - ``kind="estimate"``: the single-mode estimate a_hat = j . (f(a) - f0) / |j|^2 (what a
      linear reconstructor returns for a pure mode) is within tol of a: |a_hat - a| <= tol |a|;
    - ``kind="response"``: the whole flux vector is within tol of linear:
      |f(a) - f0 - j a| <= tol |j a| (stricter: the quadratic term of every port counts).

    The scan goes outwards in steps of ``step`` in both signs and stops at the first failure.
    """
    jac = model.jacobian(mode[None])[:, 0]
    p0 = model.ports(np.zeros(model.dm_shape))
    p0 = p0 / p0.sum()
    good = 0.0
    for a in np.arange(step, 3.0 + step / 2, step):
        for sgn in (1, -1):
            p = model.ports(sgn * a * mode)
            df = p / p.sum() - p0
            if kind == "estimate":
                bad = abs(jac @ df / (jac @ jac) - sgn * a) > tol * a
            else:
                bad = np.linalg.norm(df - sgn * a * jac) > tol * a * np.linalg.norm(jac)
            if bad:
                return good
        good = float(a)
    return good


def singular_values(model: Any, modes: np.ndarray) -> np.ndarray:
    """Singular values of the normalised-flux Jacobian (19 x n) of ``modes``, largest first."""
    return np.linalg.svd(model.jacobian(modes), compute_uv=False)


def sensed_count(model: Any, modes: np.ndarray, threshold: float) -> int:
    """Degrees of freedom sensed: singular values above ``threshold`` times the largest.

    The threshold is relative: a direction whose response is below it needs 1/threshold times
    the probe amplitude of the best-sensed direction for the same signal-to-noise ratio.
    """
    s = singular_values(model, modes)
    return int(np.sum(s > threshold * s[0]))
