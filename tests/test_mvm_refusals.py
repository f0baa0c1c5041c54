"""mvm's refusals read from the conf alone (in-process, no loop): the nonlinear reconstructor on a band camera."""

from __future__ import annotations

from looptools import make_conf

from processes.mvm import nonlinear_refused
from rtc import config


def test_the_nonlinear_reconstructor_is_refused_on_the_band_camera_naming_the_keys(tmp_path):
    band = make_conf(tmp_path, base=config.PROJECT_ROOT / "conf" / "band.yaml")
    why = nonlinear_refused(band)
    assert why is not None
    assert "optics.camera is 'band'" in why and "reconstructor = 0" in why and "optics.camera: mono" in why
    assert nonlinear_refused(make_conf(tmp_path)) is None  # conf/plwfs.yaml: the mono camera, no SVD modes
