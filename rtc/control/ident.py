"""Identification for the control laws, from telemetry: pseudo-open loop, AR models, predictors, LQG gains.

With the conventions of `rtc.control.laws` (``modeval[n] = x[n] + u[n - D] + v[n]``):

* `pseudo_open_loop`: pol[n] = modeval[n] - modecmd[n - D], the disturbance plus noise;
* `fit_ar`: per mode, an AR(1) or AR(2) process plus white measurement noise,
  ``x[n] = a1 x[n-1] + a2 x[n-2] + w[n]``, var w = q, var v = r, fitted to the pol series by the
  Whittle likelihood (the periodogram against S(w) = q / |1 - a1 e^-iw - a2 e^-2iw|^2 + r);
* `lqg_gains`: the steady-state Kalman gain of that model (scipy.linalg.solve_discrete_are) and
  the D-step prediction row C A^D used by the LQG law;
* `min_variance`: the smallest residual variance any causal law can reach on that model with
  the delay D: var(x[n+D] | pol up to n) = C (A^D P_f A^D' + sum_{k<D} A^k Q A^k') C';
* `fit_predictor`: least-squares linear predictor of pol[n + D] from the last P frames (per
  mode, or across modes), which converges to the Wiener predictor of x[n + D].
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import linalg, optimize

__all__ = ["ARModel", "pseudo_open_loop", "fit_ar", "lqg_gains", "min_variance", "fit_predictor",
           "ar_matrices"]


class ARModel(NamedTuple):
    """Per-mode AR(2) (a2 = 0: AR(1)) disturbance plus white measurement noise; arrays (n,)."""

    a1: np.ndarray
    a2: np.ndarray
    q: np.ndarray  # driving-noise variance, rad^2
    r: np.ndarray  # measurement-noise variance, rad^2

    @property
    def variance(self) -> np.ndarray:
        """Stationary variance of x, rad^2 (AR(2) formula; AR(1): q / (1 - a1^2))."""
        a1, a2 = self.a1, self.a2
        return self.q * (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1 ** 2))

    @classmethod
    def ar1(cls, tc_frames, rms_rad, noise_rad=0.0, n: int = 1) -> ARModel:
        """The paper's AR(1) (appendix A): a = exp(-1/t_c), stationary RMS ``rms_rad``, noise RMS."""
        a = np.full(n, np.exp(-1.0 / np.asarray(tc_frames, float)))
        q = np.broadcast_to(np.asarray(rms_rad, float) ** 2 * (1 - a ** 2), (n,)).copy()
        return cls(a, np.zeros(n), q, np.full(n, float(noise_rad) ** 2))


