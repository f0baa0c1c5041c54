"""What the experiments share: driving the running loop, recording it, projecting DM maps, output.

An experiment runs beside a running loop (``scripts/start.sh CONF``): it loads a calibration into
the loop (measured by default, refused if there is none; synthetic only when asked, and then
labelled so in its JSON and on its figure), writes DM channels, sets ctrl's parameters, records streams at full rate, and writes
its numbers (``result.json``) and figure (``NAME.png``) under ``{run_dir}/exp/NAME/``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import streams
from rtc import edges
from rtc.config import Section
from rtc.errors import RTCError
from rtc.params import ParamBlock, StatusBlock
from rtc.runtime.proc import dm_channel, dm_output

__all__ = ["ExperimentError", "exposure_samples", "out_dir", "write_result", "Loop", "regular_series", "project",
           "load_calibration", "calibration_fields", "save_figure", "add_calib_option", "zero_channel",
           "expected_fraction", "CALIB_DEFAULT", "cli_parser", "publish"]


class ExperimentError(RTCError):
    """An experiment cannot run (no loop, bad argument) or its run went wrong."""


def exposure_samples(conf: Section) -> int:
    """DM samples camsim integrates per frame: ``optics.exposure_samples`` on the band camera, 1 on the mono one."""
    return int(conf.optics.exposure_samples) if conf.optics.camera == "band" else 1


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
    if result.get("calibration_label"):
        print(f"{name}: {result['calibration_label']}", flush=True)
    return path


def cli_parser(name: str, doc: str, quick: str | None = None, conf: str | None = None):
    """The parser of ``rtc exp {name}`` (description: the first line of `doc`): ``--conf`` (default
    `conf`, else the default conf) and, when `quick` is its help, ``--quick``."""
    import argparse

    from rtc import config

    ap = argparse.ArgumentParser(prog=f"rtc exp {name}", description=doc.splitlines()[0])
    ap.add_argument("--conf", default=conf or str(config.DEFAULT_CONF))
    if quick:
        ap.add_argument("--quick", action="store_true", help=quick)
    return ap


def publish(conf: Section, name: str, result: dict, plot, lines=(), figure: str | None = None) -> Path:
    """Write `result` (``exp/{name}/result.json``) and its figure (`plot(result, path)`, ``{figure}``,
    default ``{name}.png``), print `lines` and where both went; return the result's path."""
    path = write_result(conf, name, result)
    fig = path.parent / (figure or f"{name}.png")
    plot(result, fig)
    for line in lines:
        print(line)
    print(f"numbers in {path}, figure in {fig}")
    return path


def expected_fraction(gain: float, leak: float) -> float:
    """The leaky integrator's static correction fraction g / (1 - l + g) (Lin et al., appendix B)."""
    return gain / (1.0 - leak + gain)


def zero_channel(conf: Section, channel: int) -> None:
    """Write a flat surface to a DM channel (created if missing)."""
    from rtc.control.inject import write_channel

    a = conf.optics.dm.actuators
    write_channel(conf, channel, np.zeros((a, a), np.float32))


CALIB_DEFAULT = "stored"
CALIB_HELP = ("stored (default): the measured calibration in the conf's calib_dir, refused if there is none | "
              "measured: measure one on the loop now (rtc calib all) | synthetic: the optical model's Jacobian, "
              "the run labelled synthetic | DIR: a calibration folder (labelled with its kind)")


def add_calib_option(ap) -> None:
    """The ``--calib`` option every experiment takes (`load_calibration`)."""
    ap.add_argument("--calib", default=CALIB_DEFAULT, help=CALIB_HELP)


def _no_measured(conf: Section, folder: Path, why: str) -> ExperimentError:
    path = getattr(conf, "path", "CONF")
    return ExperimentError(
        f"no measured calibration for loop {conf.loop.name} in {folder} ({why}); measure one with "
        f"`rtc calib all --conf {path}` (or run the experiment with --calib measured to measure it now), "
        "or run it on the model with --calib synthetic (the results are then labelled synthetic)")


