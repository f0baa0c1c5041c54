"""Calibration products as FITS files, and putting them into a running loop.

A calibration folder holds one FITS file per product, each with a header that records what it was
made for::

    dark.fits      (H, W) float32      wfsdark
    ref.fits       (19,) float32       wfsref
    rm.fits        (19, nbasis)        response matrix, d(signal)/d(mode amplitude, rad)
    cmat.fits      (nmodes, 19)        control matrix -> cmat stream
    dmmodes.fits   (nmodes, 50, 50)    control modes as DM shapes, um -> dmmodes stream
    sv.fits        (nbasis,)           singular values of rm

Headers: CONFHASH (`rtc.config.section_hash(conf, "optics")`), LOOP, BASIS, NBASIS, AMPLRAD,
KIND (synthetic | measured), DATE. `load_into_loop` checks every file against the running loop's
conf (shapes, hash) before it writes any stream, so a bad folder changes nothing.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtc.config import Section, controlled_modes, section_hash
from rtc.errors import CalibrationError

__all__ = ["Calibration", "write_products", "read_products", "load_into_loop", "expected_shapes"]

NPORTS = 19
FILES = {"dark": "dark.fits", "ref": "ref.fits", "rm": "rm.fits", "cmat": "cmat.fits",
         "dmmodes": "dmmodes.fits", "sv": "sv.fits"}
STREAMS = {"dark": "wfsdark", "ref": "wfsref", "cmat": "cmat", "dmmodes": "dmmodes"}


@dataclass
class Calibration:
    """A set of calibration products (any may be None) and the header facts they share."""

    dark: np.ndarray | None = None
    ref: np.ndarray | None = None
    rm: np.ndarray | None = None
    cmat: np.ndarray | None = None
    dmmodes: np.ndarray | None = None
    sv: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


def expected_shapes(conf: Section) -> dict[str, tuple]:
    """The shape each stream-bound product must have for this conf."""
    n = controlled_modes(conf)
    a = conf.optics.dm.actuators
    return {
        "dark": tuple(conf.optics.detector.shape),
        "ref": (NPORTS,),
        "cmat": (n, NPORTS),
        "dmmodes": (n, a, a),
    }


def write_products(conf: Section, cal: Calibration, folder: str | Path | None = None) -> Path:
    """Write every product present in `cal` as FITS under `folder` (default the conf's calib_dir)."""
    from astropy.io import fits

    out = Path(folder) if folder is not None else Path(conf.loop.calib_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "CONFHASH": section_hash(conf, "optics"),
        "LOOP": conf.loop.name,
        "DATE": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **{k.upper()[:8]: v for k, v in cal.meta.items()},
    }
    for key, fname in FILES.items():
        arr = getattr(cal, key)
        if arr is None:
            continue
        hdu = fits.PrimaryHDU(np.asarray(arr, np.float32))
        for k, v in meta.items():
            hdu.header[k] = v
        hdu.header["PRODUCT"] = key
        tmp = out / (fname + ".tmp")
        hdu.writeto(tmp, overwrite=True)
        tmp.replace(out / fname)  # a reader never finds half a file
    return out


def read_products(folder: str | Path, conf: Section, keys=("dark", "ref", "cmat", "dmmodes")) -> Calibration:
    """Read and check products for this conf; raise CalibrationError naming the file and the problem."""
    from astropy.io import fits

    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: no such calibration folder")
    want = expected_shapes(conf)
    h = section_hash(conf, "optics")
    cal = Calibration()
    found = False
    for key in keys:
        path = folder / FILES[key]
        if not path.exists():
            continue
        found = True
        try:
            with fits.open(path, memmap=False) as hdul:
                data = np.asarray(hdul[0].data, np.float32)
                header = dict(hdul[0].header)
        except Exception as exc:  # astropy raises OSError, ValueError, TypeError on corrupt files
            raise CalibrationError(f"{path}: not a readable FITS file ({exc})") from None
        if header.get("CONFHASH") != h:
            raise CalibrationError(
                f"{path}: made for another conf (CONFHASH {header.get('CONFHASH')!r}, this conf is {h!r}); "
                "recalibrate with scripts/calibrate.sh or load a folder made for this conf"
            )
        if key in want and data.shape != want[key]:
            raise CalibrationError(f"{path}: shape {data.shape} does not fit this loop; expected {want[key]}")
        if not np.isfinite(data).all():
            raise CalibrationError(f"{path}: holds non-finite values")
        setattr(cal, key, data)
        cal.meta.setdefault("files", []).append(str(path))
    if not found:
        raise CalibrationError(f"{folder}: none of {', '.join(FILES[k] for k in keys)} found")
    return cal


def load_into_loop(conf: Section, cal: Calibration) -> list[str]:
    """Write the stream-bound products of `cal` to the loop's streams; return the streams written.

    Every product is checked first (shape, finite); only then is anything written, so a bad
    product leaves the loop's current calibration in place.
    """
    import streams

    want = expected_shapes(conf)
    todo = []
    for key, short in STREAMS.items():
        arr = getattr(cal, key)
        if arr is None:
            continue
        arr = np.ascontiguousarray(arr, np.float32)
        if arr.shape != want[key]:
            raise CalibrationError(f"{key}: shape {arr.shape} does not fit loop {conf.loop.name}; expected {want[key]}")
        if not np.isfinite(arr).all():
            raise CalibrationError(f"{key}: holds non-finite values; nothing was loaded")
        todo.append((f"{conf.loop.name}_{short}", arr))
    written = []
    for name, arr in todo:
        try:
            s = streams.open(name, shape=arr.shape, dtype=np.float32)
        except streams.StreamNotFoundError:
            s = streams.create(name, arr.shape, np.float32)
        s.write(arr)
        s.close()
        written.append(name)
    return written