def _check_series(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: expected a finite (frames, modes) array; got shape {np.shape(x)}")
    return x


def pseudo_open_loop(modeval: np.ndarray, modecmd: np.ndarray, delay: int) -> np.ndarray:
    """pol[n] = modeval[n] - modecmd[n - D] for n >= D: (frames - D, modes), rad.

    ``modecmd[k]`` is the command ctrl wrote after frame k (the ``{loop}_modecmd`` stream, frame by
    frame with ``{loop}_modeval``).
    """
    y, u = _check_series("pseudo_open_loop modeval", modeval), _check_series("pseudo_open_loop modecmd", modecmd)
    if y.shape != u.shape:
        raise ValueError(f"pseudo_open_loop: modeval {y.shape} and modecmd {u.shape} differ")
    if not (isinstance(delay, (int, np.integer)) and 1 <= delay < len(y)):
        raise ValueError(f"pseudo_open_loop: delay {delay!r} must be an int in [1, {len(y) - 1}]")
    return y[delay:] - u[:-delay]


def ar_matrices(model: ARModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode state matrices of the AR(2) state [x[n], x[n-1]]: A (n, 2, 2), Q (n, 2, 2)."""
    n = len(model.a1)
    A = np.zeros((n, 2, 2))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0] = model.a1, model.a2, 1.0
    Q = np.zeros((n, 2, 2))
    Q[:, 0, 0] = model.q
    return A, Q


# |partial autocorrelation| <= this: tanh of a large parameter rounds to exactly 1 in float64, a
# unit root whose variance (a discrete Lyapunov equation) is singular; a near-random-walk series
# (a slow mode over a short record) drives the fit there
K_MAX = 1.0 - 1e-9


def _ar_from_params(theta: np.ndarray, order: int) -> tuple[float, float, float, float]:
    k1 = float(np.clip(np.tanh(theta[0]), -K_MAX, K_MAX))
    k2 = float(np.clip(np.tanh(theta[1]), -K_MAX, K_MAX)) if order == 2 else 0.0
    q, r = np.exp(theta[order]), np.exp(theta[order + 1])
    return k1 * (1 - k2), k2, q, r


def _whittle(theta, w_cos, w_cos2, per, order):
    a1, a2, q, r = _ar_from_params(theta, order)
    # |1 - a1 e^-iw - a2 e^-2iw|^2 expanded
    den = 1 + a1 ** 2 + a2 ** 2 - 2 * a1 * (1 - a2) * w_cos - 2 * a2 * w_cos2
    s = q / den + r
    return float(np.sum(np.log(s) + per / s))


def _starts(x: np.ndarray, order: int) -> list[np.ndarray]:
    """Starting points of the Whittle fit: noise-free modified Yule-Walker (lags >= 2), two noise levels."""
    T = len(x)
    r = np.array([np.dot(x[k:], x[:T - k]) / T for k in range(5)])
    if order == 1:
        a1, a2 = np.clip(r[2] / r[1] if r[1] != 0 else 0.0, -0.9999, 0.9999), 0.0
    else:  # r3 = a1 r2 + a2 r1, r4 = a1 r3 + a2 r2: white noise only touches r0
        try:
            a1, a2 = np.linalg.solve([[r[2], r[1]], [r[3], r[2]]], [r[3], r[4]])
        except np.linalg.LinAlgError:
            a1, a2 = 0.0, 0.0
    k2 = float(np.clip(a2, -0.9999, 0.9999))
    k1 = float(np.clip(a1 / (1 - k2), -0.9999, 0.9999))
    k = [np.arctanh(k1)] + ([np.arctanh(k2)] if order == 2 else [])
    a1, a2 = k1 * (1 - k2), k2
    den = (1 + a2) * ((1 - a2) ** 2 - a1 ** 2) / (1 - a2)  # var x = q / den
    starts = []
    for noise in (0.5, 0.05, 0.001):  # fraction of r0 taken as measurement noise
        q = max(r[0] * (1 - noise) * den, 1e-30)
        starts.append(np.array(k + [np.log(q), np.log(noise * r[0] + 1e-30)]))
    return starts


def fit_ar(pol: np.ndarray, order: int = 1) -> ARModel:
    """AR(``order``) plus white noise per mode, fitted to pseudo-open-loop series by Whittle likelihood.

    Parameters
    ----------
    pol : ndarray (frames, modes) or (frames,)
        Pseudo-open-loop series, rad (`pseudo_open_loop`); the mean is removed.
    order : 1 or 2
    """
    if order not in (1, 2):
        raise ValueError(f"fit_ar: order {order!r} must be 1 or 2")
    x = _check_series("fit_ar", pol)
    T = len(x)
    if T < 256:
        raise ValueError(f"fit_ar: {T} frames is too short (>= 256)")
    x = x - x.mean(axis=0)
    X = np.fft.rfft(x, axis=0)
    per = (np.abs(X) ** 2 / T)[1:-1]  # periodogram per sample, frequencies 1..T/2-1
    w = 2 * np.pi * np.arange(1, per.shape[0] + 1) / T
    wc, wc2 = np.cos(w), np.cos(2 * w)
    out = np.zeros((4, x.shape[1]))
    for j in range(x.shape[1]):
        best = None
        for theta0 in _starts(x[:, j], order):
            res = optimize.minimize(_whittle, theta0, args=(wc, wc2, per[:, j], order), method="Nelder-Mead",
                                    options={"xatol": 1e-8, "fatol": 1e-7, "maxiter": 6000, "maxfev": 12000})
            if best is None or res.fun < best.fun:
                best = res
        out[:, j] = _ar_from_params(best.x, order)
    return ARModel(*out)


def lqg_gains(model: ARModel, delay: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steady-state Kalman gains of each mode's model and the LQG prediction row.

    Returns
    -------
    A : (n, 2, 2)   the AR(2) transition
    K : (n, 2)      Kalman gain of the filtered state, P C' (C P C' + r)^-1
    G : (n, 2)      C A^D: the command is u = -G x_hat[n|n]
    P : (n, 2, 2)   the one-step prediction covariance solving the DARE
    """
    A, Q = ar_matrices(model)
    n = len(model.a1)
    K, G, P = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2, 2))
    C = np.array([[1.0, 0.0]])
    for i in range(n):
        r = max(float(model.r[i]), 1e-12 * max(float(model.q[i]), 1e-30))  # a noiseless model still needs R > 0
        Qi = Q[i] + np.diag([0.0, 1e-14 * model.q[i]])  # the lag state is driven by nothing: keep it PSD-regular
        P[i] = linalg.solve_discrete_are(A[i].T, C.T, Qi, np.array([[r]]))
        K[i] = (P[i] @ C.T / (C @ P[i] @ C.T + r)).ravel()
        G[i] = (C @ np.linalg.matrix_power(A[i], delay)).ravel()
    return A, K, G, P