def load_calibration(conf: Section, model, source: str = CALIB_DEFAULT, need=("cmat", "dmmodes")):
    """Load a calibration into the running loop (one generation) and return it, labelled.

    Parameters
    ----------
    source : str
        ``"stored"``: the measured products in the conf's ``calib_dir`` (refused, with what to do,
        if there are none, if they do not fit the loop or if they are synthetic); ``"measured"``:
        measure dark, reference, response and control matrix on the loop now (rtc.calib.measured,
        the conf's calibration section), into ``calib_dir``; ``"synthetic"``: the model's Jacobian
        (rtc.calib.synthetic); a folder path: its products, with their kind.
    need : products the experiment uses (refused if the calibration lacks one).

    ``cal.meta`` then has ``kind`` (measured | synthetic, the control matrix's), ``source`` and
    ``label``; `calibration_fields` gives what goes in the JSON, `save_figure` puts the label on the figure.
    """
    from rtc.calib.products import load_into_loop, read_products
    from rtc.calib.synthetic import synthetic_calibration
    from rtc.errors import CalibrationError

    keys = ("dark", "ref", "rm", "cmat", "dmmodes", "sv")
    if source == "synthetic":
        cal = synthetic_calibration(conf, model)
        cal.meta["source"] = "the optical model's Jacobian"
    elif source == "measured":
        from rtc.calib import acquire, measured

        measured.run_dark(conf)
        measured.run_ref(conf)
        measured.run_rm(conf, acquire.Settings.from_conf(conf), model=model, quiet=True)
        measured.run_cm(conf, model=model, load=False)
        cal = read_products(conf.loop.calib_dir, conf, keys=keys)
        cal.meta["source"] = f"measured now into {conf.loop.calib_dir}"
    else:
        folder = Path(conf.loop.calib_dir if source == CALIB_DEFAULT else source)
        try:
            cal = read_products(folder, conf, keys=keys)
        except CalibrationError as exc:
            if source == CALIB_DEFAULT:
                raise _no_measured(conf, folder, str(exc)) from None
            raise
        if source == CALIB_DEFAULT and cal.meta["kind"] != "measured":
            raise _no_measured(conf, folder, f"its control matrix is {cal.meta['kind']}")
        cal.meta["source"] = str(folder)
    missing = [k for k in need if getattr(cal, k) is None]
    if missing:
        raise ExperimentError(f"calibration {cal.meta['source']}: no {', '.join(k + '.fits' for k in missing)} for "
                              f"loop {conf.loop.name}; this experiment needs it")
    load_into_loop(conf, cal)
    kinds = set(cal.meta.get("kinds", {}).values()) - {cal.meta["kind"]}
    cal.meta["label"] = (f"{cal.meta['kind'].upper()} calibration: {cal.meta['source']}"
                         + (f" ({cal.meta.get('date')})" if cal.meta.get("date") else "")
                         + (f"; some products {', '.join(sorted(kinds))}" if kinds else ""))
    return cal


def calibration_fields(cal) -> dict:
    """What an experiment's JSON says of its calibration: kind (measured | synthetic), where from, when, generation."""
    return {"calibration": cal.meta["kind"], "calibration_source": cal.meta.get("source"),
            "calibration_date": cal.meta.get("date"), "calibration_kinds": cal.meta.get("kinds"),
            "calibration_generation": cal.meta.get("generation"), "calibration_label": cal.meta.get("label")}


def close_figure(fig, path) -> None:
    """Lay out, save (110 dpi) and close a model-scan experiment's figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_figure(fig, path, res: dict, **kw) -> None:
    """Save an experiment's figure with its calibration written on it (in red when synthetic)."""
    label = res.get("calibration_label") or f"calibration: {res.get('calibration', 'not used')}"
    synthetic = res.get("calibration") == "synthetic"
    fig.text(0.995, 0.005, label + (" (model, not a measurement)" if synthetic else ""), ha="right", va="bottom",
             fontsize=7, color="red" if synthetic else "0.35")
    fig.savefig(path, **{"dpi": 110, **kw})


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
        # the loop's rate, and where from: an ImageStreamIO camera's keywords, else camsim's parameter
        self.rate_hz, self.rate_from = edges.loop_rate(conf, fallback=(float(self.cam.get("rate_hz")),
                                                                       "camsim parameter rate_hz"))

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
