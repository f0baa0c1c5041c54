"""rtc exp control in process (--sim): each law's residual against its model and the bound; JSON and figure."""

import json

import numpy as np
from looptools import make_conf

from rtc.exp import control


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
    path = control.write_result(conf, control.NAME, res)
    control.plot(res, path.parent / "control.png")
    data = json.loads(path.read_text())
    assert data["analysis"]["laws"]["lqg"]["how"] == "simulated" and data["delay_frames"] == 3
    assert (path.parent / "control.png").stat().st_size > 10_000
    assert np.isfinite(data["analysis"]["bound_total_rad"])


def test_registered_in_the_cli():
    from rtc.cli.exp import EXPERIMENTS

    assert EXPERIMENTS["control"][0] == "rtc.exp.control:main"
