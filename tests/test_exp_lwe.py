"""The LWE experiment: degrees of freedom sensed and the closed-loop correction of a segment piston."""

import numpy as np
import pytest
from looptools import make_conf

from rtc.exp import lwe
from rtc.exp.common import ExperimentError


def test_dof_criterion_counts_singular_values_above_the_threshold():
    rm = np.diag([1.0, 0.5, 0.11, 0.09, 0.0])
    assert lwe.dof_sensed(rm, 0.1)[0] == 3
    assert lwe.dof_sensed(rm, 0.01)[0] == 4


def test_phase_projection_returns_the_amplitude_of_a_piston_and_ignores_global_piston(tmp_path):
    from rtc import optics
    conf = make_conf(tmp_path)
    model = optics.load_model(conf)
    b = optics.modes.lwe(model)
    glob = b[0] + b[3] + b[6] + b[9]
    assert lwe.phase_projection(model, 0.7 * b[3] + 0.2 * glob, b[3]) == pytest.approx(0.7, rel=0.02)


def test_an_lwe_experiment_on_a_zernike_loop_is_refused(tmp_path):
    with pytest.raises(ExperimentError, match="12 LWE modes"):
        lwe.run_lwe(make_conf(tmp_path))


@pytest.mark.slow
@pytest.mark.multiproc
@pytest.mark.timeout(1600)  # the first test to ask for it runs reproduce --quick
@pytest.mark.xdist_group("reproduce")  # under pytest -n, on the worker that ran it
def test_the_lwe_loop_corrects_a_segment_piston_and_cannot_see_the_global_piston(reproduced):
    """On conf/lwe.yaml's loop (12 LWE modes), measured calibration (reproduce --quick: segment 1)."""
    res = reproduced.result("lwe", "lwe")
    seg = res["per_segment"]["1"]
    assert seg["all_stable"]
    assert seg["fraction"] == pytest.approx(res["expected_fraction"], rel=0.1)
    # 12 modes, 11 degrees of freedom: the global piston's singular value is the measured response's
    # noise floor (one push-pull cycle: about 1 %), far below the sensing criterion's 0.1
    assert res["dof_sensed"] <= 11 and res["sv_relative"][-1] < 0.03
