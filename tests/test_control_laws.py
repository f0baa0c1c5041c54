"""The control laws (rtc.control.laws): reference implementations, Riccati gains, closed-loop models.

Everything in process: telemetry comes from `rtc.control.loopsim` (delay D, white noise), the
laws are the compiled per-frame functions ctrl runs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from rtc.control import ident, lawmodel, laws, loopsim
from rtc.control.integrator import DIVERGED, NONFINITE, OK

D = 3
TC, AMP, NOISE = 1000.0, 0.05, 0.01  # the paper's AR(1) (appendix A), and a WFS noise of 0.01 rad


@pytest.fixture(scope="module")
def telemetry():
    """An integrator run on the paper's AR(1): the recorded modeval and modecmd, and the truth."""
    true = ident.ARModel.ar1(TC, AMP, NOISE, n=3)
    x, v = loopsim.ar_series(true, 60_000, seed=1)
    st = laws.make_law(3, D, order=6, gain=0.15, leak=0.99)
    run = loopsim.simulate(st, x, v)
    return true, x, v, run


def _replayed(st, run):
    return loopsim.replay(st, run.modeval.astype(np.float32), run.modecmd)


def _pol(run):
    y = run.modeval.astype(np.float32).astype(np.float64)
    u = np.vstack([np.zeros((D, y.shape[1])), run.modecmd[:-D]])  # the commands before the start were 0
    return y - u


def test_pseudo_open_loop_recovers_disturbance_plus_noise(telemetry):
    _, x, v, run = telemetry
    pol = ident.pseudo_open_loop(run.modeval, run.modecmd, D)
    np.testing.assert_allclose(pol, (x + v)[D:], atol=1e-6)  # float32 modeval


def test_integrator_matches_reference(telemetry):
    _, _, _, run = telemetry
    st = laws.make_law(3, D, gain=0.3, leak=0.98)
    got = _replayed(st, run)
    y = run.modeval.astype(np.float32).astype(np.float64)
    prev = np.vstack([np.zeros((1, 3)), run.modecmd[:-1]])
    np.testing.assert_allclose(got, 0.98 * prev - 0.3 * y, rtol=1e-12, atol=1e-15)


def _riccati_by_iteration(A, Q, r, iters=200_000):
    """The one-step prediction covariance by iterating the Riccati recursion (no scipy solver)."""
    C = np.array([[1.0, 0.0]])
    P = Q.copy() + np.eye(2) * 1e-6
    for _ in range(iters):
        S = (C @ P @ C.T)[0, 0] + r
        Pn = A @ P @ A.T + Q - A @ P @ C.T @ C @ P @ A.T / S
        if np.max(np.abs(Pn - P)) < 1e-22:
            return Pn
        P = Pn
    return P


def test_kalman_gains_solve_the_riccati_equation():
    model = ident.ARModel(np.array([0.999, 1.6]), np.array([0.0, -0.81]), np.array([5e-6, 1e-4]),
                          np.array([1e-4, 4e-4]))
    A, K, G, P = ident.lqg_gains(model, D)
    Am, Q = ident.ar_matrices(model)
    C = np.array([[1.0, 0.0]])
    for i in range(2):
        Pi = _riccati_by_iteration(Am[i], Q[i], model.r[i])
        np.testing.assert_allclose(P[i], Pi, rtol=1e-6, atol=1e-14)
        resid = Am[i] @ P[i] @ Am[i].T + Q[i] - Am[i] @ P[i] @ C.T @ C @ P[i] @ Am[i].T / (P[i][0, 0] + model.r[i]) - P[i]
        assert np.max(np.abs(resid)) < 1e-10 * np.max(np.abs(P[i]))
        np.testing.assert_allclose(K[i], Pi[:, 0] / (Pi[0, 0] + model.r[i]), rtol=1e-6)
        np.testing.assert_allclose(G[i], np.linalg.matrix_power(Am[i], D)[0], rtol=1e-12)


def test_lqg_matches_reference_kalman_filter(telemetry):
    _, _, _, run = telemetry
    model = ident.ARModel.ar1(TC, AMP, NOISE, n=3)
    A, K, G, _ = ident.lqg_gains(model, D)
    st = laws.make_law(3, D, law="lqg", ramp=0)
    laws.load_lqg(st, A, K, G)
    got = _replayed(st, run)
    pol = _pol(run)
    # reference: the textbook filter, matrix form, one mode at a time
    ref = np.empty_like(got)
    for i in range(3):
        s = np.zeros(2)
        for k in range(len(pol)):
            s = A[i] @ s
            s = s + K[i] * (pol[k, i] - s[0])
            ref[k, i] = -(np.linalg.matrix_power(A[i], D) @ s)[0]
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("across", [False, True])
def test_predictor_matches_reference(telemetry, across):
    _, _, _, run = telemetry
    P = 6
    pol = _pol(run)
    coef = ident.fit_predictor(pol[D:], D, P, across=across)
    st = laws.make_law(3, D, order=P, law="predictive", ramp=0)
    laws.load_predictor(st, coef)
    got = _replayed(st, run)
    padded = np.vstack([np.zeros((P - 1, 3)), pol])
    ref = np.empty_like(got)
    for k in range(len(pol)):
        window = padded[k: k + P][::-1]  # pol[k], pol[k-1], ..., pol[k-P+1]
        ref[k] = -np.einsum("ikj,kj->i", coef, window)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    if not across:
        assert np.all(coef[0, :, 1:] == 0)


