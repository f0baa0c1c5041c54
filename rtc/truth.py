"""What only a simulation knows: the true residual wavefront on the DM.

On a bench the residual is read off the WFS; here the sum of all DM channels (``dm{NN}disp``) is
the whole wavefront error (the disturbances are injected on the DM), so its pupil phase RMS is the
true residual, independent of the sensor and of the loop's own estimate.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ResidualMeter"]


class ResidualMeter:
    """Pupil-phase RMS (piston removed, rad) of DM surfaces, through the optical model."""

    def __init__(self, model):
        self.model = model

    def rms_rad(self, surface_um: np.ndarray) -> float:
        phase = np.asarray(self.model.phase_from_surface(np.asarray(surface_um, np.float32)), np.float64)
        phase = phase[np.isfinite(phase)] if phase.ndim == 1 else phase
        return float(np.std(phase))

    def modal_rad(self, surface_um: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """Least-squares amplitudes (rad RMS) of `modes` (n, ny, nx) in a surface, on the actuators."""
        a = modes.reshape(modes.shape[0], -1).astype(np.float64)
        coef, *_ = np.linalg.lstsq(a.T, np.asarray(surface_um, np.float64).ravel(), rcond=None)
        return coef
