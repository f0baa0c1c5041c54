"""What the experiments share: driving the running loop, recording it, projecting DM maps, output.

An experiment runs beside a running loop (``scripts/start.sh CONF``): it loads a calibration into
the loop, writes DM channels, sets ctrl's parameters, records streams at full rate, and writes
its numbers (``result.json``) and figure (``NAME.png``) under ``{run_dir}/exp/NAME/``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import streams
from rtc.config import Section
from rtc.errors import RTCError
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import dm_channel, dm_output, stream_name

__all__ = ["ExperimentError", "out_dir", "write_result", "Loop", "regular_series", "project",
           "load_calibration", "zero_channel", "expected_fraction"]


class ExperimentError(RTCError):
    """An experiment cannot run (no loop, bad argument) or its run went wrong."""


def out_dir(conf: Section, name: str) -> Path:
    """``{run_dir}/exp/{name}/``, created."""
    d = Path(conf.loop.run_dir) / "exp" / name
    d.mkdir(parents=True, exist_ok=True)
    return d


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_result(conf: Section, name: str, result: dict) -> Path:
    """Write ``result`` as JSON (NaN -> null) to ``{run_dir}/exp/{name}/result.json``; return the path."""
    path = out_dir(conf, name) / "result.json"
    path.write_text(json.dumps(_plain(result), indent=1))
    return path


def expected_fraction(gain: float, leak: float) -> float:
    """The leaky integrator's static correction fraction g / (1 - l + g) (Lin et al., appendix B)."""
    return gain / (1.0 - leak + gain)


def zero_channel(conf: Section, channel: int) -> None:
    """Write a flat surface to a DM channel (created if missing)."""
    from rtc.control.inject import write_channel

    a = conf.optics.dm.actuators
    write_channel(conf, channel, np.zeros((a, a), np.float32))


def load_calibration(conf: Section, model, source: str = "auto"):
    """Load a calibration into the running loop and return it.

    Parameters
    ----------
    source : str
        ``"synthetic"``: the model's Jacobian (rtc.calib.synthetic); a folder path: FITS products
        made for this conf (e.g. a measured ``rtc calib rm/cm``); ``"auto"``: the conf's
        ``calib_dir`` if it holds a control matrix for this loop, else synthetic; ``"measured"``:
        measure dark, reference, response and control matrix on the loop now (rtc.calib.measured,
        the conf's calibration section), written to ``calib_dir``.
    """
    from rtc.calib.products import load_into_loop, read_products
    from rtc.calib.synthetic import synthetic_calibration

    if source == "auto":
        folder = Path(conf.loop.calib_dir)
        source = str(folder) if (folder / "cmat.fits").exists() else "synthetic"
    if source == "synthetic":
        cal = synthetic_calibration(conf, model)
    elif source == "measured":
        from rtc.calib import acquire, measured

        measured.run_dark(conf)
        measured.run_ref(conf)
        measured.run_rm(conf, acquire.Settings.from_conf(conf), model=model, quiet=True)
        cal = measured.run_cm(conf, model=model, load=False)
        cal.rm = measured.read_rm(conf)[0]
        cal.meta["kind"] = "measured"
    else:
        cal = read_products(source, conf, keys=("dark", "ref", "rm", "cmat", "dmmodes", "sv"))
        if cal.cmat is None or cal.dmmodes is None:
            raise ExperimentError(f"{source}: needs cmat.fits and dmmodes.fits for loop {conf.loop.name}")
        cal.meta.setdefault("kind", "measured")
    load_into_loop(conf, cal)
    cal.meta["source"] = source
    return cal


class Loop:
    """Handles on a running loop: ctrl's parameters and status, the DM streams."""

    def __init__(self, conf: Section):
        self.conf = conf
        try:
            self.ctrl = ParamBlock.open(conf.loop.name, "ctrl")
            self.ctrl_status = StatusBlock.open(conf.loop.name, "ctrl")
            self.cam = ParamBlock.open(conf.loop.name, "camsim")
        except Exception as exc:
            raise ExperimentError(f"loop {conf.loop.name} is not running ({exc}); "
                                  f"start it with scripts/start.sh {getattr(conf, 'path', 'CONF')}") from None
        self.loop_ch = streams.open(dm_channel(conf, 1))
        self.dm = streams.open(dm_output(conf))
        self.rate_hz = float(self.cam.get("rate_hz"))

    def frames(self, n: float) -> None:
        """Sleep for ``n`` frames of the camera (wall-clock time at the camera's rate)."""
        time.sleep(n / self.rate_hz)

    def close_loop(self, gain: float | None = None, leak: float | None = None, zero: bool = True) -> None:
        """Set gain/leak (if given), zero the command (if asked), close the loop."""
        if gain is not None:
            self.ctrl.set("gain", float(gain))
        if leak is not None:
            self.ctrl.set("leak", float(leak))
        if zero:
            self.ctrl.set("zero", True)
        self.ctrl.set("loop", True)

    def open_loop(self, zero: bool = True) -> None:
        self.ctrl.set("loop", False)
        if zero:
            self.ctrl.set("zero", True)

    def is_closed(self) -> bool:
        return bool(self.ctrl.get("loop"))

    def watchdog_trips(self) -> int:
        return int(self.ctrl_status.snapshot().get("watchdog_trips", 0) or 0)

    def correction(self) -> np.ndarray:
        """The loop's current DM map (channel 01), um."""
        return self.loop_ch.read().data

    def close(self) -> None:
        for h in (self.ctrl, self.ctrl_status, self.cam, self.loop_ch, self.dm):
            try:
                h.close()
            except Exception:
                pass


def project(surface: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Least-squares modal coefficients (rad RMS) of a DM surface on basis shapes, over the actuators.

    Parameters
    ----------
    surface : ndarray (50, 50), um
    basis : ndarray (n, 50, 50), um per rad RMS
    """
    b = np.asarray(basis, np.float64).reshape(len(basis), -1)
    coef, *_ = np.linalg.lstsq(b.T, np.asarray(surface, np.float64).ravel(), rcond=None)
    return coef


def regular_series(rec) -> tuple[np.ndarray, int]:
    """A `rtc.ops.record.Recording` on a regular frame grid, and the number of frames filled in.

    Gaps (frames the recorder could not take, ``diff(cnt) > 1``) are filled by linear
    interpolation along the stream's frame counter, so a Welch PSD sees a regular series.
    """
    cnt = np.asarray(rec.cnt, np.int64)
    d = np.asarray(rec.data, np.float64).reshape(len(cnt), -1)
    grid = np.arange(cnt[0], cnt[-1] + 1)
    if len(grid) == len(cnt):
        return d, 0
    out = np.stack([np.interp(grid, cnt, d[:, j]) for j in range(d.shape[1])], axis=1)
    return out, int(len(grid) - len(cnt))
