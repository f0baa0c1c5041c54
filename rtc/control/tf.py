"""The modelled rejection transfer function of a leaky-integrator AO loop (Lin et al., appendix B).

    h_rej(f) = [1 + g sinc(Te f) exp(-i pi f (Te + 2 tau)) / (1 - l exp(-2 i pi Te f))]^-1

with ``sinc(x) = sin(pi x) / (pi x)``, ``g`` the modal gain, ``l`` the modal leak (1: pure
integrator), ``Te`` the detector integration time and ``tau`` the loop latency. The
sinc(Te f) exp(-i pi f Te) factor is the detector's integration over one frame; exp(-2 i pi f tau)
the latency. The measured rejection is the ratio of closed- to open-loop PSDs, |h_rej|^2.

`exposure` is that integration factor, sinc(Te f) exp(-i pi f Te), or, for a camera that sums S
DM samples a period / S apart (camsim's band camera, ``optics.exposure_samples``), its discrete
form, which tends to appendix B's as S grows; S = 1 (a camera that samples one instant) is 1.
`rejection(..., samples=S)` uses it in place of appendix B's.
"""

from __future__ import annotations

import numpy as np

__all__ = ["exposure", "rejection", "static_rejection", "static_residual", "zero_db_frequency"]


def _check(gain: float, leak: float, Te: float | None = None, tau: float | None = None) -> None:
    if not (np.isfinite(gain) and gain > 0):
        raise ValueError(f"gain {gain!r} must be a finite number > 0")
    if not (np.isfinite(leak) and 0 <= leak <= 1):
        raise ValueError(f"leak {leak!r} must be in [0, 1]")
    if Te is not None and not (np.isfinite(Te) and Te > 0):
        raise ValueError(f"integration time Te={Te!r} s must be > 0")
    if tau is not None and not (np.isfinite(tau) and tau >= 0):
        raise ValueError(f"latency tau={tau!r} s must be >= 0")


def exposure(f: float | np.ndarray, Te: float, samples: int | None = None) -> complex | np.ndarray:
    """The detector's exposure as a filter on the wavefront: the mean over the exposure ending at the sample.

    ``samples=None``: appendix B's continuous integration over Te, sinc(Te f) exp(-i pi f Te).
    ``samples=S``: the mean of S samples at t - j Te / S, j = 0..S-1,
    sin(pi f Te) / (S sin(pi f Te / S)) exp(-i pi f Te (S - 1) / S) (1 for S = 1, appendix B's as S -> inf).
    """
    f = np.asarray(f, dtype=np.float64)
    if samples is None:
        e = np.sinc(Te * f) * np.exp(-1j * np.pi * f * Te)
    else:
        if int(samples) != samples or samples < 1:
            raise ValueError(f"exposure samples={samples!r} must be an integer >= 1 (or None: continuous)")
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.sinc(Te * f) / np.sinc(Te * f / samples)  # = sin(pi f Te) / (S sin(pi f Te / S))
        e = np.where(np.isfinite(a), a, 1.0) * np.exp(-1j * np.pi * f * Te * (samples - 1) / samples)
    return complex(e) if e.ndim == 0 else e


def rejection(f: float | np.ndarray, gain: float, leak: float, Te: float, tau: float,
              samples: int | None = None) -> complex | np.ndarray:
    """Complex rejection transfer function h_rej(f).

    Parameters
    ----------
    f : float or ndarray
        Temporal frequency, Hz.
    gain : float
        Modal loop gain g.
    leak : float
        Modal leak l (1 = pure integrator).
    Te : float
        Detector integration time, s (1/frame rate; 1e-3 for the paper).
    tau : float
        Loop latency, s (2.7e-3 in the paper).
    samples : int or None
        The camera's exposure (`exposure`): None, appendix B's integration over Te; S, the mean of
        S DM samples within the frame (1: one instant).

    Returns
    -------
    complex or ndarray of complex
        h_rej(f); |h_rej| < 1 means the loop rejects, > 1 amplifies. For l = 1 at f = 0
        the value is 0 (a pure integrator rejects static errors completely).
    """
    _check(gain, leak, Te, tau)
    f = np.asarray(f, dtype=np.float64)
    z = np.exp(-2j * np.pi * Te * f)
    num = gain * exposure(f, Te, samples) * np.exp(-2j * np.pi * f * tau)
    den = 1 - leak * z
    with np.errstate(divide="ignore", invalid="ignore"):
        h = den / (den + num)  # = 1 / (1 + num/den), finite where den = 0 (f = 0, l = 1)
    return complex(h) if h.ndim == 0 else h


