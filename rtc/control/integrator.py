"""The leaky integrator of ctrl: per-frame kernels into preallocated buffers, and its guards.

Per mode i, ``cmd[i] = leak * mode_leak[i] * cmd[i] - gain * mode_gain[i] * modeval[i]``, then
the DM surface ``out = sum_i cmd[i] * dmmodes[i]``, clipped to +-stroke. ``modeval`` is the
measured modal residual (rad RMS), ``cmd`` the modal command (rad RMS), ``dmmodes`` the control
modes as DM surfaces (um per rad RMS), ``out`` the loop channel (um of surface).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rtc.frame.dm import clip_stroke

__all__ = ["integrate", "modes_to_dm", "clip_stroke", "all_finite", "control_step", "hold", "LeakyIntegrator",
           "STATUS"]

# what LeakyIntegrator.step reports; ctrl opens the loop on "nonfinite" and "diverged"
STATUS = ("ok", "clipped", "nonfinite", "diverged")
OK, CLIPPED, NONFINITE, DIVERGED = range(4)


@njit(nogil=True, cache=True)
def integrate(cmd, modeval, gain, leak, mode_gain, mode_leak):
    """In place, per mode: ``cmd = leak * mode_leak * cmd - gain * mode_gain * modeval``."""
    for i in range(cmd.shape[0]):
        cmd[i] = leak * mode_leak[i] * cmd[i] - gain * mode_gain[i] * modeval[i]


@njit(nogil=True, cache=True)
def modes_to_dm(cmd, dmmodes, out):
    """``out[:, :] = sum_k cmd[k] * dmmodes[k]`` (DM surface from modal command)."""
    npix = out.shape[0] * out.shape[1]
    flat = out.reshape(npix)  # C-contiguous arrays (streams, np.zeros): the inner loop vectorises
    modes = dmmodes.reshape(dmmodes.shape[0], npix)
    flat[:] = 0.0
    for k in range(cmd.shape[0]):
        c = out.dtype.type(cmd[k])  # in the map's precision: float32 SIMD, 2.5x faster than mixed float64
        if c == 0.0:
            continue
        row = modes[k]
        for p in range(npix):
            flat[p] += c * row[p]


@njit(nogil=True, cache=True)
def all_finite(x):
    """True if no element of ``x`` is NaN or infinite."""
    flat = x.reshape(-1)
    for i in range(flat.shape[0]):
        if not np.isfinite(flat[i]):
            return False
    return True


@njit(nogil=True, cache=True)
def control_step(cmd, trial, modeval, gain, leak, mode_gain, mode_leak, dmmodes, stroke, divergence, out):
    """One guarded frame, fused into one call: returns a STATUS code, fills ``out``.

    The update is made into ``trial``; it replaces ``cmd`` only if ``modeval`` is finite and
    the RMS of the new command does not exceed ``divergence``. ``out`` is always written from
    the (possibly unchanged) ``cmd`` and is never non-finite: a non-finite DM map (bad
    ``dmmodes``) is replaced by zeros.
    """
    code = OK
    if not all_finite(modeval):
        code = NONFINITE
    else:
        for i in range(cmd.shape[0]):
            trial[i] = cmd[i]
        integrate(trial, modeval, gain, leak, mode_gain, mode_leak)
        ss = 0.0
        for i in range(trial.shape[0]):
            ss += trial[i] * trial[i]
        n = max(trial.shape[0], 1)
        if not np.isfinite(ss) or np.sqrt(ss / n) > divergence:
            code = DIVERGED
        else:
            for i in range(cmd.shape[0]):
                cmd[i] = trial[i]
    modes_to_dm(cmd, dmmodes, out)
    if not all_finite(out):
        out[:, :] = 0.0
        return NONFINITE
    if clip_stroke(out, stroke) > 0 and code == OK:
        code = CLIPPED
    return code


@njit(nogil=True, cache=True)
def hold(cmd, dmmodes, stroke, out):
    """Open loop, command kept: ``out`` = the command's DM surface, finite, clipped; returns actuators clipped."""
    modes_to_dm(cmd, dmmodes, out)
    if not all_finite(out):
        out[:, :] = 0.0
        return 0
    return clip_stroke(out, stroke)


