"""The port map found on frames of lanterns the model does not know (tests/foreign.py): positions,
widths, bad pixels, order, masks, the refusals, and the ports.fits product."""

from __future__ import annotations

import numpy as np
import pytest
from foreign import ForeignLantern
from looptools import make_conf

from rtc.calib import ports as P
from rtc.calib.portmap import port_hdul, read_ports
from rtc.calib.products import read_products, write_set
from rtc.errors import CalibrationError
from rtc.frame.wfs import Spots, extract

GEOMETRIES = {  # nothing tuned to one pattern: frame, pitch, rotation, widths, dtype vary
    "uint16-64x80": dict(shape=(64, 80), pitch=8.0, rotation_deg=17.0, centre=(30.0, 44.0), sigma_range=(0.8, 1.2),
                         seed=5, dtype="uint16"),
    "int16-48x48": dict(shape=(48, 48), pitch=7.5, rotation_deg=-41.0, centre=(24.3, 23.1), sigma_range=(0.7, 1.0),
                        seed=11, dtype="int16"),
    "int32-70x60": dict(shape=(70, 60), pitch=10.0, rotation_deg=88.0, centre=(36.0, 29.5), sigma_range=(1.0, 1.5),
                        seed=23, dtype="int32"),
    "float32-56x72": dict(shape=(56, 72), pitch=7.5, rotation_deg=5.0, centre=(27.0, 37.0), sigma_range=(0.75, 1.1),
                          seed=31, dtype="float32"),
}


def _lantern(name):
    g = dict(GEOMETRIES[name])
    dtype = g.pop("dtype")
    return ForeignLantern(**g), dtype


def _powers(lantern, lo=400.0, hi=4000.0):
    return np.random.default_rng(lantern.seed + 7).uniform(lo, hi, lantern.nports)


def _stats(lantern, dtype, n=60, **render):
    p = _powers(lantern)
    return P.FrameStats.of((lantern.render(p, dtype, **render) for _ in range(n)), dtype)


def _nearest(found, truth):
    d = np.sqrt(((found[:, None] - truth[None]) ** 2).sum(-1))
    return d.argmin(axis=1), d.min(axis=1)


@pytest.mark.parametrize("name", list(GEOMETRIES))
def test_every_port_of_a_foreign_lantern_is_found_to_a_small_fraction_of_a_pixel(name):
    lantern, dtype = _lantern(name)
    pm = P.find_ports(_stats(lantern, dtype), lantern.nports)
    j, err = _nearest(pm.positions, lantern.positions)
    assert sorted(j) == list(range(lantern.nports))  # one found spot per true port
    print(f"{name}: position error max {err.max():.3f} px, RMS {np.sqrt((err ** 2).mean()):.3f} px")
    assert err.max() < 0.1
    assert np.abs(pm.sigmas - lantern.sigmas[j]).max() < 0.1
    hot = {tuple(rc) for rc in lantern.hot_pixels}
    assert hot <= {tuple(rc) for rc in np.argwhere(pm.bad)}  # every hot pixel is marked
    assert pm.bad.sum() <= len(hot) + 2
    flux = pm.fluxes / _powers(lantern)[j]
    assert flux.std() / flux.mean() < 0.05  # each mask measures its own port, in proportion