def static_rejection(gain: float, leak: float) -> float:
    """h_rej(0) = (1 - l) / (1 - l + g): the fraction of a static error left by the loop."""
    _check(gain, leak)
    return (1 - leak) / (1 - leak + gain)


def static_residual(gain: float, leak: float, cmat: np.ndarray, rm: np.ndarray, a: np.ndarray,
                    coefficients: np.ndarray | None = None) -> np.ndarray:
    """The modal residual the leaky integrator leaves of a static aberration ``a``, with the loop's matrices.

    The loop measures ``s = rm (a + c)`` and commands ``c <- l c - g cmat s``; its fixed point leaves
    ``r = a + c = (1 - l) ((1 - l) I + g cmat rm)^-1 a``. With ``cmat rm = I`` it is
    `static_rejection` times ``a``; a regularised ``cmat`` (``cmat rm != I``) leaves more.

    With ``coefficients`` ``D`` the control modes are combinations ``D`` of the basis modes ``rm``
    responds to (SVD control modes: ``D = V_k^T``, `rtc.control.cmat.ControlModes.coefficients`),
    and ``a`` and the residual are in that basis: the loop commands ``c`` in the control modes,
    ``s = rm (a + D^T c)``, and the fixed point leaves
    ``r = a - g D^T ((1 - l) I + g cmat rm D^T)^-1 cmat rm a``. The part of ``a`` outside the
    control modes' span is not corrected, and what the loop puts there instead is not ``a``'s.

    Parameters
    ----------
    cmat : ndarray (nmodes, nsig)
        The control matrix the loop runs with (control-mode amplitude per signal unit).
    rm : ndarray (nsig, nmodes), or (nsig, nbasis) with ``coefficients``
        The interaction (response) matrix: signal per rad RMS of each control (or basis) mode.
    a : ndarray (nmodes,), or (nbasis,) with ``coefficients``
        The aberration in the control (or basis) modes, rad RMS each.
    coefficients : ndarray (nmodes, nbasis), optional
        The control modes as combinations of the basis modes (each row one control mode).
    """
    _check(gain, leak)
    cmat, rm, a = (np.asarray(x, np.float64) for x in (cmat, rm, a))
    if coefficients is None:
        cr = cmat @ rm
        if cr.shape[0] != cr.shape[1] or cr.shape[0] != np.size(a):
            raise ValueError(f"cmat {np.shape(cmat)} @ rm {np.shape(rm)} must be square of the size of a ({np.size(a)})")
        n = cr.shape[0]
        return (1 - leak) * np.linalg.solve((1 - leak) * np.eye(n) + gain * cr, a)
    d = np.asarray(coefficients, np.float64)
    if d.ndim != 2 or cmat.shape[0] != d.shape[0] or rm.shape[1] != d.shape[1] or d.shape[1] != np.size(a) \
            or cmat.shape[1] != rm.shape[0]:
        raise ValueError(f"cmat {cmat.shape}, rm {rm.shape}, coefficients {d.shape} and a {np.shape(a)} must be "
                         "(nmodes, nsig), (nsig, nbasis), (nmodes, nbasis) and (nbasis,)")
    n = d.shape[0]
    c = -gain * np.linalg.solve((1 - leak) * np.eye(n) + gain * (cmat @ rm @ d.T), cmat @ (rm @ a))
    return a + d.T @ c


def zero_db_frequency(gain: float, leak: float, Te: float, tau: float, samples: int | None = None) -> float:
    """Lowest frequency where |h_rej| = 1 (0 dB): below it the loop rejects, above it amplifies.

    Found by scanning up to the Nyquist frequency 1/(2 Te) and refining with Brent's method.

    Returns
    -------
    float
        Hz.

    Raises
    ------
    ValueError
        If |h_rej| never reaches 1 below Nyquist.
    """
    from scipy.optimize import brentq  # here: ctrl imports rtc.control, never this (scipy costs its start)

    _check(gain, leak, Te, tau)

    def excess(f: float) -> float:
        return abs(rejection(f, gain, leak, Te, tau, samples)) - 1.0

    grid = np.linspace(0.0, 0.5 / Te, 2001)[1:]
    vals = np.abs(rejection(grid, gain, leak, Te, tau, samples)) - 1.0
    above = np.nonzero(vals >= 0)[0]
    if len(above) == 0:
        raise ValueError(f"|h_rej| stays below 1 up to Nyquist ({0.5 / Te:g} Hz) for gain {gain}, leak {leak}")
    i = above[0]
    if i == 0:
        return float(brentq(excess, 1e-9 / Te, grid[0]))
    return float(brentq(excess, grid[i - 1], grid[i], xtol=1e-9))
