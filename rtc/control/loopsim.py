"""A plain closed-loop model for the control laws: delay D frames, white measurement noise, in process.

Per frame n: ``modeval[n] = x[n] + u[n - D] + v[n]``; the law (the same compiled
`rtc.control.laws.law_control_step` ctrl runs, onto a dummy 1x1 DM, in a compiled loop) makes u[n]
from it. Used by the tests and by ``rtc exp control`` for each law's simulated residual beside its model.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from rtc.control import laws

__all__ = ["Run", "simulate", "replay", "ar_series"]


class Run(NamedTuple):
    """A simulated run, each (frames, modes), rad."""

    modeval: np.ndarray  # measured residual e + v
    modecmd: np.ndarray  # the command applied after each frame
    residual: np.ndarray  # true residual e = x + u[n - D]
    codes: np.ndarray    # the guard's STATUS code per frame (int64)


def ar_series(model, frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, v): a stationary AR(2)/AR(1) disturbance and white noise of an `ARModel`, (frames, n)."""
    from scipy import signal

    rng = np.random.default_rng(seed)
    n = len(model.a1)
    burn = int(20 / max(1e-6, float(np.min(1 - np.abs(model.a1 + model.a2))))) + 100
    burn = min(burn, 200_000)
    w = rng.standard_normal((frames + burn, n)) * np.sqrt(model.q)
    x = np.empty((frames, n))
    for i in range(n):
        x[:, i] = signal.lfilter([1.0], [1.0, -model.a1[i], -model.a2[i]], w[:, i])[burn:]
    v = rng.standard_normal((frames, n)) * np.sqrt(model.r)
    return x, v


@njit(nogil=True, cache=True)
def _close(st, x, v, switch_at, switch_to, ramp_left, divergence, modeval, modecmd, residual, codes):
    T, n = x.shape
    D = st.cfg[laws.C_DELAY]
    dmmodes = np.zeros((n, 1, 1), np.float32)
    out = np.zeros((1, 1), np.float32)
    trial = np.zeros(n)
    y = np.zeros(n, np.float32)
    applied = np.zeros((T + D, n))  # applied[k + D] = u[k]; before the start: the command in place
    for k in range(D):
        applied[k] = st.cmd
    s = 0
    for k in range(T):
        if s < switch_at.shape[0] and switch_at[s] == k:  # laws.set_law, compiled
            if switch_to[s] != st.cfg[laws.C_LAW] and switch_to[s] != laws.INTEGRATOR:
                st.cfg[laws.C_LEFT] = ramp_left
            st.cfg[laws.C_LAW] = switch_to[s]
            s += 1
        for i in range(n):
            residual[k, i] = x[k, i] + applied[k, i]
            y[i] = residual[k, i] + v[k, i]
        codes[k] = laws.law_control_step(st, trial, y, dmmodes, 1e9, divergence, out)
        for i in range(n):
            applied[k + D, i] = st.cmd[i]
            modeval[k, i] = y[i]
            modecmd[k, i] = st.cmd[i]


def simulate(st, x: np.ndarray, v: np.ndarray, switch: dict | None = None, divergence: float = 1e9) -> Run:
    """Close the loop of law state ``st`` on disturbance ``x`` and noise ``v`` (frames, n).

    ``switch`` maps a frame number to a law name, switched to (as `laws.set_law` does) before
    that frame.
    """
    x = np.ascontiguousarray(x, np.float64)
    v = np.ascontiguousarray(v, np.float64)
    if x.shape != v.shape or x.ndim != 2 or x.shape[1] != st.cmd.shape[0]:
        raise ValueError(f"simulate: x {x.shape} and v {v.shape} must be (frames, {st.cmd.shape[0]})")
    T, n = x.shape
    items = sorted((switch or {}).items())
    at = np.array([k for k, _ in items], np.int64)
    to = np.array([laws.law_id(name) for _, name in items], np.int64)
    rec = Run(np.empty((T, n)), np.empty((T, n)), np.empty((T, n)), np.empty(T, np.int64))
    _close(st, x, v, at, to, int(st.cfg[laws.C_RAMP]), float(divergence), *rec)
    return rec


@njit(nogil=True, cache=True)
def _replay(st, modeval, modecmd, proposed):
    y = np.zeros(modeval.shape[1], np.float32)
    trial = np.zeros(modeval.shape[1])
    for k in range(modeval.shape[0]):
        y[:] = modeval[k]
        laws.law_step(st, y, trial)
        proposed[k] = trial
        st.cmd[:] = modecmd[k]
        laws.law_commit(st)


def replay(st, modeval: np.ndarray, modecmd: np.ndarray) -> np.ndarray:
    """Run a law on recorded telemetry: the command it proposes after each frame (frames, n).

    Each frame the law sees the recorded ``modeval`` and then takes the recorded ``modecmd`` as
    the command applied (so its pseudo-open loop is that of the recording, whatever law made it).
    """
    y = np.ascontiguousarray(modeval, np.float64)
    u = np.ascontiguousarray(modecmd, np.float64)
    if y.shape != u.shape or y.ndim != 2 or y.shape[1] != st.cmd.shape[0]:
        raise ValueError(f"replay: modeval {y.shape} and modecmd {u.shape} must be (frames, {st.cmd.shape[0]})")
    out = np.empty_like(y)
    _replay(st, y, u, out)
    return out