def test_the_masks_measure_a_noiseless_frame_s_port_powers_and_leave_bad_pixels_out():
    lantern, dtype = _lantern("uint16-64x80")
    pm = P.find_ports(_stats(lantern, "float32"), lantern.nports)
    assert not np.isin(np.flatnonzero(pm.bad), pm.index).any()
    p = _powers(lantern)
    frame = lantern.render(p, "float32", noise=False).astype(np.float32)
    dark = np.full(lantern.shape, lantern.bias, np.float32)
    out = np.zeros(lantern.nports, np.float32)
    total = extract(frame, dark, Spots(pm.start, pm.index, pm.weight), np.zeros(lantern.nports, np.float32), out)
    j, _ = _nearest(pm.positions, lantern.positions)
    np.testing.assert_allclose(out, p[j] / p.sum(), rtol=0.05)  # normalised port powers (gain 3 % RMS)
    assert total == pytest.approx(p.sum(), rel=0.05)
    s2 = P.sparse_from_dense(pm.dense(), pm.nports)  # what wfsproc rebuilds from wfsmask
    for a, b in zip(s2, (pm.start, pm.index, pm.weight)):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_the_default_order_is_by_ring_then_angle_and_reproducible():
    lantern, dtype = _lantern("int16-48x48")
    st = _stats(lantern, dtype)
    a, b = P.find_ports(st, lantern.nports), P.find_ports(st, lantern.nports)
    np.testing.assert_array_equal(a.positions, b.positions)
    d = a.positions - a.positions.mean(0)
    r = np.hypot(d[:, 0], d[:, 1])
    assert r[0] < 1.0 and r[1:7].max() < r[7:].min()  # centre, inner ring, outer ring
    ang = np.unwrap(np.arctan2(d[1:7, 0], d[1:7, 1]))
    assert (np.diff(ang) > 0).all()  # counter-clockwise from +x


