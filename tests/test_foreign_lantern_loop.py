"""conf/cacao-hw.yaml on a lantern the model does not know: a camera driver of its own (tests/foreign_camera.py,
writing the ImageStreamIO camera with the library's pybind11 module and reading the ImageStreamIO DM),
`rtc calib all` on it, the loop closed on a static aberration, and the refusals on the live camera."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import numpy as np
import pytest
from foreign import ForeignOptics
from isio_tools import milk  # noqa: F401 - fixture
from looptools import json_event, make_conf, running_loop, wait_for
from test_isio_loop import mean_isio_map

from rtc import cli, config
from rtc.calib.portmap import read_ports
from rtc.calib.products import read_products
from rtc.control import static_residual
from rtc.params import ParamBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_channel, dm_output
from streams import isio

pytestmark = [pytest.mark.multiproc, pytest.mark.slow, pytest.mark.timeout(1500)]

PEERS = config.PROJECT_ROOT.parent / "shared" / "peers"
SITE = sysconfig.get_paths()["platlib"]  # where pip puts ImageStreamIOWrap and its libImageStreamIO.so


def _wrap_env() -> dict:
    return {**os.environ, "LD_LIBRARY_PATH": SITE + os.pathsep + os.environ.get("LD_LIBRARY_PATH", "")}


@pytest.fixture(scope="module")
def isio_wrap() -> dict:
    """The library's own Python module importable (built into this environment once); the env to run it with."""
    env = _wrap_env()
    probe = [sys.executable, "-c", "import ImageStreamIOWrap"]
    if subprocess.run(probe, env=env, capture_output=True).returncode != 0:
        script = PEERS / "build-imagestreamio-python.sh"
        if not script.exists():
            pytest.skip(f"ImageStreamIOWrap is not installed and {script} is missing")
        b = subprocess.run([str(script), sys.prefix], capture_output=True, text=True, timeout=600)
        if b.returncode != 0 or subprocess.run(probe, env=env, capture_output=True).returncode != 0:
            pytest.skip(f"ImageStreamIOWrap could not be built: {b.stderr[-500:]}")
    return env


AMP = 0.2  # rad RMS of the static aberration
GEOMETRY = {"shape": (64, 80), "rotation": 17.0, "pitch": 8.0, "centre": (30.0, 44.0), "seed": 5}


def _camera(milk, conf, env, control: Path, geometry: dict) -> subprocess.Popen:  # noqa: F811
    g = geometry
    p = subprocess.Popen([sys.executable, str(Path(__file__).with_name("foreign_camera.py")),
                          "--stream", conf.camera.stream, "--dm", dm_output(conf), "--control", str(control),
                          "--shape", *map(str, g["shape"]), "--rotation", str(g["rotation"]), "--pitch", str(g["pitch"]),
                          "--centre", *map(str, g["centre"]), "--seed", str(g["seed"]), "--rate", "400"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**env, "MILK_SHM_DIR": str(milk.dir)})
    milk.procs.append(p)
    return p


def _hw_conf(tmp: Path, geometry: dict):
    return make_conf(tmp, base=config.PROJECT_ROOT / "conf" / "cacao-hw.yaml", overrides={
        "optics.detector.shape": list(geometry["shape"]), "optics.detector.dtype": "uint16",
        "calibration.port_frames": 100, "calibration.ref_frames": 200, "calibration.cycles": 2,
        "calibration.average_frames": 10, "calibration.settle_frames": 5, "camera.stream": "fcam"})