class LeakyIntegrator:
    """Modal leaky-integrator state with the NaN/inf guard and divergence watchdog.

    Parameters
    ----------
    nmodes : int
        Number of controlled modes.
    divergence : float
        rad RMS of the modal command above which a step is refused and reported "diverged"
        (conf ``control.divergence_rad``).
    """

    def __init__(self, nmodes: int, divergence: float = 3.0):
        if isinstance(nmodes, bool) or not isinstance(nmodes, (int, np.integer)) or nmodes < 1:
            raise ValueError(f"nmodes {nmodes!r} must be an int >= 1")
        if not np.isfinite(divergence) or divergence <= 0:
            raise ValueError(f"divergence {divergence!r} must be a finite number > 0 (rad RMS)")
        self.nmodes = int(nmodes)
        self.divergence = float(divergence)
        self.cmd = np.zeros(self.nmodes)  # float64: the state must not lose precision at leak 0.99
        self._trial = np.zeros(self.nmodes)

    def _check(self, dmmodes: np.ndarray, out: np.ndarray, *vectors: np.ndarray) -> None:
        for v in vectors:  # the kernels do not bounds-check
            if v.shape != (self.nmodes,):
                raise ValueError(f"modeval/mode_gain/mode_leak shape {v.shape} does not match {self.nmodes} modes")
        if dmmodes.ndim != 3 or dmmodes.shape[0] != self.nmodes or dmmodes.shape[1:] != out.shape:
            raise ValueError(f"dmmodes shape {dmmodes.shape} does not match {self.nmodes} modes "
                             f"and the DM output {out.shape}")

    def step(self, modeval: np.ndarray, gain: float, leak: float, mode_gain: np.ndarray,
             mode_leak: np.ndarray, dmmodes: np.ndarray, stroke: float, out: np.ndarray) -> str:
        """Integrate one frame and write the DM surface into ``out``.

        Parameters
        ----------
        modeval : ndarray, shape (nmodes,)
            Measured modal residual, rad RMS.
        gain, leak : float
            Loop gain and leak (1 = pure integrator).
        mode_gain, mode_leak : ndarray, shape (nmodes,)
            Per-mode multipliers of gain and leak.
        dmmodes : ndarray, shape (nmodes, ny, nx)
            Control modes as DM surfaces, um per rad RMS.
        stroke : float
            um, largest |surface| written.
        out : ndarray, shape (ny, nx)
            Written: the DM surface, um, always finite and within +-stroke.

        Returns
        -------
        str
            "ok"; "clipped" (some actuators hit the stroke); "nonfinite" (``modeval`` or the
            DM map had a NaN/inf: the command was not updated; open the loop); "diverged"
            (the command RMS would exceed ``divergence``: not updated; open the loop).
        """
        self._check(dmmodes, out, modeval, mode_gain, mode_leak)
        code = control_step(self.cmd, self._trial, modeval, float(gain), float(leak), mode_gain, mode_leak,
                            dmmodes, float(stroke), self.divergence, out)
        return STATUS[code]

    def hold(self, dmmodes: np.ndarray, stroke: float, out: np.ndarray) -> int:
        """Open loop, command kept: write the current command's DM surface; return actuators clipped."""
        self._check(dmmodes, out)
        return hold(self.cmd, dmmodes, float(stroke), out)

    def zero(self) -> None:
        """Reset the modal command to zero (the DM goes flat on the next write)."""
        self.cmd[:] = 0.0

    @property
    def rms(self) -> float:
        """RMS of the modal command, rad."""
        return float(np.sqrt(np.mean(self.cmd ** 2)))
