"""ImageStreamIO keywords (streams.isio_keywords), checked both ways against the real library's own module
(ImageStreamIOWrap): a camera's keywords read here, the loop's keywords read by the library."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from isio_tools import isio_python, milk  # noqa: F401 - fixtures
from looptools import running_loop, wait_for
from test_isio_loop import isio_conf

from rtc import config, edges, optics
from rtc.calib.products import load_into_loop
from rtc.calib.synthetic import synthetic_calibration
from rtc.runtime.proc import dm_channel, dm_output
from streams import isio
from streams.isio_keywords import camera_rate_hz, read_keywords, write_keywords

pytestmark = [pytest.mark.multiproc]

_PRELUDE = ("import ctypes, json, sys\n"
            "site = sys.argv[1]\n"
            "ctypes.CDLL(site + '/libImageStreamIO.so', mode=ctypes.RTLD_GLOBAL)\n"
            "sys.path.insert(0, site)\n"
            "import numpy as np, ImageStreamIOWrap as W\n")


def _run(site, code: str) -> str:
    p = subprocess.run([sys.executable, "-c", _PRELUDE + code, str(site)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_a_cameras_keywords_are_read_as_the_library_wrote_them(isio_python, milk):
    _run(isio_python, "img = W.Image()\n"
                      "img.create('kcam', np.zeros((8, 6), np.float32, order='F'), -1, 1, 10, 8, 2, 0)\n"
                      "img.set_kws({'FRATE': W.Image_kw('FRATE', 1500.0, 'frame rate, Hz'),\n"
                      "             'EXPTIME': W.Image_kw('EXPTIME', 0.0005, 'exposure, s'),\n"
                      "             'MODE': W.Image_kw('MODE', 'CDS', 'readout mode'),\n"
                      "             'NDR': W.Image_kw('NDR', 4, 'reads per frame')})\n")
    with isio.open("kcam") as s:
        kws = {k.name: k for k in read_keywords(s)}
    assert set(kws) == {"FRATE", "EXPTIME", "MODE", "NDR"}
    assert kws["FRATE"].type == "D" and kws["FRATE"].value == 1500.0 and kws["FRATE"].comment == "frame rate, Hz"
    assert kws["MODE"] == ("MODE", "S", "CDS", "readout mode") and kws["NDR"].value == 4
    assert camera_rate_hz(list(kws.values())) == (1500.0, "FRATE")
    assert camera_rate_hz([kws["EXPTIME"]]) == (2000.0, "EXPTIME")  # no rate: 1 / exposure
    out = subprocess.run([sys.executable, "-m", "streams", "show", "isio:kcam"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "keywords        4" in out.stdout and "FRATE" in out.stdout and "'CDS'" in out.stdout


def test_the_loops_keywords_are_read_by_the_library(isio_python, milk):
    s = isio.create("kdm", (5, 5), np.float32, nkw=4)
    try:
        write_keywords(s, {"LOOP": ("pl7", "plwfs-rtc loop"), "CONFHASH": ("0123456789abcde", "conf hash"),
                           "CALGEN": (12, "calibration generation"), "GAIN": (0.25, "loop gain")})
        write_keywords(s, {"CALGEN": (13, "calibration generation")})  # the same slot, rewritten
        got = json.loads(_run(isio_python, "img = W.Image(); img.open('kdm')\n"
                                           "print(json.dumps({k: [v.value, str(v)] for k, v in img.get_kws().items()}))\n"))
        assert {k: v[0] for k, v in got.items()} == {"LOOP": "pl7", "CONFHASH": "0123456789abcde", "CALGEN": 13,
                                                    "GAIN": 0.25}
        assert got["CALGEN"][1].endswith("calibration generation")
        with pytest.raises(isio.StreamError, match="no free keyword slot for 'MORE' \\(it has 4\\)"):
            write_keywords(s, {"MORE": (1, "")})
        with pytest.raises(isio.StreamError, match="name 'SIXTEENCHARSLONG' is 16 characters; at most 15"):
            write_keywords(s, {"SIXTEENCHARSLONG": (1, "")})
        assert [k.name for k in read_keywords(s)] == ["LOOP", "CONFHASH", "CALGEN", "GAIN"]  # nothing changed
    finally:
        s.close()
        isio.remove("kdm")


def test_the_loops_rate_is_the_one_the_camera_publishes(isio_python, milk, tmp_path):
    _run(isio_python, "for name, kws in (('rcam', {'fps': W.Image_kw('fps', 1200, 'frame rate, Hz')}),\n"
                      "                  ('ecam', {'tint': W.Image_kw('tint', 0.004, 'exposure, s')}),\n"
                      "                  ('ncam', {'MODE': W.Image_kw('MODE', 'CDS', 'readout mode')})):\n"
                      "    img = W.Image()\n"
                      "    img.create(name, np.zeros((8, 6), np.float32, order='F'), -1, 1, 10, 8, 2, 0)\n"
                      "    img.set_kws(kws)\n")

    def conf(stream, source="isio"):
        return isio_conf(tmp_path / stream, {"source": source, "simulate": False, "stream": stream})

    assert edges.loop_rate(conf("rcam")) == (1200.0, "ImageStreamIO camera rcam, keyword fps")
    assert edges.loop_rate(conf("ecam")) == (250.0, "ImageStreamIO camera ecam, keyword tint")
    with isio.open("ecam") as cam:  # the open stream a process holds
        assert edges.loop_rate(conf("ecam"), cam, (1.0, "x")) == (250.0, "ImageStreamIO camera ecam, keyword tint")
    c = conf("ncam")  # no rate keyword: camsim's parameter if given, else the conf's
    assert edges.loop_rate(c, fallback=(800.0, "camsim parameter rate_hz")) == (800.0, "camsim parameter rate_hz")
    assert edges.loop_rate(c) == (c.loop.rate_hz, "conf loop.rate_hz")
    assert edges.loop_rate(conf("nothere")) == (c.loop.rate_hz, "conf loop.rate_hz")  # no camera stream yet
    assert edges.loop_rate(conf("rcam", "camsim")) == (c.loop.rate_hz, "conf loop.rate_hz")  # not the camera


def test_dmcomb_marks_the_dm_with_the_loop_and_the_generation_in_force(isio_python, milk, tmp_path):
    conf = isio_conf(tmp_path, {"source": "isio", "simulate": False, "stream": "nocam"})
    dm = dm_output(conf)
    get = ("img = W.Image(); img.open(sys.argv[2])\n"
           "print(json.dumps({k: [v.value, str(v)] for k, v in img.get_kws().items()}))\n")

    def library_kws():
        p = subprocess.run([sys.executable, "-c", _PRELUDE + get, str(isio_python), dm], capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout)

    def calgen():
        with isio.open(dm) as s:
            return {k.name: k.value for k in read_keywords(s)}.get("CALGEN")

    with running_loop(tmp_path, procs=("dmcomb",), conf=conf):
        wait_for(lambda: calgen() is not None, 30, "dmcomb's keywords on the ImageStreamIO DM")
        got = library_kws()
        assert got["LOOP"][0] == conf.loop.name
        assert got["CONFHASH"][0] == config.section_hash(conf, "optics", "dm", "loop")[:15]
        assert got["CALGEN"][0] == 0 and got["CALGEN"][1].endswith("calibration generation in force")
        model = optics.load_model(conf)
        cal = synthetic_calibration(conf, model)
        gens = []
        for _ in range(2):  # each new generation is said (the DM idle: no channel written meanwhile)
            load_into_loop(conf, cal)
            gens.append(cal.meta["generation"])
            wait_for(lambda: calgen() == gens[-1], 30, f"CALGEN {gens[-1]} on the ImageStreamIO DM")
        got = library_kws()
        assert gens[1] == gens[0] + 1 and got["CALGEN"][0] == gens[1]
        assert got["LOOP"][0] == conf.loop.name  # rewritten in their slots, nothing else added
        assert len(got) == 3, got


def test_dmcomb_sums_every_offset_a_pymilk_writer_puts_on_an_imagestreamio_channel(isio_python, milk, tmp_path):
    """ImageStreamIOWrap's Image.write (pyMilk's set_data) posts before it counts: each offset it
    writes on dm{NN}disp05 still reaches the DM, whole (never a mix of two offsets)."""
    conf = isio_conf(tmp_path, {"source": "isio", "simulate": False, "stream": "nocam"})
    a = conf.optics.dm.actuators
    code = ("img = W.Image(); img.open(sys.argv[2])\n"
            "for line in sys.stdin:\n"
            f"    img.write(np.asfortranarray(np.full(({a}, {a}), float(line), np.float32))); print('ok', flush=True)\n")
    with running_loop(tmp_path, procs=("dmcomb",), conf=conf):
        writer = subprocess.Popen([sys.executable, "-c", _PRELUDE + code, str(isio_python), dm_channel(conf, 5)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            with isio.open(dm_output(conf)) as dm:
                for k in range(1, 6):
                    um = 0.01 * k
                    writer.stdin.write(f"{um}\n")
                    writer.stdin.flush()
                    assert writer.stdout.readline().strip() == "ok", writer.stderr.read()
                    (got,) = wait_for(lambda um=um: (d := dm.read()[0]).max() >= um - 1e-6 and (d,), 30,
                                      f"offset {um} um of dm{conf.loop.dm_index:02d}disp05 on the DM")
                    np.testing.assert_allclose(got, um, rtol=1e-6)  # the whole map, one offset
        finally:
            writer.kill()
            writer.communicate(timeout=10)
