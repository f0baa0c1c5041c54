"""The realistic lantern (rtc.optics.taper): the scalar mode solver against the step-index fibre, the local
modes, power conservation, the adiabatic limit, the conf option and the cache.

One small taper is solved once for the module (ratio 0.2, cores at 30 um pitch, 2.5 um cells, 6 stations:
about 10 s on a loaded machine); the default conf's taper (16 stations, 1.5 um cells) takes minutes and is
built by ``rtc model build`` only.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtc.errors import ConfigError
from rtc.optics import simloop, taper

SMALL = {"lantern.model": "realistic", "lantern.taper.ratio": 0.2, "lantern.taper.core_pitch_um": 30.0,
         "lantern.taper.grid_um": 2.5, "lantern.taper.stations": 6}


def small_conf(**more):
    return simloop.derived_conf(None, **{**SMALL, **more})


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    conf = small_conf()
    cache_dir = tmp_path_factory.mktemp("taper")
    stations, meta = taper.load_stations(conf, cache_dir=cache_dir)
    return conf, stations, meta, cache_dir


def test_lp01_beta_matches_the_step_index_fibre():
    """One core alone on a fine grid: the solver's b = (n_eff^2 - n_cl^2) / NA^2 against the Bessel equation."""
    conf = small_conf()
    g = taper.TaperGeometry(conf)
    half = 16.0  # the mode decays as exp(-0.4 r / um): the zero field at +-16 um shifts b by < 1e-5
    for h, tol in ((1.5, 2e-2), (0.8, 4e-3), (0.5, 1e-3)):  # 1.5 um: the default conf's cells
        edges = np.arange(-half, half + h / 2, h)
        n2 = taper.index_map(edges, edges, g, cores=np.array([[0.0, 0.0]]), cladding=False)
        lap, _, _, _ = taper.grid_operator(edges, edges, None, None)
        lam, _ = taper.solve_modes(lap, n2, g.k, g.n_core, 2)
        b = (lam / g.k ** 2 - g.n_clad ** 2) / g.na ** 2
        u, w = taper.step_index_lp01(g.core_v)
        b_exact = (w / g.core_v) ** 2
        assert abs(b[0] - b_exact) < tol, (h, b[0], b_exact)
        assert b[1] < 0  # single-mode: the next mode is not guided by the core (V = 1.84 < 2.405)
    assert 0.3 < b_exact < 0.4


def test_local_modes_are_orthonormal_over_the_plane():
    """The four parity classes' modes, unfolded to the whole plane, are orthonormal together."""
    conf = small_conf()
    g = taper.TaperGeometry(conf)
    edges, classes = taper._grids(g)
    full = np.concatenate([-edges[::-1], edges[1:]])
    area = np.outer(np.diff(full), np.diff(full)).ravel()
    fields = []
    for cls in classes:
        st = taper.local_modes(g, cls, 0.5)
        fields.append(taper._full_field(st["phi"], cls).reshape(g.modes_per_class, -1))
        assert np.allclose(st["C"], -st["C"].T)  # the coupling is antisymmetric: power-conserving
    f = np.concatenate(fields)
    gram = (f * area) @ f.T
    assert np.abs(gram - np.eye(len(f))).max() < 1e-9


def test_mode_counts_per_parity_class(solved):
    """Modes above the jacket's index at the multimode end by class (even-even, odd-x, odd-y, odd-odd): the 19
    LP modes (6, 5, 5, 3) plus, at this taper's ratio 0.2 (cores of V 0.37 there), a 20th even-even one;
    19 core modes at the single-mode end (7, 5, 4, 3). The symmetric 1-6-12 hexagon has 4 odd-y core
    modes for the 5 odd-y LP modes: one of them ends in the cladding."""
    conf, st, _, _ = solved
    g = taper.TaperGeometry(conf)
    neff = st["beta"] / g.k
    mm = (neff[:, 0] > g.n_jacket).sum(axis=1)
    sm = (neff[:, -1] > g.n_clad).sum(axis=1)
    assert mm.tolist() == [7, 5, 5, 3]
    assert sm.tolist() == [7, 5, 4, 3]


def test_power_is_conserved_and_never_created(solved):
    conf, st, meta, _ = solved
    g = taper.TaperGeometry(conf)
    for length in (0.5, 20.0):
        e = taper.propagate(st, g, length)
        assert np.abs(e.conj().T @ e - np.eye(len(e))).max() < 1e-9  # lossless among the tracked modes
        sv = np.linalg.svd(taper.transfer_of(st, g, length), compute_uv=False)
        assert sv.max() <= 1 + 1e-6
    assert min(meta["entrance_power"]) > 0.98  # the local modes at the entrance span the LP modes
    gram = st["core_gram"]
    assert np.abs(gram - np.eye(19)).max() < 1e-4  # the ports are (nearly) orthogonal core modes


