"""Modal disturbances for DM channel 03: static offsets plus the AR(1) process of Lin et al., appendix A.

Per mode j of a modal basis (DM surfaces, um per rad RMS), one step per camera frame::

    c_j[n] = s_j + z_j[n],    z_j[n+1] = exp(-1/t_c) z_j[n] + a_j sqrt(1 - exp(-2/t_c)) m_j[n]

with s_j the static offset (rad), a_j the stationary RMS of the AR(1) part (rad) and m_j[n] unit
Gaussian draws from a seeded generator (`rtc.control.ar1.AR1` holds the recursion). The surface
written to the DM is sum_j c_j B_j. Everything can be changed between two steps: `retune` keeps
the current state of the process (scaled to a new amplitude), so a change of t_c or a_j is smooth
and the disturbance stays reproducible for a given seed and sequence of changes.
"""

from __future__ import annotations

import numpy as np

from rtc.control.ar1 import AR1

__all__ = ["ModalDisturbance", "derived_seed"]

_SEED_TAG = 0xD157  # keeps the disturbance's draws apart from the other users of loop.seed


def derived_seed(seed: int, generation: int = 0) -> list[int]:
    """The generator seed of the disturbance for a master seed and a re-tuning count."""
    return [int(seed), _SEED_TAG, int(generation)]


def _vector(name: str, value, n: int, lo: float | None = None) -> np.ndarray:
    try:
        v = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    except ValueError:
        raise ValueError(f"ModalDisturbance: {name} has {np.size(value)} values; expected 1 or {n}") from None
    if not np.all(np.isfinite(v)):
        raise ValueError(f"ModalDisturbance: {name} = {value!r} is not finite")
    if lo is not None and np.any(v < lo):
        raise ValueError(f"ModalDisturbance: {name} = {value!r} must be >= {lo} (rad RMS)")
    return v


class ModalDisturbance:
    """A seeded, re-tunable modal disturbance: static offsets plus independent AR(1) processes.

    Parameters
    ----------
    modes : ndarray (n, ny, nx), um per rad RMS
        The basis (rtc.optics.modes.basis).
    tc_frames : float
        AR(1) decorrelation time t_c, frames (> 0).
    amplitude_rad : float or array_like (n,)
        Stationary RMS a_j of each mode's AR(1) part, rad (0: that mode is not driven).
    static_rad : float or array_like (n,)
        Static offset s_j of each mode, rad.
    seed : int
        Master seed (conf.loop.seed); the draws use `derived_seed`.
    """

    def __init__(self, modes: np.ndarray, tc_frames: float, amplitude_rad=0.0, static_rad=0.0, seed: int = 0):
        modes = np.asarray(modes, dtype=np.float32)
        if modes.ndim != 3 or modes.shape[0] < 1:
            raise ValueError(f"ModalDisturbance: modes have shape {modes.shape}; expected (n, ny, nx) with n >= 1")
        self.n = modes.shape[0]
        self.shape = modes.shape[1:]
        self._basis = np.ascontiguousarray(modes.reshape(self.n, -1))
        self._c32 = np.zeros(self.n, np.float32)
        self.seed = int(seed)
        self.static = _vector("static_rad", static_rad, self.n)
        self._tc, self._amp = float(tc_frames), _vector("amplitude_rad", amplitude_rad, self.n, lo=0.0)
        self.restart()

    # ------------------------------------------------------------------ state
    @property
    def tc_frames(self) -> float:
        """AR(1) decorrelation time, frames."""
        return self._tc

    @property
    def amplitude(self) -> np.ndarray:
        """Stationary RMS of each mode's AR(1) part, rad (a copy)."""
        return self._amp.copy()

    @property
    def ar_state(self) -> np.ndarray:
        """The AR(1) part z[n] of the coefficients, rad (a copy)."""
        return self._ar.z.copy()

    def restart(self) -> None:
        """Start again from the seed: the same sequence as a fresh object with the current settings."""
        self._generation = 0
        self._ar = AR1(self.n, self._tc, self._amp, derived_seed(self.seed, 0))

    def retune(self, tc_frames: float | None = None, amplitude_rad=None) -> None:
        """Change t_c and/or the AR(1) amplitudes, keeping the process where it is.

        A mode whose amplitude goes from a to a' > 0 keeps its state scaled by a'/a; a mode that
        was off (a = 0) starts from a fresh stationary draw; a mode turned off goes to 0.
        """
        tc = self._tc if tc_frames is None else float(tc_frames)
        amp = self._amp if amplitude_rad is None else _vector("amplitude_rad", amplitude_rad, self.n, lo=0.0)
        if tc == self._tc and np.array_equal(amp, self._amp):
            return
        self._generation += 1
        new = AR1(self.n, tc, amp, derived_seed(self.seed, self._generation))  # validates tc
        was_on = self._amp > 0
        scale = np.divide(amp, self._amp, out=np.zeros(self.n), where=was_on)
        new.z[was_on] = self._ar.z[was_on] * scale[was_on]
        self._ar, self._tc, self._amp = new, tc, amp.copy()

    def set_static(self, static_rad) -> None:
        """Replace the static offsets, rad (one value or n)."""
        self.static = _vector("static_rad", static_rad, self.n)

    # ------------------------------------------------------------------ stepping
    def step(self, coeffs: np.ndarray, surface: np.ndarray) -> None:
        """Advance one frame: write the coefficients c[n] (n,) rad and the surface (ny, nx) um.

        The first call gives c[0] = s + z[0] with z[0] a draw of the stationary distribution.
        """
        coeffs[...] = self._ar.z
        coeffs += self.static
        self._c32[...] = coeffs
        np.dot(self._c32, self._basis, out=surface.reshape(-1))
        self._ar.step()

    def surface_of(self, coeffs: np.ndarray) -> np.ndarray:
        """The DM surface (ny, nx) um of modal coefficients (n,) rad."""
        return (np.asarray(coeffs, np.float32) @ self._basis).reshape(self.shape)
