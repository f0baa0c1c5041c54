"""A nonlinear reconstructor: damped Gauss-Newton on the lantern's forward model, in numba.

The linear reconstructor returns cmat @ s. This one finds the modal residual a that makes the
model's normalised fluxes equal the measured ones, y = s + f(0) (s: wfssig, f(0): the model's
flat reference), by minimising |f(a) - y|^2 over the n control modes:

    f(a) = p / sum p,  p_k = |sum_q M_kq exp(i sum_i a_i z_iq)|^2

with a reduced model: the pupil binned ``BIN`` x ``BIN`` (the block's matrix entries summed, its
mode phases averaged with the pupil's weights), which keeps low-order modes accurate while the
per-iteration cost drops by BIN^2. Each iteration evaluates f and its exact Jacobian together
(one pass over the matrix), then takes the Levenberg-Marquardt step
(J^T J + mu diag(J^T J)) da = J^T (y - f), clipped to ``max_step`` rad. It starts from the last
frame's estimate (the residual changes by at most the loop gain per frame), so a few iterations
per frame track the residual far past the linear range: the frames of a settling loop continue
the solve. Far from the solution the cost has local minima (beyond ~1.2-1.6 rad from 0 for tilt),
so each frame also looks up the nearest of a library of precomputed model fluxes (every mode alone
on a 0.1 rad grid, and seeded points filling the n-ball, out to 3 rad RMS) and starts from it when
it fits the measurement better than the warm start. An estimate gone non-finite restarts from 0.

`GNState` holds the arrays (one allocation); `gn_reconstruct` is the per-frame call.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

__all__ = ["BIN", "GNModel", "GNState", "build_gn", "gn_reconstruct", "forward", "reconstruct", "matvec", "LINEAR", "NONLINEAR",
           "stand_in_gn",
           "library_points"]

BIN = 8  # pupil pixels binned per axis in the reconstructor's model (128 -> 16 across: 212 blocks; 5 % model error
         # at 2 rad, the closed-loop range unchanged against 4 (804 blocks, 2 %), 2.3x faster)
LIBRARY_SKIP = 1e-4  # |y - f|^2 of the warm start below which the library is not searched (~20x the
                     # photon noise of the default flux: the warm start is then in the right basin)
CONVERGED_RAD = 1e-4  # iterations stop once a step is below this


class GNModel(NamedTuple):
    """The reduced forward model (float64): matrix (ports, blocks) as real/imag, mode phases (n, blocks)."""

    mr: np.ndarray
    mi: np.ndarray
    z: np.ndarray
    f0: np.ndarray       # model fluxes at a = 0, normalised (the reference wfsproc subtracts)


class GNState(NamedTuple):
    """Per-frame work arrays and settings, allocated once."""

    a: np.ndarray        # (n,) current estimate, rad (warm start)
    y: np.ndarray        # (ports,) measured normalised fluxes
    c: np.ndarray        # (ports, 2) amplitudes
    er: np.ndarray       # (ports, blocks) Re M exp(i phi)
    ei: np.ndarray       # (ports, blocks) Im M exp(i phi)
    zt: np.ndarray       # (blocks, n) the mode phases, transposed (contiguous for BLAS)
    dcr: np.ndarray      # (ports, n)
    dci: np.ndarray      # (ports, n)
    ph: np.ndarray       # (blocks,) phase
    jac: np.ndarray      # (ports, n)
    res: np.ndarray      # (ports,)
    h: np.ndarray        # (n, n) normal matrix
    g: np.ndarray        # (n,) gradient
    step: np.ndarray     # (n,)
    cs: np.ndarray       # (blocks, 2) cos/sin of the block phases
    par: np.ndarray      # (5,) iterations, damping mu, max step (rad), library-skip fit, converged step (rad)
    lib_a: np.ndarray    # (nlib, n) library of modal amplitudes (initial guesses)
    lib_f: np.ndarray    # (nlib, ports) their model fluxes, normalised


def build_gn(model: Any, mode_surfaces: np.ndarray, iterations: int = 2, damping: float = 1e-3,
             max_step: float = 0.5, bin_: int = BIN, library_radius: float = 3.0,
             library_count: int = 5000) -> tuple[GNModel, GNState]:
    """The reduced model of ``model`` for the control modes ``mode_surfaces`` (n, 50, 50) um, 1 rad each,
    and its work arrays, with a library of initial guesses (`library_points`) over ``library_radius``."""
    n = model.pupil_samples
    if n % bin_:
        raise ValueError(f"optics.pupil_samples = {n} is not a multiple of the reconstructor's bin {bin_}")
    rows, cols = np.divmod(model.pupil_index, n)
    block = (rows // bin_) * (n // bin_) + cols // bin_
    uniq, inv = np.unique(block, return_inverse=True)
    nb_ = uniq.size
    m = np.zeros((model.nports, nb_), dtype=np.complex128)
    for k in range(model.nports):
        m[k] = np.bincount(inv, weights=model.matrix[k].real, minlength=nb_) + \
            1j * np.bincount(inv, weights=model.matrix[k].imag, minlength=nb_)
    w = model.pupil_weight
    wsum = np.bincount(inv, weights=w, minlength=nb_)
    modes = np.asarray(mode_surfaces, dtype=np.float64)
    z = np.stack([np.bincount(inv, weights=w * model.pupil_phase(s), minlength=nb_) / wsum for s in modes])
    p0 = np.abs(m.sum(axis=1)) ** 2
    gm = GNModel(np.ascontiguousarray(m.real), np.ascontiguousarray(m.imag), np.ascontiguousarray(z), p0 / p0.sum())
    nm, ports = modes.shape[0], model.nports
    lib_a = library_points(nm, library_radius, library_count)
    st = GNState(np.zeros(nm), np.zeros(ports), np.zeros((ports, 2)), np.zeros((ports, nb_)), np.zeros((ports, nb_)),
                 np.ascontiguousarray(z.T), np.zeros((ports, nm)), np.zeros((ports, nm)), np.zeros(nb_),
                 np.zeros((ports, nm)), np.zeros(ports), np.zeros((nm, nm)), np.zeros(nm), np.zeros(nm),
                 np.zeros((nb_, 2)), np.array([iterations, damping, max_step, LIBRARY_SKIP, CONVERGED_RAD], dtype=np.float64),
                 lib_a, _library_fluxes(gm, lib_a))
    return gm, st


def library_points(n: int, radius: float, count: int, seed: int = 0) -> np.ndarray:
    """Initial guesses: every mode alone on a 0.1 rad grid out to ``radius``, plus ``count`` seeded
    points in random directions at radii uniform in [0, radius] (rad RMS; denser near 0 than a
    uniform ball, where the loop spends its time)."""
    axis = np.arange(-radius, radius + 1e-9, 0.1)
    pts = [np.zeros((1, n))]
    for i in range(n):
        p = np.zeros((axis.size, n))
        p[:, i] = axis
        pts.append(p)
    rng = np.random.default_rng([seed, 0x6E])
    d = rng.standard_normal((count, n))
    d *= (radius * rng.uniform(size=(count, 1))) / np.linalg.norm(d, axis=1, keepdims=True)  # denser near 0
    pts.append(d)
    return np.concatenate(pts)


def _library_fluxes(gm: GNModel, lib_a: np.ndarray) -> np.ndarray:
    m = gm.mr + 1j * gm.mi
    out = np.empty((lib_a.shape[0], m.shape[0]))
    for i in range(0, lib_a.shape[0], 512):
        c = np.exp(1j * (lib_a[i:i + 512] @ gm.z)) @ m.T
        p = np.abs(c) ** 2
        out[i:i + 512] = p / p.sum(axis=1, keepdims=True)
    return out


@nb.njit(nogil=True, cache=True, fastmath=True)
def _eval(gm, st, want_jac):
    """f(a) into st.res as y - f; the Jacobian into st.jac when want_jac; returns |y - f|^2.

    With E_kq = M_kq exp(i phi_q): c_k = sum_q E_kq and dc_ki = i sum_q z_iq E_kq, the latter two
    BLAS products (E z^T) of the real and imaginary parts.
    """
    mr, mi, z = gm.mr, gm.mi, gm.z
    a, c, cs, er, ei = st.a, st.c, st.cs, st.er, st.ei
    nm, nq = z.shape
    ports = mr.shape[0]
    np.dot(a, z, st.ph)
    for q in range(nq):
        cs[q, 0] = np.cos(st.ph[q])
        cs[q, 1] = np.sin(st.ph[q])
    for k in range(ports):
        cr = 0.0
        ci = 0.0
        for q in range(nq):
            xr = mr[k, q] * cs[q, 0] - mi[k, q] * cs[q, 1]
            xi = mr[k, q] * cs[q, 1] + mi[k, q] * cs[q, 0]
            er[k, q] = xr
            ei[k, q] = xi
            cr += xr
            ci += xi
        c[k, 0] = cr
        c[k, 1] = ci
    total = 0.0
    for k in range(ports):
        total += c[k, 0] ** 2 + c[k, 1] ** 2
    err = 0.0
    for k in range(ports):
        fk = (c[k, 0] ** 2 + c[k, 1] ** 2) / total
        st.res[k] = st.y[k] - fk
        err += st.res[k] ** 2
    if want_jac:
        np.dot(er, st.zt, st.dcr)  # sum_q z_iq Re E_kq -> Im dc
        np.dot(ei, st.zt, st.dci)  # sum_q z_iq Im E_kq -> -Re dc
        for i in range(nm):
            dsum = 0.0
            for k in range(ports):
                dsum += 2.0 * (-c[k, 0] * st.dci[k, i] + c[k, 1] * st.dcr[k, i])
            for k in range(ports):
                dp = 2.0 * (-c[k, 0] * st.dci[k, i] + c[k, 1] * st.dcr[k, i])
                fk = (c[k, 0] ** 2 + c[k, 1] ** 2) / total
                st.jac[k, i] = (dp - fk * dsum) / total
    return err


@nb.njit(nogil=True, cache=True)
def _solve_spd(h, g, out):
    """Solve h out = g for a small symmetric positive-definite h (Cholesky, in place on h)."""
    n = g.size
    for j in range(n):
        s = h[j, j]
        for k in range(j):
            s -= h[j, k] ** 2
        if s <= 0.0:
            return False
        h[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            t = h[i, j]
            for k in range(j):
                t -= h[i, k] * h[j, k]
            h[i, j] = t / h[j, j]
    for i in range(n):
        t = g[i]
        for k in range(i):
            t -= h[i, k] * out[k]
        out[i] = t / h[i, i]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, n):
            t -= h[k, i] * out[k]
        out[i] = t / h[i, i]
    return True


@nb.njit(nogil=True, cache=True)
def gn_reconstruct(gm, st, sig, out):
    """One frame: wfssig ``sig`` (ports,) -> modal residual estimate ``out`` (n,), rad; returns |y - f|^2.

    Iterates from the previous frame's estimate ``st.a`` (kept for the next frame).
    """
    ports = sig.size
    for k in range(ports):
        st.y[k] = np.float64(sig[k]) + gm.f0[k]
    nm = st.a.size
    for i in range(nm):
        if not np.isfinite(st.a[i]):
            for j in range(nm):
                st.a[j] = 0.0
            break
    # the library's nearest guess replaces the warm start when it fits the measurement better
    err_warm = _eval(gm, st, False)
    best = 0
    bestd = np.inf
    if err_warm > st.par[3]:
        for j in range(st.lib_f.shape[0]):
            d = 0.0
            for k in range(ports):
                d += (st.lib_f[j, k] - st.y[k]) ** 2
            if d < bestd:
                bestd = d
                best = j
    if bestd < err_warm:
        for i in range(nm):
            st.a[i] = st.lib_a[best, i]
    iters = int(st.par[0])
    mu = st.par[1]
    max_step = st.par[2]
    err = 0.0
    for _ in range(iters):
        err = _eval(gm, st, True)
        for i in range(nm):
            g = 0.0
            for k in range(ports):
                g += st.jac[k, i] * st.res[k]
            st.g[i] = g
            for j in range(nm):
                h = 0.0
                for k in range(ports):
                    h += st.jac[k, i] * st.jac[k, j]
                st.h[i, j] = h
        for i in range(nm):
            st.h[i, i] *= 1.0 + mu
            st.h[i, i] += 1e-12
        if not _solve_spd(st.h, st.g, st.step):
            break
        big = 0.0
        for i in range(nm):
            big = max(big, abs(st.step[i]))
        f = 1.0 if big <= max_step else max_step / big
        for i in range(nm):
            st.a[i] += f * st.step[i]
        if big < st.par[4]:
            break
    for i in range(nm):
        out[i] = st.a[i]
    return err


def forward(gm: GNModel, a: np.ndarray) -> np.ndarray:
    """The reduced model's normalised fluxes at modal amplitudes ``a`` (numpy; tests)."""
    ph = np.asarray(a, dtype=np.float64) @ gm.z
    c = (gm.mr + 1j * gm.mi) @ np.exp(1j * ph)
    p = np.abs(c) ** 2
    return p / p.sum()


