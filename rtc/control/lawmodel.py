"""Each control law's modelled rejection and residual, in discrete time with a delay of D frames.

With ``modeval = e + v``, ``e[n] = x[n] + u[n - D]`` the true residual (`rtc.control.laws`):

* integrator ``u = l u z^-1 - g y``:  h_rej = (1 - l z^-1) / (1 - l z^-1 + g z^-D),
  noise transfer h_n = -g z^-D / (1 - l z^-1 + g z^-D);
* a law on the pseudo-open loop, ``u = F(z) pol`` (LQG, predictor):  h_rej = 1 + z^-D F,
  h_n = z^-D F.

The residual variance of a mode is ``q sum_k (h_rej * H_x)_k^2 + r sum_k (h_n)_k^2`` over the
impulse responses (exact: a discrete Lyapunov equation of each filter's state space), H_x = 1 / (1 - a1 z^-1 - a2 z^-2) the
disturbance model (`rtc.control.ident.ARModel`); the measured ``modeval`` adds r. Transfer
functions are pairs (b, a) of polynomials in z^-1. The integrator's h_rej is the discrete form of
the paper's appendix-B model (`rtc.control.tf.rejection`) with tau = (D - 1/2) Te and no sinc.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import linalg, signal

from rtc.control.ident import ARModel

__all__ = ["integrator_tfs", "pol_law_tfs", "lqg_filter", "predictor_filter", "residual_variance",
           "rejection_power", "best_integrator_gain", "law_tfs"]



def _delay(D: int) -> np.ndarray:
    z = np.zeros(D + 1)
    z[D] = 1.0
    return z


def integrator_tfs(gain: float, leak: float, delay: int):
    """(h_rej, h_n) of the leaky integrator, each (b, a) in z^-1."""
    den = np.zeros(max(delay, 1) + 1)
    den[0], den[1] = 1.0, -leak
    den[delay] += gain
    return (np.array([1.0, -leak]), den), (-gain * _delay(delay), den)


def pol_law_tfs(fb: np.ndarray, fa: np.ndarray, delay: int):
    """(h_rej, h_n) of a law u = F pol, F = fb / fa (polynomials in z^-1)."""
    zfb = np.convolve(_delay(delay), fb)
    num = np.zeros(max(len(zfb), len(fa)))
    num[:len(fa)] += fa
    num[:len(zfb)] += zfb
    return (num, np.asarray(fa, float)), (zfb, np.asarray(fa, float))


def lqg_filter(A: np.ndarray, K: np.ndarray, G: np.ndarray):
    """F(z) of one mode's LQG law (pol -> u), (b, a) in z^-1.

    s[n] = M s[n-1] + K pol[n] with M = (I - K C) A, u[n] = -G s[n].
    """
    C = np.array([[1.0, 0.0]])
    M = (np.eye(2) - np.outer(K, C)) @ A
    b, a = signal.ss2tf(M, K.reshape(2, 1), -(G @ M).reshape(1, 2), np.array([[-(G @ K)]]))
    return np.asarray(b).ravel(), np.asarray(a).ravel()


def predictor_filter(coef_mode: np.ndarray):
    """F(z) = -sum_k h_k z^-k of one mode's (diagonal) predictor weights (P,)."""
    return -np.asarray(coef_mode, float), np.array([1.0])


def _stable(a: np.ndarray) -> bool:
    a = np.trim_zeros(np.asarray(a, float), "b")
    return len(a) <= 1 or bool(np.all(np.abs(np.roots(a)) < 1.0))


def _energy(b, a) -> float:
    """sum_k h_k^2 of the impulse response of b / a (stable), exactly: a discrete Lyapunov equation."""
    b, a = np.atleast_1d(np.asarray(b, float)), np.trim_zeros(np.atleast_1d(np.asarray(a, float)), "b")
    if len(a) == 1:
        return float(np.dot(b, b)) / a[0] ** 2
    m = max(len(a), len(b))
    with warnings.catch_warnings():  # the leading zeros of a delay z^-D are expected
        warnings.simplefilter("ignore", signal.BadCoefficients)
        A, B, C, Dd = signal.tf2ss(np.pad(b, (0, m - len(b))), np.pad(a, (0, m - len(a))))
    W = linalg.solve_discrete_lyapunov(A, B @ B.T)
    return float(Dd[0, 0] ** 2 + (C @ W @ C.T)[0, 0])


def residual_variance(tfs, model: ARModel, mode: int = 0) -> float:
    """Variance (rad^2) of the true residual e of one mode under a law's (h_rej, h_n); inf if unstable."""
    (rb, ra), (nb, na) = tfs
    if not (_stable(ra) and _stable(na)):
        return float("inf")
    xa = np.array([1.0, -model.a1[mode], -model.a2[mode]])
    return model.q[mode] * _energy(rb, np.convolve(ra, xa)) + model.r[mode] * _energy(nb, na)


def rejection_power(tf, f_hz: np.ndarray, rate_hz: float) -> np.ndarray:
    """|H(e^{2 pi i f / rate})|^2 of a (b, a) pair at the frequencies f (Hz)."""
    b, a = tf
    _, h = signal.freqz(b, a, worN=2 * np.pi * np.asarray(f_hz, float) / rate_hz)
    return np.abs(h) ** 2


def best_integrator_gain(model: ARModel, delay: int, leak: float = 1.0, mode: int = 0,
                         gains: np.ndarray | None = None) -> tuple[float, float]:
    """The gain (of a scan) minimising the integrator's modelled residual variance: (gain, variance)."""
    gains = np.linspace(0.01, 1.0, 100) if gains is None else np.asarray(gains, float)
    v = np.array([residual_variance(integrator_tfs(g, leak, delay), model, mode) for g in gains])
    i = int(np.argmin(v))
    return float(gains[i]), float(v[i])


def law_tfs(st, mode: int):
    """(h_rej, h_n) of the law active in a `rtc.control.laws.LawState`, for one mode (per-mode laws)."""
    from rtc.control import laws

    law, D = int(st.cfg[laws.C_LAW]), int(st.cfg[laws.C_DELAY])
    if law == laws.INTEGRATOR:
        return integrator_tfs(st.fpar[laws.F_GAIN] * st.mode_gain[mode], st.fpar[laws.F_LEAK] * st.mode_leak[mode], D)
    if law == laws.LQG:
        return pol_law_tfs(*lqg_filter(st.A[mode], st.K[mode], st.G[mode]), D)
    off = np.delete(st.coef[mode], mode, axis=1)
    if np.any(off != 0):
        raise ValueError("law_tfs: the predictor uses other modes' past (across=True); its model is not per mode")
    return pol_law_tfs(*predictor_filter(st.coef[mode, :, mode]), D)