def min_variance(model: ARModel, delay: int) -> np.ndarray:
    """Per-mode minimum residual variance (rad^2) of any causal law with delay D on this model."""
    A, Q = ar_matrices(model)
    _, K, _, P = lqg_gains(model, delay)
    out = np.zeros(len(model.a1))
    C = np.array([1.0, 0.0])
    for i in range(len(out)):
        Pf = P[i] - np.outer(K[i], C @ P[i])  # filtered covariance (I - K C) P
        AD = np.linalg.matrix_power(A[i], delay)
        S = AD @ Pf @ AD.T
        Ak = np.eye(2)
        for _ in range(delay):
            S += Ak @ Q[i] @ Ak.T
            Ak = A[i] @ Ak
        out[i] = S[0, 0]
    return out


def fit_predictor(pol: np.ndarray, delay: int, order: int, across: bool = False, reg: float = 1e-6) -> np.ndarray:
    """Least-squares predictor of pol[n + D] from pol[n - k], k < P: weights (n, P, n).

    Parameters
    ----------
    pol : ndarray (frames, modes)
        Pseudo-open-loop telemetry, rad (the last N seconds of it).
    delay : int
        D, frames ahead to predict.
    order : int
        P, past frames per mode.
    across : bool
        False: each mode from its own past (diagonal weights); True: from every mode's past.
    reg : float
        Ridge regularisation, relative to the mean regressor power.
    """
    x = _check_series("fit_predictor", pol)
    T, n = x.shape
    rows = T - delay - order + 1
    if rows < 10 * order * (n if across else 1):
        raise ValueError(f"fit_predictor: {T} frames are too few for order {order}, delay {delay}"
                         f"{' across ' + str(n) + ' modes' if across else ''}")
    coef = np.zeros((n, order, n))
    # regressors: column k of lagged[j] is pol[t - k, j] for t = order-1 .. T-delay-1
    lagged = np.stack([x[order - 1 - k: order - 1 - k + rows] for k in range(order)], axis=1)  # (rows, P, n)
    target = x[order - 1 + delay: order - 1 + delay + rows]  # (rows, n)
    if across:
        R = lagged.reshape(rows, order * n)
        M = R.T @ R
        M += reg * np.trace(M) / M.shape[0] * np.eye(M.shape[0])
        W = np.linalg.solve(M, R.T @ target)  # (P n, n)
        coef[...] = W.reshape(order, n, n).transpose(2, 0, 1)
    else:
        for i in range(n):
            R = lagged[:, :, i]
            M = R.T @ R
            M += reg * np.trace(M) / order * np.eye(order)
            coef[i, :, i] = np.linalg.solve(M, R.T @ target[:, i])
    return coef
