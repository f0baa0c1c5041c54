"""Measured calibration on a running loop: dark, reference and push-pull response matrix.

Each step runs through the loop's own processes (a `LoopSession`) and returns its product; none
writes a stream: the caller pushes the products once the whole acquisition has succeeded, so an
interrupted one leaves the loop's calibration as it was (and the session leaves the probe channel
flat and the parameters restored).

- dark: camsim ``source`` off, the mean of ``dark_frames`` raw frames of ``wfsim``;
- reference: loop open, command zeroed, probe flat, wfsproc ``use_ref`` off, the mean of
  ``ref_frames`` frames of ``wfssig`` (the normalised port fluxes of the flat DM);
- response matrix: loop open and zeroed; for each probe, ``cycles`` times: +a, then -a, each
  after dropping the frames up to ``settle_frames`` past the write, averaging ``average_frames``
  reference-subtracted ``wfssig`` frames (what mvm sees; push-pull cancels the reference anyway).
  Modal bases (Zernike, LWE) are probed mode by mode; Hadamard probes +-a on the actuators of the
  pupil (`rtc.calib.zonal`) and is decoded back to a zonal matrix.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from rtc.calib.progress import progress_bar
from rtc.calib.session import LoopSession
from rtc.config import Section, wfs_signals
from rtc.control.pushpull import response_matrix
from rtc.errors import CalibrationError

__all__ = ["Settings", "measure_dark", "measure_ref", "measure_rm", "open_and_flatten", "check_finite"]


@dataclass(frozen=True)
class Settings:
    """Push-pull settings (from ``conf.calibration``, each overridable by a flag)."""

    amplitude_rad: float
    cycles: int
    settle_frames: int
    average_frames: int

    @classmethod
    def from_conf(cls, conf: Section, **overrides) -> Settings:
        c = conf.calibration
        vals = {"amplitude_rad": c.amplitude_rad, "cycles": c.cycles, "settle_frames": c.settle_frames,
                "average_frames": c.average_frames}
        vals.update({k: v for k, v in overrides.items() if v is not None})
        s = cls(**vals)
        if not (np.isfinite(s.amplitude_rad) and s.amplitude_rad > 0):
            raise CalibrationError(f"probe amplitude {s.amplitude_rad!r} rad must be finite and > 0")
        for name in ("cycles", "average_frames"):
            if getattr(s, name) < 1:
                raise CalibrationError(f"{name} = {getattr(s, name)} must be >= 1")
        if s.settle_frames < 0:
            raise CalibrationError(f"settle_frames = {s.settle_frames} must be >= 0")
        return s

    def frames_per_probe(self, latency: float) -> float:
        """Camera frames one probe takes (push and pull, every cycle), for time estimates."""
        return self.cycles * 2 * (self.settle_frames + self.average_frames + 1 + latency)


def open_and_flatten(s: LoopSession) -> None:
    """Open the loop, zero its command and the probe: the DM holds the flat channel (00) only."""
    s.set("ctrl", "loop", False)
    s.set("ctrl", "zero", True)
    s.flat()


def check_finite(what: str, mean: np.ndarray, nonfinite: int, nframes: int) -> np.ndarray:
    """Refuse an average that took non-finite frames (or is not finite): a faulty camera or wfsproc."""
    if nonfinite or not np.isfinite(mean).all():
        raise CalibrationError(f"{what}: {nonfinite} of {nframes} frames averaged held non-finite values (NaN or inf); "
                               "the camera or wfsproc is faulty: nothing was written or loaded")
    return mean


def measure_dark(s: LoopSession, nframes: int, settle: int) -> np.ndarray:
    """Mean detector frame with the source off, (H, W) float32 ADU; refused if a frame is not finite."""
    if s.conf.camera.simulate:  # else the caller confirmed the source is off (rtc calib dark --source-off-confirmed)
        s.set("camsim", "source", False)
    c = s.camera_frame()
    dark = s.average("wfsim", nframes, after=c + settle).astype(np.float32)
    return check_finite("dark", dark, s.nonfinite["wfsim"], nframes)


def measure_ref(s: LoopSession, nframes: int, settle: int) -> np.ndarray:
    """Mean normalised port fluxes of the flat DM, loop open, (19,) float32; refused if a frame is not finite."""
    open_and_flatten(s)
    s.set("wfsproc", "use_ref", False)
    c = s.flat()
    ref = s.average("wfssig", nframes, after=c + settle).astype(np.float32)
    return check_finite("reference", ref, s.nonfinite["wfssig"], nframes)


def measure_rm(s: LoopSession, probes: np.ndarray, settings: Settings, quiet: bool = False,
               label: str = "response matrix") -> np.ndarray:
    """Push-pull response to each probe surface, (19, nprobes) per unit amplitude of the probe.

    Parameters
    ----------
    probes : ndarray (nprobes, 50, 50), um
        Probe surfaces for unit amplitude (1 rad RMS for the modal bases); each is applied as
        +-``settings.amplitude_rad`` times the surface.
    """
    open_and_flatten(s)
    a = settings.amplitude_rad
    nprobe = probes.shape[0]
    plus = np.zeros((nprobe, settings.cycles, wfs_signals(s.conf)))
    minus = np.zeros_like(plus)
    with progress_bar(label, nprobe, quiet=quiet or not sys.stderr.isatty()) as advance:
        for k in range(nprobe):
            for cyc in range(settings.cycles):
                for sign, rec in ((1.0, plus), (-1.0, minus)):
                    c = s.probe(sign * a * probes[k])
                    rec[k, cyc] = s.average("wfssig", settings.average_frames, after=c + settings.settle_frames)
            advance()
    s.flat()
    return response_matrix(plus, minus, a)

