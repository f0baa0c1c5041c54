"""Calibration products without a running loop: what they are checked against, atomic sets, generations.

Real files, real processes (a writer killed with SIGKILL), real shared-memory streams.
"""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from looptools import make_conf

import streams
from rtc import cli, config
from rtc.calib import products
from rtc.calib.products import Calibration, load_into_loop, read_products, write_products
from rtc.config import PROJECT_ROOT, controlled_modes
from rtc.errors import CalibrationError
from rtc.runtime.proc import stream_name


def _shipped_control(name: str) -> dict:
    """The control section of a shipped conf (conf/NAME.yaml) as make_conf overrides."""
    data = config.raw(PROJECT_ROOT / "conf" / f"{name}.yaml")  # its base merged in
    return {f"control.{k}": v for k, v in data["control"].items()}


def _products(conf, value: float, kind: str = "synthetic") -> Calibration:
    """Stream-bound products of the right shapes for `conf`, every value `value`."""
    want = products.expected_shapes(conf)
    return Calibration(**{k: np.full(s, value, np.float32) for k, s in want.items()},
                       meta={"kind": kind})


@pytest.fixture
def two_loops(tmp_path):
    """The same private loop on the control sections of conf/dynamic.yaml and conf/lwe.yaml."""
    dyn = make_conf(tmp_path / "dyn", "calx", _shipped_control("dynamic"))
    lwe = make_conf(tmp_path / "lwe", "calx", _shipped_control("lwe"))
    assert controlled_modes(dyn) == controlled_modes(lwe) == 12  # same shapes: only the headers differ
    return dyn, lwe


def test_a_dynamic_calibration_is_refused_by_the_lwe_loop_naming_folder_product_field_and_values(two_loops, tmp_path,
                                                                                                   capsys):
    dyn, lwe = two_loops
    folder = tmp_path / "calib-dynamic"
    write_products(dyn, _products(dyn, 0.5), folder)
    code = cli.main(["calib", "load", str(folder), "--conf", str(lwe.path)])
    err = capsys.readouterr().err
    assert code == 1
    assert str(folder) in err and "cmat" in err and "BASIS" in err and "'zernike'" in err and "'lwe'" in err, err


@pytest.mark.parametrize("field, override", [
    ("SVDMODES", {"control.svd_modes": 11, "control.nmodes": 20}),
    ("CTLHASH", {"control.regularisation": 0.05}),
    ("NBASIS", {"control.nmodes": 21}),
])
def test_control_products_of_another_control_set_up_are_refused_naming_the_field(two_loops, tmp_path, field, override):
    dyn, _ = two_loops
    other = make_conf(tmp_path / "other", "calx", {**_shipped_control("dynamic"), **override})
    folder = tmp_path / "other-calib"
    cal = _products(other, 0.5)
    cal.dark = cal.ref = None
    write_products(other, cal, folder)
    with pytest.raises(CalibrationError, match=field):
        read_products(folder, dyn, keys=("cmat", "dmmodes"))


def test_a_calibration_of_another_loop_is_refused_naming_the_loop(tmp_path):
    a = make_conf(tmp_path, "loopa")
    b = make_conf(tmp_path, "loopb")
    write_products(a, _products(a, 1.0), tmp_path / "c")
    with pytest.raises(CalibrationError, match=r"LOOP.*'loopa'.*'loopb'"):
        read_products(tmp_path / "c", b)


@pytest.mark.parametrize("key", ["dark", "ref"])
def test_a_non_finite_dark_or_reference_is_refused_when_written_and_when_loaded(tmp_path, key):
    from astropy.io import fits

    conf = make_conf(tmp_path)
    cal = _products(conf, 1.0)
    bad = getattr(cal, key).copy()
    bad.flat[3] = np.nan
    setattr(cal, key, bad)
    folder = tmp_path / "c"
    with pytest.raises(CalibrationError, match=f"{key}.*non-finite"):
        write_products(conf, cal, folder)
    assert not folder.exists()  # nothing was written
    # a file made elsewhere with the right headers and a NaN in it is refused at load
    setattr(cal, key, np.full_like(bad, 1.0))
    write_products(conf, cal, folder)
    path = folder / products.FILES[key]
    with fits.open(path) as hdul:
        header = hdul[0].header.copy()
    fits.PrimaryHDU(bad, header=header).writeto(path, overwrite=True)
    with pytest.raises(CalibrationError, match=f"{path.name}.*non-finite"):
        read_products(folder, conf)