def _refused(conf, capsys, what: str) -> str:
    assert cli.main(["calib", "ports", "--conf", str(conf.path), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert what in err, err
    return err


def test_cacao_hw_calibrates_and_closes_on_a_foreign_lantern(milk, isio_wrap, tmp_path, capsys):  # noqa: F811
    conf = _hw_conf(tmp_path, GEOMETRY)
    control = tmp_path / "camera.json"
    control.write_text("{}")
    truth = ForeignOptics(seed=GEOMETRY["seed"] + 100)  # the camera's own optics: judges the residual
    with running_loop(tmp_path, procs=tuple(p for p in runctl.loop_procs(conf) if p != "gateway"), conf=conf):
        cam = _camera(milk, conf, isio_wrap, control, GEOMETRY)
        made = json_event(cam, "created", 120, "foreign camera")
        json_event(cam, "control", 60, "foreign camera")
        t0 = time.monotonic()
        assert cli.main(["calib", "all", "--conf", str(conf.path), "--quiet"]) == 0, capsys.readouterr().err
        took = time.monotonic() - t0
        out = capsys.readouterr().out
        with capsys.disabled():
            print(out)
        assert "dark: not measured" in out and "ports: 19 found" in out
        pm, _, hdr = read_ports(f"{conf.loop.calib_dir}/ports.fits")
        pos = np.asarray(made["positions"])
        err = np.sqrt(((pm.positions[:, None] - pos[None]) ** 2).sum(-1)).min(axis=1)
        shown = []
        shown.append(f"foreign lantern: every port found, position error max {err.max():.3f} px; rtc calib all {took:.1f} s "
              f"(the ports step {out.split('ports: 19 found in ')[1].split(' s')[0]} s)")
        assert err.max() < 0.15 and hdr["CAMERA"] == "fcam"

        cal = read_products(conf.loop.calib_dir, conf, keys=("rm", "cmat", "dmmodes"))
        assert not conf.control.svd_modes  # the control modes are the basis modes: a and rm share coordinates
        a = np.zeros(cal.dmmodes.shape[0])
        a[:2] = 0.5
        a *= AMP / truth.phase_rms(np.tensordot(a, cal.dmmodes, 1))  # AMP rad RMS on the camera's own pupil
        ab = np.tensordot(a, cal.dmmodes, 1).astype(np.float32)
        ctrl = ParamBlock.open(conf.loop.name, "ctrl")
        try:
            with isio.open(dm_channel(conf, 2)) as ch2:
                ch2.write(ab)  # a CACAO tool's static offset, on an ImageStreamIO channel
            wait_for(lambda: truth.phase_rms(mean_isio_map(dm_output(conf), 5, 10)) > 0.95 * AMP, 30, "the aberration on the DM")
            ctrl.set("zero", True)
            ctrl.set("loop", True)
            wait_for(lambda: truth.phase_rms(mean_isio_map(dm_output(conf), 20, 10)) < 0.2 * AMP, 60, "the loop to converge")
            resid = truth.phase_rms(mean_isio_map(dm_output(conf), 300, 60))
            ctrl.set("loop", False)
        finally:
            ctrl.close()
        # the leaky integrator's fixed point on the loop's measured matrices, judged on the camera's own pupil
        r = static_residual(conf.control.gain, conf.control.leak, cal.cmat, cal.rm, a)
        predicted = truth.phase_rms(np.tensordot(r, cal.dmmodes, 1))
        g, lk = conf.control.gain, conf.control.leak
        shown.append(f"static residual on the foreign lantern: {resid:.5f} rad of {AMP} rad ({resid / AMP:.4f}), the leaky "
              f"integrator's {predicted:.5f} rad ({predicted / AMP:.4f}; {(1 - lk) / (1 - lk + g):.4f} with cmat rm = I)")
        assert resid == pytest.approx(predicted, rel=0.10)

        # the refusals, on the live camera
        for ctl, what in (({"covered": [3]}, "found 18 spots where 19"), ({"source": False}, "found 0 spots"),
                          ({"flux_scale": 40.0}, "the camera is saturated")):
            control.write_text(json.dumps(ctl))
            assert json_event(cam, "control", 30, "foreign camera")["control"] == ctl  # frames from now on
            shown.append(_refused(conf, capsys, what).strip())
        with capsys.disabled():
            print("\n".join(shown))
        control.write_text("{}")
