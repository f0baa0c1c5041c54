"""The stability experiment: closed-loop selfRM after a lantern drift, against the model."""

import numpy as np
import pytest
from looptools import running_loop

from rtc.exp import stability


def test_the_selfrm_fit_recovers_a_known_matrix_from_loop_like_telemetry():
    rng = np.random.default_rng(1)
    n, nf, lag = 4, 3000, 3
    M = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    p = np.repeat(rng.choice([-0.1, 0.1], size=(nf // 50, n)), 50, axis=0)[:nf]
    c = np.zeros((nf, n))
    m = np.zeros((nf, n))
    for k in range(nf):  # a leaky integrator closed through M with a delay of `lag` frames
        applied = c[k - lag] if k >= lag else 0.0
        m[k] = M @ (p[k] + applied) + 0.002 * rng.standard_normal(n) + 0.01
        c[k] = 0.6 * (c[k - 1] if k else 0.0) - 0.2 * m[k]
    fit = stability.fit_selfrm(m, c, p, np.ones(nf, bool), lags=(lag,))
    assert np.abs(fit["M"] - M).max() < 0.02
    assert fit["offset"] == pytest.approx(np.full(n, 0.01), abs=0.003)


def test_the_models_selfrm_is_the_identity_without_drift(tmp_path):
    from looptools import make_conf

    from rtc import optics
    conf = make_conf(tmp_path)
    model = optics.load_model(conf)
    modes = optics.modes.zernike(model, 5)
    m = stability.model_selfrm(model, modes, model.transfer)
    assert np.allclose(m, np.eye(5), atol=1e-9)


@pytest.mark.multiproc
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_selfrm_error_after_a_week_of_drift_agrees_with_the_model(tmp_path):
    with running_loop(tmp_path, overrides={"control.nmodes": 20, "control.svd_modes": 11}) as conf:
        res = stability.run_stability(conf, days=(7.0,), cycles=2, calib="synthetic")
    row = res["rows"][0]
    assert row["err_model"] > 0.2  # the drift is large enough to matter
    assert row["err_measured"] == pytest.approx(row["err_model"], rel=0.2)
    assert row["diff_measured_model"] < 0.25 * row["err_model"]