def test_a_measured_dark_with_non_finite_frames_is_refused():
    from rtc.calib.acquire import check_finite

    with pytest.raises(CalibrationError, match="dark.*3 of 10 frames.*non-finite"):
        check_finite("dark", np.array([np.nan]), nonfinite=3, nframes=10)


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from rtc import config
    from rtc.calib.products import Calibration, expected_shapes, write_products
    conf = config.load(sys.argv[1])
    want = expected_shapes(conf)
    k = int(sys.argv[3])
    while True:
        k += 1
        write_products(conf, Calibration(**{p: np.full(s, k, np.float32) for p, s in want.items()},
                                          meta={"kind": "synthetic"}), sys.argv[2])
        print(k, flush=True)
""")


def _set_value(conf, folder) -> float:
    """The one value every product of the folder holds (fails on a mix of two sets)."""
    cal = read_products(folder, conf)
    values = {float(v) for k in products.STREAMS for v in np.unique(getattr(cal, k))}
    assert len(values) == 1, f"{folder} holds a mix of calibration sets: {sorted(values)}"
    return values.pop()


def test_a_writer_killed_at_any_moment_leaves_the_old_set_or_the_new_one_never_a_mix(tmp_path):
    conf = make_conf(tmp_path)
    folder = tmp_path / "calib"
    write_products(conf, _products(conf, 0.0), folder)
    rng = np.random.default_rng(20261215)
    last = 0
    for _trial in range(12):
        child = subprocess.Popen([sys.executable, "-c", WRITER, str(conf.path), str(folder), str(last)],
                                 cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            first = child.stdout.readline()  # one whole set written: the writer is in its loop
            assert first, child.stderr.read()
            time.sleep(rng.uniform(0.0, 0.3))
            child.kill()
            out, _ = child.communicate(timeout=30)
        finally:
            if child.poll() is None:
                child.kill()
                child.communicate()
        done = [int(x) for x in (first + out).split()]
        value = _set_value(conf, folder)
        # the last set the writer reported complete, or the one it was writing when killed
        assert value in (done[-1], done[-1] + 1), (value, done[-1])
        last = int(value)
    # the next writer clears what the killed ones left beside the folder (a lock file stays)
    write_products(conf, _products(conf, -1.0), folder)
    assert [p.name for p in folder.parent.iterdir() if p.name.startswith(".calib.")] == [".calib.lock"]


def test_a_reader_beside_a_writer_of_whole_sets_reads_one_set_each_time(tmp_path):
    conf = make_conf(tmp_path)
    folder = tmp_path / "calib"
    write_products(conf, _products(conf, 0.0), folder)
    child = subprocess.Popen([sys.executable, "-c", WRITER, str(conf.path), str(folder), "0"],
                             cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline(), child.stderr.read()
        seen = set()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            seen.add(_set_value(conf, folder))  # fails on a mix of two sets
    finally:
        child.kill()
        child.communicate()
    assert len(seen) > 3  # the sets did change under the reader


def test_a_new_set_keeps_the_products_it_does_not_replace(tmp_path):
    conf = make_conf(tmp_path)
    folder = tmp_path / "calib"
    write_products(conf, _products(conf, 1.0), folder)
    write_products(conf, Calibration(dark=np.full(products.expected_shapes(conf)["dark"], 2.0, np.float32),
                                     meta={"kind": "measured"}), folder)
    cal = read_products(folder, conf)
    assert cal.dark.flat[0] == 2.0 and cal.cmat.flat[0] == 1.0
    assert cal.meta["kinds"] == {**{k: "synthetic" for k in products.expected_shapes(conf)}, "dark": "measured"}
    assert cal.meta["kind"] == "synthetic"  # the control matrix's


@pytest.fixture
def loop_streams(tmp_path):
    """A conf whose calibration streams are removed after the test."""
    conf = make_conf(tmp_path)
    yield conf
    for short in (*products.STREAMS.values(), products.CALGEN):
        streams.remove(stream_name(conf, short), missing_ok=True)


def test_each_load_is_one_generation_whose_products_current_returns(loop_streams):
    conf = loop_streams
    written = load_into_loop(conf, _products(conf, 1.0))
    assert stream_name(conf, products.CALGEN) in written
    g1, cal1 = products.current(conf)
    assert g1.gen >= 1 and g1.nmodes == controlled_modes(conf) and g1.kind == "synthetic"
    assert cal1.cmat.flat[0] == 1.0 and cal1.dmmodes.flat[0] == 1.0
    load_into_loop(conf, Calibration(cmat=np.full(products.expected_shapes(conf)["cmat"], 2.0, np.float32),
                                     meta={"kind": "measured"}))
    g2, cal2 = products.current(conf)
    assert g2.gen == g1.gen + 1 and g2.kind == "measured"
    assert cal2.cmat.flat[0] == 2.0 and cal2.dmmodes.flat[0] == 1.0 and cal2.dark.flat[0] == 1.0
    assert g2.cnt["cmat"] == g1.cnt["cmat"] + 1 and g2.cnt["dmmodes"] == g1.cnt["dmmodes"]


def test_rtc_calib_current_names_the_generation_in_force(loop_streams, capsys):
    conf = loop_streams
    assert cli.main(["calib", "current", "--conf", str(conf.path)]) == 1  # nothing loaded yet
    assert "no calibration loaded" in capsys.readouterr().err
    load_into_loop(conf, _products(conf, 1.0, kind="measured"))
    g, _ = products.current(conf)
    assert cli.main(["calib", "current", "--conf", str(conf.path)]) == 0
    out = capsys.readouterr().out
    assert f"generation {g.gen}, measured, {controlled_modes(conf)} modes" in out


def test_a_re_created_calibration_stream_is_followed_by_its_readers(loop_streams):
    conf = loop_streams
    load_into_loop(conf, _products(conf, 1.0))
    name = stream_name(conf, "cmat")
    plain = streams.open(name)  # how mvm holds it today: one handle, its counter polled
    follower = products.Follower(conf, ("cmat",))
    out = {"cmat": np.zeros(plain.shape, np.float32)}
    assert follower.moved()
    g = follower.take(out)
    assert out["cmat"].flat[0] == 1.0 and not follower.moved()
    cnt = plain.cnt
    streams.remove(name)  # e.g. `python -m streams rm`, or a tool that re-creates it
    load_into_loop(conf, _products(conf, 3.0))
    # the fault: the old handle sees no new frame, the later calibration is silently ignored
    assert plain.cnt == cnt and plain.data.flat[0] == 1.0
    # the fix: calgen moved, and the follower re-attaches the new segment and takes it
    assert follower.moved()
    g2 = follower.take(out)
    assert g2.gen == g.gen + 1 and out["cmat"].flat[0] == 3.0 and follower.changed == ("cmat",)
    load_into_loop(conf, Calibration(dark=np.zeros(products.expected_shapes(conf)["dark"], np.float32),
                                     meta={"kind": "measured"}))
    g3 = follower.take(out)
    assert g3.gen == g2.gen + 1 and follower.changed == () and out["cmat"].flat[0] == 3.0  # a dark-only load
    assert g3.kind == "synthetic"  # the kind of the control matrix in force, not of the dark
    plain.close()
    follower.close()


def test_generations_keep_counting_after_the_calgen_stream_is_removed(loop_streams):
    conf = loop_streams
    load_into_loop(conf, _products(conf, 1.0))
    g1, _ = products.current(conf)
    streams.remove(stream_name(conf, products.CALGEN))
    load_into_loop(conf, _products(conf, 2.0))
    g2, _ = products.current(conf)
    assert g2.gen > g1.gen  # a reader never sees a generation number twice


def test_a_product_stream_of_another_shape_refuses_the_load_and_writes_nothing(loop_streams):
    conf = loop_streams
    load_into_loop(conf, _products(conf, 1.0))
    g1, _ = products.current(conf)
    wrong = stream_name(conf, "dmmodes")
    streams.remove(wrong)
    streams.create(wrong, (3, 50, 50), np.float32).close()
    with pytest.raises(CalibrationError, match=f"{wrong}.*shape"):
        load_into_loop(conf, _products(conf, 2.0))
    g, cal = products.current(conf, keys=("dark", "ref", "cmat"))
    assert g.gen == g1.gen and cal.cmat.flat[0] == 1.0


def test_a_calibration_stream_held_by_another_writer_refuses_the_load_whole(loop_streams):
    conf = loop_streams
    load_into_loop(conf, _products(conf, 1.0))
    g1, _ = products.current(conf)
    holder = streams.open(stream_name(conf, "dmmodes"))
    holder.claim()
    try:
        with pytest.raises(CalibrationError, match=f"{stream_name(conf, 'dmmodes')}.*nothing was loaded"):
            load_into_loop(conf, _products(conf, 2.0))
    finally:
        holder.close()
    g, cal = products.current(conf)
    assert g.gen == g1.gen and cal.cmat.flat[0] == 1.0  # not even the control matrix was written
