"""Hadamard probing of the DM's actuators, decoded to a zonal response matrix.

The actuators "of the pupil" are those whose influence function puts at least `threshold` (1e-4)
of the largest actuator's weight on the pupil (intensity-weighted): 1692 of 2500 on the default
bench, 2048 probes. The default keeps the edge actuators whose tails reach the pupil: at 2e-2
(1576 actuators, the same 2048 probes) the response of the conf's Hadamard basis, which drives
every actuator, is off by 10%; at 1e-4 by 1% (and Zernike, LWE by < 1%).
Probe k sets each of them to ``+-u`` (the sign from column j of a Hadamard matrix,
`rtc.control.pushpull.hadamard_probes`), with ``u = lambda / (4 pi)`` um per unit amplitude so
that unit amplitude is one radian of phase at the actuator's peak. The push-pull response to the
probes decodes (``R_zonal = R_h P / nprobes``) to the response per um of each actuator, from which
the response of any modal basis follows: ``R_basis = R_zonal @ modes[:, actuators].T``.
"""

from __future__ import annotations

import numpy as np

from rtc.control.pushpull import hadamard_decode, hadamard_probes

__all__ = ["pupil_actuators", "HadamardPlan"]


def pupil_actuators(model, threshold: float = 1e-4) -> np.ndarray:
    """Flat indices (into the 50x50 grid) of the actuators that act on the pupil.

    Parameters
    ----------
    threshold : float
        Fraction of the largest actuator's pupil weight (sum over the pupil of intensity x
        influence^2) an actuator needs to be probed.
    """
    if not 0 < threshold < 1:
        raise ValueError(f"actuator threshold {threshold!r} must be in (0, 1)")
    inten = model.amplitude ** 2                      # (N, N), rows = y
    b2 = model.influence ** 2                         # (N, nact) 1-D influence, separable
    weight = b2.T @ inten @ b2                        # (nact_y, nact_x)
    return np.flatnonzero(weight.ravel() >= threshold * weight.max())


class HadamardPlan:
    """Probe surfaces for a Hadamard calibration of the pupil's actuators, and their decoding.

    Parameters
    ----------
    model : rtc.optics.OpticalModel
    threshold : float
        See `pupil_actuators`.
    """

    def __init__(self, model, threshold: float = 1e-4):
        self.dm_shape = model.dm_shape
        self.actuators = pupil_actuators(model, threshold)
        self.patterns = hadamard_probes(self.actuators.size)          # (nprobes, nact) +-1
        self.um_per_unit = model.wavelength_um / (4 * np.pi)          # um of surface per rad at the peak

    @property
    def nprobes(self) -> int:
        return self.patterns.shape[0]

    def surfaces(self) -> np.ndarray:
        """Probe surfaces for unit amplitude, (nprobes, 50, 50) float32 um."""
        out = np.zeros((self.nprobes, self.dm_shape[0] * self.dm_shape[1]), np.float32)
        out[:, self.actuators] = self.patterns * self.um_per_unit
        return out.reshape(self.nprobes, *self.dm_shape)

    def zonal(self, rm_probes: np.ndarray) -> np.ndarray:
        """Response per um of each probed actuator, (19, nactuators), from the probes' (19, nprobes)."""
        return hadamard_decode(rm_probes, self.patterns) / self.um_per_unit

    def basis_rm(self, rm_zonal: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """Response to each mode (um surfaces, (n, 50, 50)), (19, n), from the zonal matrix."""
        coeffs = np.asarray(modes, np.float64).reshape(modes.shape[0], -1)[:, self.actuators]
        return rm_zonal @ coeffs.T
