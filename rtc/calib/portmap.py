"""``rtc calib ports`` on a running loop: acquire, find the ports (`rtc.calib.ports`), write ports.fits, load it.

ports.fits (one calibration product, written atomically with the set, `rtc.calib.products.write_set`):

- primary HDU: the port map (2, H, W) float32 (`PortMap.dense`: plane 0 port number + 1, plane 1
  weight), what ``{loop}_wfsmask`` holds; the header records the camera (CAMERA stream, SHAPE,
  DTYPE, ROI), the search's parameters (NFRAMES, FOOTSIG, DETSIG, MINSNR, LAYOUT, LAYRES), the
  background (BKG, NOISE), the product identity (`rtc.calib.products.identity`) and DATE;
- ``PORTS``: a table, one row per port: ROW, COL (px, full frame), SIGMA (px), FLUX (ADU per frame),
  PEAK (ADU, raw), SNR (per frame);
- ``MASKSTART`` (nports + 1) int64, ``MASKINDEX`` int64 (flat pixel indices of the full frame),
  ``MASKWEIGHT`` float32: the masks as sparse rows (port i: ``START[i]:START[i + 1]``);
- ``BADPIX`` (H, W) uint8: 1 where a pixel is bad (left out of every mask);
- ``MEAN`` (H, W) float32: the averaged frame the ports were found on (for the figure).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rtc.calib import ports as P
from rtc.calib.acquire import open_and_flatten
from rtc.calib.products import Calibration, current, load_into_loop, product_hdu, write_set
from rtc.calib.session import LoopSession
from rtc.config import Section, wfs_signals
from rtc.errors import CalibrationError

__all__ = ["run_ports", "port_hdul", "read_ports", "layout_of", "port_geometry"]


def layout_of(conf: Section) -> np.ndarray | None:
    """The nominal layout of ``optics.lantern.port_layout``: None, the hexagon, or a .npy (ports, 2)."""
    spec = conf.optics.lantern.port_layout
    n = wfs_signals(conf)
    if not spec:
        return None
    if spec == "hex":
        if conf.optics.detector.spectral_channels != 1:
            raise CalibrationError("optics.lantern.port_layout = 'hex' is for undispersed ports "
                                   f"(optics.detector.spectral_channels = {conf.optics.detector.spectral_channels}); "
                                   "give a .npy of every spot's nominal position instead")
        return P.hex_layout(n)
    path = Path(spec) if Path(spec).is_absolute() else Path(conf.root) / spec
    try:
        arr = np.load(path)
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"optics.lantern.port_layout = {spec!r}: cannot read {path} ({exc})") from None
    if arr.shape != (n, 2) or not np.isfinite(arr).all():
        raise CalibrationError(f"optics.lantern.port_layout = {spec!r}: {path} holds shape {arr.shape}; "
                               f"expected ({n}, 2) finite (row, col)")
    return np.asarray(arr, np.float64)


def port_hdul(conf: Section, pm: P.PortMap, mean: np.ndarray, meta: dict):
    """The HDUList of ports.fits (module doc)."""
    from astropy.io import fits

    hdu = product_hdu(conf, "ports", pm.dense(), meta)
    h = hdu.header
    h["CAMERA"] = conf.camera.stream if conf.camera.source == "isio" else f"{conf.loop.name}_wfsim"
    h["SHAPE"] = "x".join(str(v) for v in pm.shape)
    h["ROI"] = ",".join(str(v) for v in pm.roi)
    h["NPORTS"] = pm.nports
    h["FOOTSIG"] = (P.FOOTPRINT_SIGMAS, "mask radius, fitted sigma")
    h["DETSIG"] = (P.DETECT_SIGMAS, "detection threshold, noise sigma")
    h["BKG"] = (pm.background, "ADU, background after the dark")
    h["NOISE"] = (pm.noise, "ADU, noise per pixel of the averaged frame")
    h["LAYOUT"] = conf.optics.lantern.port_layout or "ring-angle"
    if pm.layout_residual_px is not None:
        h["LAYRES"] = (pm.layout_residual_px, "px RMS, layout fit residual")
    cols = [fits.Column(name=n, format="D", array=a) for n, a in
            (("ROW", pm.positions[:, 0]), ("COL", pm.positions[:, 1]), ("SIGMA", pm.sigmas), ("FLUX", pm.fluxes),
             ("PEAK", pm.peaks), ("SNR", pm.snr))]
    return fits.HDUList([hdu, fits.BinTableHDU.from_columns(cols, name="PORTS"),
                         fits.ImageHDU(pm.start, name="MASKSTART"), fits.ImageHDU(pm.index, name="MASKINDEX"),
                         fits.ImageHDU(pm.weight.astype(np.float32), name="MASKWEIGHT"),
                         fits.ImageHDU(pm.bad.astype(np.uint8), name="BADPIX"),
                         fits.ImageHDU(np.asarray(mean, np.float32), name="MEAN")])


def read_ports(path: str | Path) -> tuple[P.PortMap, np.ndarray, dict]:
    """(port map, averaged frame, header) of a ports.fits (checked against a conf by `read_products`)."""
    from astropy.io import fits

    with fits.open(path, memmap=False) as h:
        t = h["PORTS"].data
        hdr = dict(h[0].header)
        shape = tuple(int(v) for v in str(hdr["SHAPE"]).split("x"))
        pm = P.PortMap(np.column_stack([t["ROW"], t["COL"]]).astype(np.float64), np.asarray(t["SIGMA"], np.float64),
                       np.asarray(t["FLUX"], np.float64), np.asarray(t["PEAK"], np.float64),
                       np.asarray(t["SNR"], np.float64), np.asarray(h["MASKSTART"].data, np.int64),
                       np.asarray(h["MASKINDEX"].data, np.int64), np.asarray(h["MASKWEIGHT"].data, np.float64),
                       np.asarray(h["BADPIX"].data, bool), float(hdr["BKG"]), float(hdr["NOISE"]), shape,
                       tuple(int(v) for v in str(hdr["ROI"]).split(",")), hdr.get("LAYRES"))
        mean = np.asarray(h["MEAN"].data, np.float64)
    return pm, mean, hdr


def _loaded_dark(conf: Section) -> np.ndarray | None:
    """The dark the loop runs with, if one was ever loaded."""
    try:
        g, cal = current(conf, keys=("dark",))
    except CalibrationError:
        return None
    return cal.dark if g.ids["dark"] else None


def acquire_stats(conf: Section, nframes: int) -> P.FrameStats:
    """Source on (camsim's, on a simulated bench), loop open and DM flat: the statistics of `nframes` camera frames."""
    with LoopSession(conf) as s:
        if conf.camera.simulate:
            s.set("camsim", "source", True)
        open_and_flatten(s)
        c = s.flat()
        return P.FrameStats.of(s.frames("wfsim", nframes, after=c + conf.calibration.settle_frames),
                               conf.optics.detector.dtype)


def run_ports(conf: Section, folder=None, nframes: int | None = None, load: bool = True,
              min_snr: float = P.MIN_SNR) -> tuple[P.PortMap, np.ndarray, dict]:
    """Measure the port map on the running loop, write ports.fits, load it into ``{loop}_wfsmask``.

    Returns the map, the averaged frame (ADU) and the facts of the measurement."""
    n = int(nframes if nframes is not None else conf.calibration.port_frames)
    if n < 1:
        raise CalibrationError(f"ports: {n} frames; average at least 1")
    t0 = time.monotonic()
    layout = layout_of(conf)
    dark = _loaded_dark(conf)
    stats = acquire_stats(conf, n)
    t1 = time.monotonic()
    pm = P.find_ports(stats, wfs_signals(conf), dark=dark, roi=conf.camera.roi or None, layout=layout, min_snr=min_snr)
    meta = {"kind": "measured", "nframes": n, "minsnr": min_snr, "dtype": str(stats.dtype), "darksub": dark is not None,
            "seconds": round(time.monotonic() - t0, 3), "acqsec": round(t1 - t0, 3)}
    out = Path(folder) if folder is not None else Path(conf.loop.calib_dir)
    write_set(out, {"ports.fits": port_hdul(conf, pm, stats.mean, meta)})
    if load:
        load_into_loop(conf, Calibration(ports=pm.dense(), meta={"kind": "measured"}))
    meta["folder"] = str(out)
    return pm, stats.mean, meta


def port_geometry(conf: Section):
    """What a viewer draws and measures the ports with: (positions (n, 2), footprint radii (n,) px,
    `rtc.frame.wfs.Photometry`, where from): the measured map of ``{calib_dir}/ports.fits`` if there
    is one for this conf, else the detector geometry's spots (`rtc.optics.detector`; numpy only)."""
    from rtc.calib.products import read_products
    from rtc.frame.wfs import Photometry, Spots

    path = Path(conf.loop.calib_dir) / "ports.fits"
    if path.is_file():
        try:
            read_products(path.parent, conf, keys=("ports",))  # made for this conf, or refused
            pm, _, _ = read_ports(path)
            return (pm.positions, P.FOOTPRINT_SIGMAS * pm.sigmas,
                    Photometry.from_spots(Spots(pm.start, pm.index, pm.weight), pm.shape), f"measured ({path})")
        except (CalibrationError, OSError, KeyError, ValueError):
            pass
    from rtc.optics.detector import spot_masks, spot_positions

    pos = spot_positions(conf)
    return (pos, np.full(len(pos), 2.5 * float(conf.optics.detector.spot_sigma_px)), Photometry(spot_masks(conf)),
            "the detector geometry (no ports.fits)")
