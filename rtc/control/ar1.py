"""The AR(1) modal disturbance of Lin et al., appendix A.

    z_j[n+1] = exp(-1/t_c) z_j[n] + a_j sqrt(1 - exp(-2/t_c)) m[n],    m[n] ~ N(0, 1)

Stationary: each mode has RMS a_j and lag-k autocorrelation exp(-k/t_c). The paper uses
t_c = 1000 frames, a_j = 0.05 rad RMS on the first 7 non-piston Zernikes, at 1 kHz.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AR1"]


class AR1:
    """Independent AR(1) processes, one per mode, started in their stationary distribution.

    Parameters
    ----------
    n : int
        Number of modes.
    tc_frames : float
        Decorrelation time t_c, frames (> 0).
    amplitude_rad : float or array_like, shape (n,)
        Stationary RMS a_j of each mode, rad.
    seed : int
        Seed of the Gaussian draws (numpy default_rng).
    """

    def __init__(self, n: int, tc_frames: float, amplitude_rad: float | np.ndarray, seed: int):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"AR1: number of modes n={n!r} must be an int >= 1")
        if not (np.isfinite(tc_frames) and tc_frames > 0):
            raise ValueError(f"AR1: tc_frames={tc_frames!r} must be a finite number > 0 (frames)")
        try:
            amp = np.broadcast_to(np.asarray(amplitude_rad, dtype=np.float64), (n,)).copy()
        except ValueError:
            raise ValueError(f"AR1: amplitude_rad={amplitude_rad!r} must be one value or n={n} values") from None
        if not np.all(np.isfinite(amp)) or np.any(amp < 0):
            raise ValueError(f"AR1: amplitude_rad={amplitude_rad!r} must be finite and >= 0 (rad RMS)")
        self.n, self.tc_frames, self.amplitude = int(n), float(tc_frames), amp
        self.decay = float(np.exp(-1.0 / tc_frames))
        self._drive = amp * np.sqrt(-np.expm1(-2.0 / tc_frames))  # a sqrt(1 - e^{-2/tc}), accurate for large tc
        self._rng = np.random.default_rng(seed)
        self._m = np.empty(self.n)
        self.z = amp * self._rng.standard_normal(self.n)  # a draw of the stationary distribution

    def step(self, out: np.ndarray | None = None) -> np.ndarray:
        """Advance one frame; write the new amplitudes (rad) into ``out`` (n,) and return it."""
        self._rng.standard_normal(out=self._m)
        z = self.z
        z *= self.decay
        self._m *= self._drive
        z += self._m
        if out is None:
            return z.copy()
        out[...] = z
        return out

    def run(self, nframes: int) -> np.ndarray:
        """The next ``nframes`` steps as an array (nframes, n), rad (for experiments and tests)."""
        out = np.empty((nframes, self.n))
        for i in range(nframes):
            self.step(out[i])
        return out