@pytest.mark.parametrize("name", ["uint16-64x80", "int32-70x60"])
def test_a_layout_is_matched_by_the_hungarian_assignment_after_a_similarity_fit(name):
    lantern, dtype = _lantern(name)
    a = np.deg2rad(33.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    layout = (lantern.positions - lantern.positions.mean(0)) @ rot.T / 7.3 + 2.0  # the true positions, another frame
    pm = P.find_ports(_stats(lantern, dtype), lantern.nports, layout=layout)
    err = np.hypot(*(pm.positions - lantern.positions).T)
    assert err.max() < 0.1  # port i is the layout's port i: the lantern's permutation undone
    assert pm.layout_residual_px < 0.1


def test_a_roi_finds_the_ports_inside_it_and_the_masks_index_the_full_frame():
    lantern = ForeignLantern(shape=(90, 120), centre=(60.0, 80.0), seed=41)
    stats = _stats(lantern, "uint16")
    stray = np.zeros(lantern.shape, bool)
    stray[10:13, 10:13] = True  # a bright thing outside the window
    stats.mean[stray] += 5000.0
    with pytest.raises(CalibrationError, match="found 20 spots"):
        P.find_ports(stats, lantern.nports)
    pm = P.find_ports(stats, lantern.nports, roi=(25, 40, 65, 80))
    _, err = _nearest(pm.positions, lantern.positions)
    assert err.max() < 0.1
    rows, cols = np.unravel_index(pm.index, lantern.shape)
    assert rows.min() >= 25 and cols.min() >= 40
    with pytest.raises(CalibrationError, match=r"camera.roi = \[50, 40, 65, 80\] does not fit in the 90 x 120"):
        P.find_ports(stats, lantern.nports, roi=(50, 40, 65, 80))


def test_a_covered_port_is_refused_with_the_spots_found():
    lantern, dtype = _lantern("float32-56x72")
    with pytest.raises(CalibrationError, match=r"found 18 spots where 19 were expected, at \(row, col\) \("):
        P.find_ports(_stats(lantern, dtype, covered=(4,)), lantern.nports)


def test_no_light_is_refused_as_the_source_off():
    lantern, dtype = _lantern("uint16-64x80")
    with pytest.raises(CalibrationError, match="found 0 spots.*is the source on"):
        P.find_ports(_stats(lantern, dtype, source=False), lantern.nports)


@pytest.mark.parametrize("gap_px", [0.6, 2.3])
def test_two_merged_spots_are_refused(gap_px):
    lantern, dtype = _lantern("uint16-64x80")
    lantern.positions[1] = lantern.positions[0] + [gap_px, 0.0]  # port 1's spot onto port 0's
    lantern.footprints = lantern._footprints()
    with pytest.raises(CalibrationError, match="found 18 spots|overlap"):
        P.find_ports(_stats(lantern, dtype), lantern.nports)


def test_a_saturated_port_is_refused_naming_its_peak_and_the_limit():
    lantern, dtype = _lantern("int16-48x48")
    p = _powers(lantern)
    p[lantern.perm[3]] = 3e5
    st = P.FrameStats.of((lantern.render(p, dtype) for _ in range(20)), dtype)
    with pytest.raises(CalibrationError, match=r"the camera is saturated: \d+ pixels about \(.*\) reach the int16 "
                                               r"camera's limit 32767 ADU \(peak 32767\)"):
        P.find_ports(st, lantern.nports)


def test_a_port_too_faint_to_trust_is_refused_with_its_snr():
    lantern, dtype = _lantern("uint16-64x80")
    with pytest.raises(CalibrationError, match=r"too faint to trust: SNR \d+\.\d per frame, at least 1000"):
        P.find_ports(_stats(lantern, dtype), lantern.nports, min_snr=1000.0)


def test_a_dark_s_hot_and_dead_pixels_are_bad():
    lantern, dtype = _lantern("uint16-64x80")
    dark = np.full(lantern.shape, lantern.bias) + np.random.default_rng(3).normal(0, 1, lantern.shape)
    dark[lantern.hot_pixels[:, 0], lantern.hot_pixels[:, 1]] += lantern.hot_level
    dark[5, 7] = 0.0  # dead
    pm = P.find_ports(_stats(lantern, dtype), lantern.nports, dark=dark)
    assert pm.bad[5, 7] and pm.bad[lantern.hot_pixels[:, 0], lantern.hot_pixels[:, 1]].all()
    assert pm.background == pytest.approx(0.0, abs=1.0)


def test_ports_fits_is_a_product_of_the_set_and_reads_back(tmp_path):
    conf = make_conf(tmp_path, overrides={"optics.detector.shape": [64, 80]})
    lantern, dtype = _lantern("uint16-64x80")
    st = _stats(lantern, dtype)
    pm = P.find_ports(st, lantern.nports)
    write_set(conf.loop.calib_dir, {"ports.fits": port_hdul(conf, pm, st.mean, {"kind": "measured", "nframes": 60})})
    cal = read_products(conf.loop.calib_dir, conf, keys=("ports",))  # checked like every product
    np.testing.assert_array_equal(cal.ports, pm.dense())
    back, mean, hdr = read_ports(f"{conf.loop.calib_dir}/ports.fits")
    np.testing.assert_allclose(back.positions, pm.positions)
    np.testing.assert_array_equal(back.index, pm.index)
    np.testing.assert_array_equal(back.bad, pm.bad)
    assert hdr["SHAPE"] == "64x80" and hdr["NPORTS"] == 19 and hdr["KIND"] == "measured" and hdr["NFRAMES"] == 60
    np.testing.assert_allclose(mean, st.mean, rtol=1e-6)


def test_the_ports_figure_is_drawn(tmp_path):
    from rtc.calib.portfig import draw_ports

    lantern, dtype = _lantern("int32-70x60")
    st = _stats(lantern, dtype)
    path = draw_ports(P.find_ports(st, lantern.nports), st.mean, tmp_path / "ports.png")
    assert path.stat().st_size > 10_000


def test_the_dashboard_draws_and_measures_the_measured_ports(tmp_path):
    from rtc.dashboard.hub import Hub

    conf = make_conf(tmp_path, overrides={"optics.detector.shape": [64, 80]})
    assert Hub(conf).ports_from.startswith("the detector geometry")  # no ports.fits yet
    lantern, dtype = _lantern("uint16-64x80")
    st = _stats(lantern, dtype)
    pm = P.find_ports(st, lantern.nports)
    write_set(conf.loop.calib_dir, {"ports.fits": port_hdul(conf, pm, st.mean, {"kind": "measured"})})
    hub = Hub(conf)  # not started: no zenoh session
    assert hub.ports_from.startswith("measured")
    np.testing.assert_allclose(hub.spots, pm.positions)
    np.testing.assert_allclose(hub.radii, P.FOOTPRINT_SIGMAS * pm.sigmas)
    hub.dark = np.full(lantern.shape, lantern.bias, np.float32)
    p = _powers(lantern)
    hub._put_image("wfsim", {}, lantern.render(p, "float32", noise=False)[None])
    j, _ = _nearest(pm.positions, lantern.positions)
    np.testing.assert_allclose(hub.fluxes, p[j], rtol=0.06)  # the measured masks, in ADU
