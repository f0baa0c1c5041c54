"""ctrl's control laws as per-frame numba functions on one state bundle: integrator, LQG, predictor.

Conventions (those of `rtc.control.integrator`): ``modeval[n]`` is the modal residual measured at
frame n (rad RMS), ``cmd`` the modal command (rad RMS) that the DM adds, and a command computed
after frame n is first seen by frame n + D (D whole frames, the loop delay of the latency
experiment: ``tau = (D - 1/2) Te``). So

    modeval[n] = x[n] + u[n - D] + v[n],     pol[n] = modeval[n] - u[n - D]

with x the disturbance, v the measurement noise and pol the pseudo-open-loop measurement, which
every law reconstructs each frame from the commands it actually applied (a ring of the last D).

The laws, per mode i (all share ``cmd``, the last applied command):

* ``integrator``: ``u = leak * mode_leak * cmd - gain * mode_gain * modeval`` (incremental);
* ``lqg``: a steady-state Kalman filter on an AR(2) state ``s = [x[n], x[n-1]]`` (AR(1): a2 = 0)
  fed with pol, ``s+ = A s; s = s+ + K (pol - s+[0])``, and ``u = -C A^D s`` (the minimum-variance
  prediction of x[n + D]; gains from `rtc.control.ident.lqg_gains`);
* ``predictive``: a linear predictor of x[n + D] from the last P pseudo-open-loop frames of every
  mode, ``u_i = -sum_k sum_j coef[i, k, j] pol[n - k, j]`` (per-mode fits fill the diagonal
  ``j = i``; `rtc.control.ident.fit_predictor`).

Bumpless transfer: the Kalman state and the pol history are updated on every frame whatever law
drives the DM (and while the loop is open or held), so a law switched in starts from its
converged estimate; the integrator is incremental from the command in place; and a switch to an
absolute law (lqg, predictive) approaches its command over ``ramp`` frames
(``u = cmd + (u_law - cmd) / (frames_left + 1)``). The DM therefore moves at a switch by at most
the difference of two estimates of the same disturbance, never by a re-convergence transient.

Per frame, ctrl calls (all ``njit(nogil=True, cache=True)``):

* loop closed: ``code = law_control_step(law, trial, modeval, dmmodes, stroke, divergence, out)``
  (NaN/inf guard, the law, the divergence watchdog, modes -> DM, stroke clip; the applied command
  is in ``law.cmd`` and recorded in the ring);
* loop open or held: ``law_hold(law, modeval, dmmodes, stroke, out)`` (filters keep observing,
  the command is held and recorded);

and, between frames, `set_law`, `set_gains`, `load_lqg`, `load_predictor`, `zero` (and `take_up`
at start).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from rtc.control.integrator import NONFINITE, accept_and_write, all_finite, write_guarded

__all__ = ["LAWS", "INTEGRATOR", "LQG", "PREDICTIVE", "LawState", "make_law", "set_law", "set_gains",
           "load_lqg", "load_predictor", "take_up", "zero", "law_step", "law_observe", "law_commit", "law_control_step",
           "law_hold", "law_amend", "law_id"]

LAWS = ("integrator", "lqg", "predictive")
INTEGRATOR, LQG, PREDICTIVE = range(3)
# cfg words
C_LAW, C_DELAY, C_FRAME, C_RAMP, C_LEFT, C_ORDER, C_HIST = range(7)
# fpar words
F_GAIN, F_LEAK = range(2)


class LawState(NamedTuple):
    """Everything a law keeps between frames (arrays only: one numba argument)."""

    cfg: np.ndarray        # int64 (7,): law, delay D, frames committed, ramp, ramp frames left, order P, ring length H
    fpar: np.ndarray       # float64 (2,): gain, leak (integrator)
    mode_gain: np.ndarray  # float64 (n,)
    mode_leak: np.ndarray  # float64 (n,)
    cmd: np.ndarray        # float64 (n,): the last applied command, rad
    uhist: np.ndarray      # float64 (H, n): applied commands, u[m] at row m % H (H >= D)
    pol: np.ndarray        # float64 (n,): pseudo-open-loop measurement of the current frame
    polhist: np.ndarray    # float64 (P, n): pol[m] at row m % P
    A: np.ndarray          # float64 (n, 2, 2): AR(2) transition per mode
    K: np.ndarray          # float64 (n, 2): steady-state Kalman gain per mode
    G: np.ndarray          # float64 (n, 2): C A^D, the D-step prediction of x from the filtered state
    xhat: np.ndarray       # float64 (n, 2): filtered state x_hat[n|n]
    coef: np.ndarray       # float64 (n, P, n): predictor weights


def law_id(name: str) -> int:
    """The index of a law name in `LAWS` (ValueError naming the allowed ones)."""
    if name not in LAWS:
        raise ValueError(f"control law {name!r} is not one of {', '.join(LAWS)}")
    return LAWS.index(name)


def make_law(nmodes: int, delay: int, order: int = 8, gain: float = 0.2, leak: float = 0.99,
             law: str = "integrator", ramp: int = 50, max_delay: int = 16, cmd: np.ndarray | None = None,
             mode_gain: np.ndarray | None = None, mode_leak: np.ndarray | None = None) -> LawState:
    """A fresh law state: integrator at ``gain``/``leak``; LQG and predictor not loaded (zero gains).

    Parameters
    ----------
    nmodes : int
        Controlled modes n.
    delay : int
        Loop delay D, frames (>= 1): a command computed after frame k is first seen by frame k + D.
    order : int
        Predictor order P: pseudo-open-loop frames per mode it uses.
    ramp : int
        Frames over which a switch to an absolute law approaches its command (0: at once).
    max_delay : int
        Length H of the command ring (the largest D).
    cmd, mode_gain, mode_leak : ndarray (n,) float64, optional
        Arrays to hold the command and the per-mode multipliers (shared with the caller's
        bundle, as ctrl's); new ones if None.
    """
    for name, v, lo in (("nmodes", nmodes, 1), ("delay", delay, 1), ("order", order, 1), ("ramp", ramp, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"make_law: {name} = {v!r} must be an int >= {lo}")
    if delay > max_delay:
        raise ValueError(f"make_law: delay = {delay} frames exceeds max_delay = {max_delay}")
    n, P = int(nmodes), int(order)
    cfg = np.array([law_id(law), delay, 0, ramp, 0, P, max_delay], np.int64)
    def own(a, fill):
        if a is None:
            return np.full(n, fill)
        if a.shape != (n,) or a.dtype != np.float64:
            raise ValueError(f"make_law: a shared array has shape {a.shape} {a.dtype}; expected ({n},) float64")
        return a

    st = LawState(cfg, np.array([gain, leak], np.float64), own(mode_gain, 1.0), own(mode_leak, 1.0), own(cmd, 0.0),
                  np.zeros((max_delay, n)), np.zeros(n), np.zeros((P, n)), np.zeros((n, 2, 2)), np.zeros((n, 2)),
                  np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, P, n)))
    return st


def set_law(st: LawState, name: str) -> None:
    """Switch law between frames (bumpless: see the module doc)."""
    new = law_id(name)
    if new != st.cfg[C_LAW] and new != INTEGRATOR:
        st.cfg[C_LEFT] = st.cfg[C_RAMP]
    st.cfg[C_LAW] = new


def set_gains(st: LawState, gain: float, leak: float, mode_gain=1.0, mode_leak=1.0) -> None:
    """The integrator's gain, leak and per-mode multipliers."""
    st.fpar[F_GAIN], st.fpar[F_LEAK] = float(gain), float(leak)
    st.mode_gain[:] = mode_gain
    st.mode_leak[:] = mode_leak


def load_lqg(st: LawState, A: np.ndarray, K: np.ndarray, G: np.ndarray) -> None:
    """Install per-mode LQG matrices (`rtc.control.ident.lqg_gains`), keeping the filter state."""
    n = st.cmd.shape[0]
    for name, v, shape in (("A", A, (n, 2, 2)), ("K", K, (n, 2)), ("G", G, (n, 2))):
        v = np.asarray(v, np.float64)
        if v.shape != shape or not np.all(np.isfinite(v)):
            raise ValueError(f"load_lqg: {name} has shape {v.shape} (finite {np.all(np.isfinite(v))}); expected {shape}")
    st.A[...], st.K[...], st.G[...] = A, K, G


def load_predictor(st: LawState, coef: np.ndarray) -> None:
    """Install predictor weights (n, P, n) (`rtc.control.ident.fit_predictor`) between frames."""
    coef = np.asarray(coef, np.float64)
    if coef.shape != st.coef.shape or not np.all(np.isfinite(coef)):
        raise ValueError(f"load_predictor: coef has shape {coef.shape}; expected finite {st.coef.shape}")
    st.coef[...] = coef


def take_up(st: LawState, cmd: np.ndarray) -> None:
    """Start from a command already on the DM (ctrl's start: the last run's ``modecmd``)."""
    cmd = np.asarray(cmd, np.float64)
    if cmd.shape != st.cmd.shape or not np.all(np.isfinite(cmd)):
        raise ValueError(f"take_up: command of shape {cmd.shape} must be finite {st.cmd.shape}")
    st.cmd[:] = cmd
    st.uhist[:] = cmd


def zero(st: LawState) -> None:
    """Zero the command (ctrl's one-shot ``zero``); the ring keeps what the DM really had."""
    st.cmd[:] = 0.0


@njit(nogil=True, cache=True)
def law_observe(st, modeval):
    """Update the pseudo-open-loop measurement, its history and the Kalman state (every frame)."""
    cfg = st.cfg
    n = modeval.shape[0]
    m = cfg[C_FRAME]
    H = cfg[C_HIST]
    D = cfg[C_DELAY]
    row = (m - D) % H  # before D frames were committed: the rows `take_up` filled
    for i in range(n):
        st.pol[i] = modeval[i] - st.uhist[row, i]
    prow = m % cfg[C_ORDER]
    A, K, x = st.A, st.K, st.xhat
    for i in range(n):
        p = st.pol[i]
        st.polhist[prow, i] = p
        s0 = A[i, 0, 0] * x[i, 0] + A[i, 0, 1] * x[i, 1]
        s1 = A[i, 1, 0] * x[i, 0] + A[i, 1, 1] * x[i, 1]
        e = p - s0
        x[i, 0] = s0 + K[i, 0] * e
        x[i, 1] = s1 + K[i, 1] * e


@njit(nogil=True, cache=True)
def law_step(st, modeval, cmd_out):
    """One frame of the active law: observe ``modeval``, write the proposed command into ``cmd_out``."""
    law_observe(st, modeval)
    cfg = st.cfg
    n = modeval.shape[0]
    law = cfg[C_LAW]
    if law == INTEGRATOR:
        g, lk = st.fpar[F_GAIN], st.fpar[F_LEAK]
        for i in range(n):
            cmd_out[i] = lk * st.mode_leak[i] * st.cmd[i] - g * st.mode_gain[i] * modeval[i]
        return
    if law == LQG:
        for i in range(n):
            cmd_out[i] = -(st.G[i, 0] * st.xhat[i, 0] + st.G[i, 1] * st.xhat[i, 1])
    else:
        P = cfg[C_ORDER]
        m = cfg[C_FRAME]
        for i in range(n):
            acc = 0.0
            for k in range(P):
                row = (m - k) % P
                for j in range(n):
                    acc += st.coef[i, k, j] * st.polhist[row, j]
            cmd_out[i] = -acc
    left = cfg[C_LEFT]
    if left > 0:  # bumpless: approach the absolute law's command
        w = 1.0 / (left + 1)
        for i in range(n):
            cmd_out[i] = st.cmd[i] + w * (cmd_out[i] - st.cmd[i])
        cfg[C_LEFT] = left - 1


@njit(nogil=True, cache=True)
def law_commit(st):
    """Record ``st.cmd`` (the command applied this frame) in the ring and count the frame."""
    cfg = st.cfg
    row = cfg[C_FRAME] % cfg[C_HIST]
    for i in range(st.cmd.shape[0]):
        st.uhist[row, i] = st.cmd[i]
    cfg[C_FRAME] += 1


@njit(nogil=True, cache=True)
def law_amend(st):
    """The command of the frame just committed was changed after the fact (a watchdog zeroed it): re-record it."""
    cfg = st.cfg
    row = (cfg[C_FRAME] - 1) % cfg[C_HIST]
    for i in range(st.cmd.shape[0]):
        st.uhist[row, i] = st.cmd[i]


@njit(nogil=True, cache=True)
def law_control_step(st, trial, modeval, dmmodes, stroke, divergence, out):
    """One guarded closed-loop frame of the active law: returns a `rtc.control.integrator.STATUS` code.

    A non-finite ``modeval`` is not observed (NONFINITE); the law's proposal ``trial`` replaces
    ``st.cmd`` only if its RMS is within ``divergence`` (else DIVERGED); ``out`` is the DM map of
    ``st.cmd``, finite and within +-``stroke``; the applied ``st.cmd`` goes in the ring.
    """
    if not all_finite(modeval):
        code = write_guarded(st.cmd, dmmodes, stroke, out, NONFINITE)
    else:
        law_step(st, modeval, trial)
        code = accept_and_write(st.cmd, trial, divergence, dmmodes, stroke, out)
    law_commit(st)
    return code


@njit(nogil=True, cache=True)
def law_hold(st, modeval, dmmodes, stroke, out):
    """Loop open or held: the filters observe (if finite), the command is held, written and recorded."""
    if all_finite(modeval):
        law_observe(st, modeval)
    code = write_guarded(st.cmd, dmmodes, stroke, out, 0)
    law_commit(st)
    return code