def test_fit_predictor_matches_lstsq(telemetry):
    _, _, _, run = telemetry
    pol = _pol(run)[D:]
    P = 4
    coef = ident.fit_predictor(pol, D, P, reg=0.0)
    rows = len(pol) - D - P + 1
    R = np.stack([pol[P - 1 - k: P - 1 - k + rows, 1] for k in range(P)], axis=1)
    w, *_ = np.linalg.lstsq(R, pol[P - 1 + D: P - 1 + D + rows, 1], rcond=None)
    np.testing.assert_allclose(coef[1, :, 1], w, rtol=1e-6)


def test_fit_ar_recovers_the_paper_disturbance(telemetry):
    true, _, _, run = telemetry
    m = ident.fit_ar(ident.pseudo_open_loop(run.modeval, run.modecmd, D), order=1)
    tc = -1 / np.log(m.a1)
    assert np.all(np.abs(tc / TC - 1) < 0.5), tc          # 60 s of a 1 s process: t_c to tens of percent
    assert np.all(np.abs(np.sqrt(m.r) / NOISE - 1) < 0.03), np.sqrt(m.r)
    assert np.all(np.abs(np.sqrt(m.variance) / AMP - 1) < 0.3), np.sqrt(m.variance)


@pytest.mark.parametrize("order", [1, 2])
def test_a_random_walk_fits_a_stationary_model_whose_variances_are_finite(order):
    """A slow mode over a short record looks like a random walk: the fit stays strictly inside the
    unit circle, so the integrator's modelled residual and the bound are numbers, not a singular solve."""
    x = np.cumsum(np.random.default_rng(3).normal(size=(1500, 1)), axis=0)  # a unit root exactly
    m = ident.fit_ar(x, order=order)
    assert np.all(np.abs(np.roots([1.0, -m.a1[0], -m.a2[0]])) < 1.0)
    st = laws.make_law(1, D, gain=0.2, leak=0.99)
    assert np.isfinite(lawmodel.residual_variance(lawmodel.law_tfs(st, 0), m, 0))
    assert np.all(np.isfinite(ident.min_variance(m, D)))


def _closed(st, true, frames, seed, skip=2000):
    x, v = loopsim.ar_series(true, frames, seed)
    run = loopsim.simulate(st, x, v)
    return run, run.residual[skip:].var(axis=0)


def _model(st, true):
    return np.array([lawmodel.residual_variance(lawmodel.law_tfs(st, i), true, i) for i in range(len(true.a1))])


@pytest.mark.parametrize("kind", ["ar1", "ar2"])
def test_closed_loop_residuals_match_models_and_bound(kind):
    """Each law's simulated residual within 10% of its model; LQG within 10% of the min-variance bound."""
    n = 2
    if kind == "ar1":
        true = ident.ARModel.ar1(TC, AMP, NOISE, n)
    else:  # a 25 Hz vibration (AR(2), poles at 0.995) plus noise: where prediction pays
        rho, f0 = 0.995, 25.0 / 1000
        true = ident.ARModel(np.full(n, 2 * rho * np.cos(2 * np.pi * f0)), np.full(n, -rho ** 2),
                             np.full(n, 2e-5), np.full(n, NOISE ** 2))
    order = 1 if kind == "ar1" else 2
    g, _ = lawmodel.best_integrator_gain(true, D, leak=0.99)
    st = laws.make_law(n, D, order=12, gain=g, leak=0.99, ramp=0)
    run, v_int = _closed(st, true, 200_000, seed=2)
    np.testing.assert_allclose(v_int, _model(st, true), rtol=0.10)

    # identify from the integrator's pseudo-open loop, as on the bench
    pol = ident.pseudo_open_loop(run.modeval, run.modecmd, D)
    fitted = ident.fit_ar(pol, order=order)
    laws.load_lqg(st, *ident.lqg_gains(fitted, D)[:3])
    laws.load_predictor(st, ident.fit_predictor(pol, D, 12))
    bound = ident.min_variance(true, D)
    for law in ("lqg", "predictive"):
        laws.set_law(st, law)
        _, var = _closed(st, true, 200_000, seed=3)
        np.testing.assert_allclose(var, _model(st, true), rtol=0.10, err_msg=law)
        assert np.all(var >= 0.9 * bound), (law, var, bound)
        if law == "lqg":
            np.testing.assert_allclose(var, bound, rtol=0.10)
    if kind == "ar2":  # the vibration: the model-based laws beat the best integrator clearly
        assert np.all(var < 0.7 * v_int), (var, v_int)