def test_adiabatic_limit_and_loss_of_a_short_taper(solved):
    """A long taper maps 18 modes losslessly (singular values -> 1), the 19th to cladding (the class count
    mismatch); a short one loses light to cladding modes: its transmitted power is lower."""
    conf, st, _, _ = solved
    g = taper.TaperGeometry(conf)
    long = np.linalg.svd(taper.transfer_of(st, g, 1e4), compute_uv=False)
    short = np.linalg.svd(taper.transfer_of(st, g, 0.5), compute_uv=False)
    assert np.sum(long > 0.95) == 18 and long[-1] < 0.05
    assert np.sum(short ** 2) < np.sum(long ** 2) - 1.0


def test_conf_option_is_validated():
    with pytest.raises(ConfigError, match="optics.lantern.taper.core_pitch_um"):
        small_conf(**{"lantern.taper.core_pitch_um": 80.0})  # outer cores outside a 75 um cladding
    with pytest.raises(ConfigError, match="not single-mode"):
        small_conf(**{"lantern.taper.core_diameter_um": 12.0})
    with pytest.raises(ConfigError, match="lantern.model"):
        small_conf(**{"lantern.model": "perfect"})
    with pytest.raises(ConfigError, match="computes the transfer"):
        small_conf(**{"lantern.transfer": "tests/data/does_not_matter.npy"})


def test_cache_keys():
    from rtc.optics import cache

    ideal = simloop.derived_conf(None)
    ideal_other = simloop.derived_conf(None, **{"lantern.taper.length_mm": 5.0})
    assert cache.cache_key(ideal) == cache.cache_key(ideal_other)  # the ideal model ignores the taper
    a, b = small_conf(), small_conf(**{"lantern.taper.length_mm": 5.0})
    assert cache.cache_key(a) != cache.cache_key(b)                # the transfer depends on L
    assert taper.taper_key(a) == taper.taper_key(b)                 # the solved stations do not
    assert cache.cache_key(a) != cache.cache_key(ideal)


def test_optical_model_uses_the_realistic_transfer(solved):
    from rtc import optics

    _, st, _, cache_dir = solved
    conf = small_conf(pupil_samples=48)
    model = optics.load_model(conf, build=True, cache_dir=cache_dir)
    expected = taper.transfer_of(st, taper.TaperGeometry(conf))
    assert np.allclose(model.transfer, expected)
    # the ideal unitary keeps all the light coupled into the LP modes; the taper loses some of it
    ideal = float(np.sum(np.abs(model.lp_matrix.sum(axis=1)) ** 2))
    assert model.coupling_efficiency < ideal
    with pytest.raises(ValueError, match="amplifies"):
        model.set_transfer(2 * expected)


def test_rtc_exp_lantern_compares_ideal_and_realistic(solved, tmp_path):
    """The experiment's CLI on the small taper (cached by the fixture) and a 48-sample pupil, quick setting."""
    import json

    import yaml

    from rtc import config
    from rtc.exp import lantern

    _, _, _, cache_dir = solved
    raw = yaml.safe_load(config.DEFAULT_CONF.read_text())
    raw["loop"].update(run_dir=str(tmp_path / "run"), calib_dir=str(tmp_path / "calib"), cache_dir=str(cache_dir))
    raw["optics"]["pupil_samples"] = 48
    raw["optics"]["lantern"]["taper"] = {k.split(".")[-1]: v for k, v in SMALL.items() if "taper." in k}
    path = tmp_path / "conf.yaml"
    path.write_text(yaml.safe_dump(raw))
    assert lantern.main(["--conf", str(path), "--quick", "--lengths", "5"]) == 0
    out = tmp_path / "run" / "exp" / "lantern"
    res = json.loads((out / "result.json").read_text())
    assert (out / "lantern.png").is_file()
    ideal, real = res["cases"]["ideal"], res["cases"]["realistic, L = 5 mm"]
    assert np.allclose(ideal["transfer_singular_values"], 1.0, atol=1e-9)
    assert max(real["transfer_singular_values"]) <= 1 + 1e-6 and min(real["transfer_singular_values"]) < 0.05
    assert real["coupling"] < ideal["coupling"]
    for case in (ideal, real):
        assert set(case["zernike_static"]) == {"2", "3", "4", "5", "6"}
        assert all(np.isfinite(f) for f in case["segment_piston_fraction"].values())
