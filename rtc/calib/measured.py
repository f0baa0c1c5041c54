"""The measured calibration, step by step: each step acquires, writes its FITS, then loads it.

    dark  -> dark.fits -> {loop}_wfsdark
    ref   -> ref.fits  -> {loop}_wfsref
    rm    -> rm.fits (and rmzonal.fits for a Hadamard basis); no stream
    cm    -> cmat.fits, dmmodes.fits, sv.fits -> {loop}_cmat, {loop}_dmmodes

A step writes its streams only after its acquisition succeeded, so an interrupted step leaves the
loop's calibration in force. The response matrix is always stored for the conf's control basis
(``control.basis``, ``control.nmodes``), per rad RMS of each mode; the control matrix follows
from it with `rtc.calib.synthetic.control_from_rm` (Tikhonov, or SVD control modes).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rtc.calib import acquire
from rtc.calib.products import Calibration, load_into_loop, product_hdu, read_products, write_products
from rtc.calib.session import LoopSession
from rtc.calib.synthetic import control_from_rm
from rtc.calib.zonal import HadamardPlan
from rtc.config import Section, wfs_signals
from rtc.errors import CalibrationError

__all__ = ["run_dark", "run_ref", "run_rm", "run_cm", "basis_modes", "read_rm"]


def _folder(conf: Section, folder) -> Path:
    return Path(folder) if folder is not None else Path(conf.loop.calib_dir)


def _nframes(value, default: int, what: str) -> int:
    if value is None:
        return int(default)
    if value < 1:
        raise CalibrationError(f"{what}: {value} frames; average at least 1")
    return int(value)


def basis_modes(conf: Section, model) -> np.ndarray:
    """The conf's control basis as DM surfaces, (nmodes, 50, 50) um per rad RMS."""
    from rtc import optics

    return optics.modes.basis(model, conf.control.basis, conf.control.nmodes).astype(np.float32)


def run_dark(conf: Section, folder=None, nframes: int | None = None, load: bool = True) -> Calibration:
    """Measure the dark, write dark.fits, load it into ``{loop}_wfsdark``."""
    return _averaged(conf, "dark", "dark", conf.calibration.dark_frames, acquire.measure_dark, folder, nframes, load)


def run_ref(conf: Section, folder=None, nframes: int | None = None, load: bool = True) -> Calibration:
    """Measure the reference (flat DM, loop open), write ref.fits, load it into ``{loop}_wfsref``."""
    return _averaged(conf, "ref", "reference", conf.calibration.ref_frames, acquire.measure_ref, folder, nframes, load)


def _averaged(conf: Section, field: str, what: str, default_frames: int, measure, folder, nframes, load) -> Calibration:
    """One product averaged over frames (`measure(session, n, settle)`), as `field` of a Calibration:
    written, and loaded into the loop if `load`."""
    n = _nframes(nframes, default_frames, what)
    t0 = time.monotonic()
    with LoopSession(conf) as s:
        f0 = s.camera_frame()
        value = measure(s, n, conf.calibration.settle_frames)
        frames = s.camera_frame() - f0
    cal = Calibration(**{field: value}, meta={"kind": "measured", "nframes": n,
                                              "seconds": round(time.monotonic() - t0, 3), "frames": frames})
    write_products(conf, cal, _folder(conf, folder))
    if load:
        load_into_loop(conf, cal)
    return cal


def run_rm(conf: Section, settings: acquire.Settings, folder=None, model=None, quiet: bool = False) -> Calibration:
    """Measure the response matrix of the conf's basis by push-pull; write rm.fits (and sv.fits).

    A Hadamard basis is probed with Hadamard patterns on the pupil's actuators, decoded to a
    zonal matrix (rmzonal.fits, with the actuator indices in an extension), then projected on
    the basis.
    """
    from rtc import optics

    model = model if model is not None else optics.load_model(conf)
    modes = basis_modes(conf, model)
    basis = conf.control.basis
    t0 = time.monotonic()
    plan = None
    with LoopSession(conf) as s:
        f0 = s.camera_frame()
        if basis == "hadamard":
            plan = HadamardPlan(model)
            rm_probes = acquire.measure_rm(s, plan.surfaces(), settings, quiet,
                                           label=f"Hadamard {plan.nprobes} probes")
        else:
            rm = acquire.measure_rm(s, modes, settings, quiet, label=f"{basis} {modes.shape[0]} modes")
        frames = s.camera_frame() - f0
    if plan is not None:
        zonal = plan.zonal(rm_probes)
        rm = plan.basis_rm(zonal, modes)
    seconds = time.monotonic() - t0
    meta = {"kind": "measured", "basis": basis, "nbasis": int(modes.shape[0]), "amplrad": settings.amplitude_rad,
            "cycles": settings.cycles, "settle": settings.settle_frames, "avgframe": settings.average_frames,
            "seconds": round(seconds, 3), "frames": frames}
    cal = Calibration(rm=rm.astype(np.float32), sv=np.linalg.svd(rm, compute_uv=False).astype(np.float32),
                      meta=meta)
    extra = {"rmzonal.fits": _zonal_hdul(conf, zonal, plan, meta)} if plan is not None else None
    write_products(conf, cal, _folder(conf, folder), extra=extra)
    return cal


def _zonal_hdul(conf: Section, zonal: np.ndarray, plan: HadamardPlan, meta: dict):
    """rmzonal.fits: the zonal response per um, with the probed actuators' indices in an extension."""
    from astropy.io import fits

    hdu = product_hdu(conf, "rmzonal", np.ascontiguousarray(zonal, np.float32), meta)
    hdu.header["BUNIT"] = "signal/um"
    return fits.HDUList([hdu, fits.ImageHDU(plan.actuators.astype(np.int32), name="ACTUATORS")])


def read_rm(conf: Section, folder=None) -> tuple[np.ndarray, dict]:
    """The response matrix of a calibration folder, checked against the conf; (rm, header)."""
    from astropy.io import fits

    folder = _folder(conf, folder)
    cal = read_products(folder, conf, keys=("rm",))  # CalibrationError if missing, another conf or basis
    path = folder / "rm.fits"
    want = (wfs_signals(conf), conf.control.nmodes)
    if cal.rm.shape != want:
        raise CalibrationError(f"{path}: response matrix of shape {cal.rm.shape}; this conf controls "
                               f"{conf.control.basis!r} {conf.control.nmodes} modes, shape {want}: "
                               "measure it again with rtc calib rm")
    return cal.rm, dict(fits.getheader(path))


def run_cm(conf: Section, folder=None, model=None, load: bool = True) -> Calibration:
    """Control matrix and control modes from rm.fits; write cmat/dmmodes/sv.fits, load into the loop."""
    from rtc import optics

    rm, header = read_rm(conf, folder)
    model = model if model is not None else optics.load_model(conf)
    modes = basis_modes(conf, model)
    cmat, dmmodes, sv = control_from_rm(conf, rm.astype(np.float64), modes)
    c = conf.control
    meta = {"kind": header["KIND"], "basis": c.basis, "nbasis": c.nmodes,
            "nmodes": int(np.asarray(cmat).shape[0]), "svdmodes": c.svd_modes, "reg": c.regularisation,
            "amplrad": header.get("AMPLRAD", 0.0), "rmdate": header.get("DATE", "")}
    cal = Calibration(cmat=np.asarray(cmat, np.float32), dmmodes=np.asarray(dmmodes, np.float32),
                      sv=np.asarray(sv, np.float32), meta=meta)
    write_products(conf, cal, _folder(conf, folder))
    if load:
        load_into_loop(conf, cal)
    return cal