LINEAR, NONLINEAR = 0, 1  # reconstructor kinds (mvm's parameter `reconstructor`)


@nb.njit(nogil=True, cache=True)
def matvec(cmat, sig, out):
    """``out = cmat @ sig`` (float64 accumulation, cast to out's dtype): the linear reconstructor."""
    n, m = cmat.shape
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += np.float64(cmat[i, j]) * sig[j]
        out[i] = acc


def stand_in_gn(nmodes: int, ports: int) -> tuple[GNModel, GNState]:
    """A (GNModel, GNState) of the right types and mode count, for a process without the model
    (mvm's warm-up, or a model cache it cannot read): only the linear path may run on it."""
    gm = GNModel(np.zeros((ports, 1)), np.zeros((ports, 1)), np.zeros((nmodes, 1)), np.zeros(ports))
    z = np.zeros
    st = GNState(z(nmodes), z(ports), z((ports, 2)), z((ports, 1)), z((ports, 1)), z((1, nmodes)), z((ports, nmodes)),
                 z((ports, nmodes)), z(1), z((ports, nmodes)), z(ports), z((nmodes, nmodes)), z(nmodes), z(nmodes),
                 z((1, 2)), np.array([0.0, 1e-3, 0.5, LIBRARY_SKIP, CONVERGED_RAD]), z((1, nmodes)), z((1, ports)))
    return gm, st


@nb.njit(nogil=True, cache=True)
def reconstruct(kind, cmat, gm, st, sig, out):
    """mvm's per-frame reconstruction, live-switchable: ``kind`` LINEAR (out = cmat @ sig) or NONLINEAR.

    The linear path keeps the nonlinear solver's warm start on its own estimate, so a switch to
    NONLINEAR starts where the linear reconstructor is (no jump); the nonlinear path leaves the
    linear one nothing to carry. Returns the nonlinear fit's |y - f|^2 (0.0 on the linear path).
    """
    if kind == LINEAR:
        matvec(cmat, sig, out)
        for i in range(out.size):
            st.a[i] = out[i]
        return 0.0
    return gn_reconstruct(gm, st, sig, out)
