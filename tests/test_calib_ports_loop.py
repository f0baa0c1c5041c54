"""`rtc calib ports` on the simulated bench: the model's own spots found on camsim's frames, and the loop
closed on the measured masks (real processes, real shared memory)."""

from pathlib import Path

import numpy as np
import pytest
from isio_tools import milk  # noqa: F401 - fixture
from looptools import make_conf, running_loop, wait_for
from test_calib_loop import _residual_fraction as residual_fraction

import streams
from rtc import cli, config, edges, optics
from rtc.calib.portmap import read_ports
from rtc.calib.products import current
from rtc.params import ParamBlock
from rtc.runtime import runctl
from rtc.runtime.proc import dm_output, stream_name

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(600)]

SHORT = {"calibration.dark_frames": 200, "calibration.ref_frames": 200, "calibration.cycles": 2,
         "calibration.average_frames": 10, "calibration.settle_frames": 5, "calibration.port_frames": 200}


def test_the_model_s_spots_are_found_and_the_loop_closes_on_the_measured_masks(tmp_path, capsys):
    conf = make_conf(tmp_path, overrides=SHORT)
    with running_loop(tmp_path, conf=conf):
        assert cli.main(["calib", "all", "--ports", "--conf", str(conf.path), "--quiet"]) == 0
        out = capsys.readouterr().out
        assert "ports: 19 found" in out and "loaded into" in out, out
        pm, _, hdr = read_ports(f"{conf.loop.calib_dir}/ports.fits")
        truth = optics.spot_positions(conf)
        err = np.hypot(*(pm.positions - truth).T)  # the default order (ring, then angle) is the model's
        print(f"ports on the simulated bench against the model's: max {err.max():.4f} px, "
              f"RMS {np.sqrt((err ** 2).mean()):.4f} px; sigma {pm.sigmas.mean():.3f} px "
              f"(model {conf.optics.detector.spot_sigma_px}); {out.splitlines()[1]}")
        assert err.max() < 0.05
        assert np.abs(pm.sigmas - conf.optics.detector.spot_sigma_px).max() < 0.05
        g, cal = current(conf, keys=("ports",))
        assert g.ids["ports"] and cal.ports.shape == (2, *conf.optics.detector.shape)
        wait_for(lambda: "took" in (p := (Path(conf.loop.run_dir) / "logs" / "wfsproc.out")).read_text()
                 and "ports" in p.read_text(), 10, "wfsproc to take the measured masks")
        model = optics.load_model(conf)
        dm, ctrl = streams.open(dm_output(conf)), ParamBlock.open(conf.loop.name, "ctrl")
        try:
            frac = residual_fraction(conf, model, dm, ctrl)
        finally:
            dm.close()
            ctrl.close()
        expected = (1 - conf.control.leak) / (1 - conf.control.leak + conf.control.gain)
        print(f"closed on the measured masks: residual fraction {frac:.4f}, the integrator's {expected:.4f}")
        assert frac == pytest.approx(expected, abs=0.02)
        with streams.open(stream_name(conf, "wfsmask")) as s:
            assert s.read().data.shape == (2, *conf.optics.detector.shape)


def test_the_measured_calibration_runs_on_an_imagestreamio_camera(milk, tmp_path, capsys):
    conf = make_conf(tmp_path, base=config.PROJECT_ROOT / "conf" / "cacao.yaml", overrides=SHORT)
    assert edges.camera_isio(conf) and edges.runs_camsim(conf)
    with running_loop(tmp_path, procs=tuple(p for p in runctl.loop_procs(conf) if p != "gateway"), conf=conf):
        assert cli.main(["calib", "all", "--ports", "--conf", str(conf.path), "--quiet"]) == 0
        out = capsys.readouterr().out
        assert "ports: 19 found" in out and f"calibration of loop {conf.loop.name} done" in out, out
        pm, _, hdr = read_ports(f"{conf.loop.calib_dir}/ports.fits")
        assert hdr["CAMERA"] == conf.camera.stream and hdr["DTYPE"] == "uint16"
        assert np.hypot(*(pm.positions - optics.spot_positions(conf)).T).max() < 0.05
