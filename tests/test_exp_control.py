"""rtc exp control in process (--sim): each law's residual against its model and the bound; JSON and figure."""

import json

import numpy as np
from looptools import make_conf

from rtc.exp import control
from rtc.exp.common import publish


def test_sim_laws_match_their_models_and_the_bound(tmp_path):
    conf = make_conf(tmp_path)
    res = control.run_sim(conf, seconds=40.0, modes=3, gains=(0.1, 0.2, 0.3), noise_rad=0.01)
    res["analysis"] = an = control.analyse(res)
    laws = an["laws"]
    assert set(laws) == {"integrator 0.1", "integrator 0.2", "integrator 0.3", "lqg", "predictive"}
    for name, law in laws.items():
        assert abs(law["ratio_to_model"] - 1) < 0.10, (name, law["ratio_to_model"])
    assert abs(laws["lqg"]["ratio_to_bound"] - 1) < 0.10
    assert laws["lqg"]["total_rad"] <= min(laws[k]["total_rad"] for k in laws if k.startswith("integrator")) * 1.02
    nearest = min((0.1, 0.2, 0.3), key=lambda g: abs(g - an["best_gain_model"]))
    assert an["best_integrator"] == f"integrator {nearest:g}"  # the scan's best is the model's best
    res.pop("series")
    res.pop("_cache")
    path = publish(conf, control.NAME, res, control.plot)
    data = json.loads(path.read_text())
    assert data["analysis"]["laws"]["lqg"]["how"] == "simulated" and data["delay_frames"] == 3
    assert (path.parent / "control.png").stat().st_size > 10_000
    assert np.isfinite(data["analysis"]["bound_total_rad"])


def test_registered_in_the_cli():
    from rtc.cli.exp import EXPERIMENTS

    assert EXPERIMENTS["control"][0] == "rtc.exp.control:main"


def test_sim_aores_disturbance_reaches_the_loop_and_is_identified(tmp_path):
    """--disturbance aores in process: the loop sees the seeded AO residual's Zernikes, AR(1)/AR(2) fits reported."""
    from rtc.control import ident

    conf = make_conf(tmp_path, overrides={"aores.screen_length_px": 512, "aores.screen_width_px": 160})
    noise = 0.002
    res = control.run_sim(conf, seconds=1.5, modes=3, gains=(0.2, 0.4), noise_rad=noise, fit_seconds=1.0,
                          disturbance="aores", ar_order=2)
    D = res["delay_frames"]
    x = control.aores_series(conf, 1500, 3)
    assert np.std(x) > 5 * noise  # a disturbance well above the noise
    for label, (y, u) in res["series"].items():  # pol = x + v exactly: the loop saw the residual's frames
        err = ident.pseudo_open_loop(y, u, D) - x[D:]
        assert abs(np.std(err) / noise - 1) < 0.1, label
    an = control.analyse(res)
    fits = an["ar_fits"]
    for order in (1, 2):
        assert fits[f"ar{order}"]["misfit_db"].shape == (3,) and np.all(np.isfinite(fits[f"ar{order}"]["misfit_db"]))
    assert np.allclose(an["model"]["a2"], fits["ar2"]["model"]["a2"])  # LQG ran on the AR(2) asked for
    assert res["disturbance_kind"] == "aores" and "AO residual" in res["disturbance"]
    res["analysis"] = an
    control.plot(res, tmp_path / "control.png")
    assert control.summary(res).count("AR(") >= 2