def test_switching_laws_is_bumpless():
    n = 2
    true = ident.ARModel.ar1(TC, AMP, NOISE, n)
    st = laws.make_law(n, D, order=8, gain=0.15, leak=0.99, ramp=20)
    x, v = loopsim.ar_series(true, 40_000, seed=4)
    warm = loopsim.simulate(st, x[:20_000], v[:20_000])
    pol = ident.pseudo_open_loop(warm.modeval, warm.modecmd, D)
    laws.load_lqg(st, *ident.lqg_gains(ident.fit_ar(pol), D)[:3])
    laws.load_predictor(st, ident.fit_predictor(pol, D, 8))
    at = {5000: "lqg", 10000: "predictive", 15000: "integrator"}
    run = loopsim.simulate(st, x[20_000:], v[20_000:], switch=at)
    steps = np.abs(np.diff(run.modecmd, axis=0))
    typical = np.percentile(steps[1000:], 99.9)
    rms = run.residual[1000:].std()
    for k in at:
        assert steps[k - 1: k + 25].max() < max(3 * typical, rms), (k, steps[k - 1: k + 25].max(), typical)
        after = run.residual[k: k + 500].std()
        assert after < 1.5 * rms, (k, after, rms)  # no re-convergence transient


def test_guards_refuse_nonfinite_and_divergence():
    st = laws.make_law(2, D, gain=0.5, leak=1.0)
    dmm = np.ones((2, 3, 3), np.float32)
    out = np.zeros((3, 3), np.float32)
    trial = np.zeros(2)
    st.cmd[:] = 0.1
    code = laws.law_control_step(st, trial, np.array([np.nan, 0.0], np.float32), dmm, 1.0, 3.0, out)
    assert code == NONFINITE and np.all(st.cmd == 0.1)
    np.testing.assert_allclose(out, 0.2, rtol=1e-6)
    code = laws.law_control_step(st, trial, np.array([100.0, 100.0], np.float32), dmm, 1.0, 3.0, out)
    assert code == DIVERGED and np.all(st.cmd == 0.1)
    code = laws.law_control_step(st, trial, np.array([0.02, -0.02], np.float32), dmm, 1.0, 3.0, out)
    assert code == OK
    np.testing.assert_allclose(st.cmd, [0.09, 0.11])
    assert st.cfg[laws.C_FRAME] == 3  # every frame recorded in the command ring, refused or not
    laws.law_hold(st, np.array([0.0, 0.0], np.float32), dmm, 0.1, out)
    assert np.all(out == 0.1) and st.cfg[laws.C_FRAME] == 4


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="control law 'pid'"):
        laws.make_law(2, D, law="pid")
    st = laws.make_law(2, D)
    with pytest.raises(ValueError, match="load_predictor: coef has shape"):
        laws.load_predictor(st, np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="delay"):
        ident.pseudo_open_loop(np.zeros((10, 2)), np.zeros((10, 2)), 0)
    with pytest.raises(ValueError, match="fit_ar: order"):
        ident.fit_ar(np.zeros((1000, 1)), order=3)


def test_kalman_and_riccati_do_not_depend_on_scipy_alone():
    """solve_discrete_are is the tool; its answer must also satisfy the filter's fixed point."""
    model = ident.ARModel.ar1(TC, AMP, NOISE)
    A, K, _, P = ident.lqg_gains(model, D)
    Pf = P[0] - np.outer(K[0], P[0][0])
    Pn = A[0] @ Pf @ A[0].T + ident.ar_matrices(model)[1][0]
    np.testing.assert_allclose(Pn, P[0], rtol=1e-6, atol=1e-16)
    assert linalg.norm(P[0] - P[0].T) < 1e-15


def test_conf_laws_are_the_conf_models_lqg_and_a_near_optimal_predictor(tmp_path):
    """What ctrl writes at start on law lqg/predictive with empty law streams (`lawstreams.conf_laws`)."""
    from looptools import make_conf

    from rtc.control import lawstreams

    conf = make_conf(tmp_path, overrides={"control.law": "lqg", "control.law_noise_rad": NOISE,
                                          "disturb.tc_frames": TC, "disturb.amplitude_rad": AMP})
    (A, K, G), coef = lawstreams.conf_laws(conf, 2, D, 8)
    model = ident.ARModel.ar1(TC, AMP, NOISE, 2)
    A0, K0, G0, _ = ident.lqg_gains(model, D)
    assert np.allclose(A, A0) and np.allclose(K, K0) and np.allclose(G, G0)
    for law, how in (("lqg", (A, K, G)), ("predictive", coef)):  # each near the bound on a fresh series
        st = laws.make_law(2, D, order=8, law=law, ramp=0)
        laws.load_lqg(st, A, K, G) if law == "lqg" else laws.load_predictor(st, how)
        x, v = loopsim.ar_series(model, 30_000, seed=5)
        run = loopsim.simulate(st, x, v)
        var = np.mean(run.residual[1000:] ** 2, axis=0)
        assert np.all(var < 1.15 * ident.min_variance(model, D)), (law, var, ident.min_variance(model, D))
