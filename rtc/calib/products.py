"""Calibration products as FITS files, checked against the loop, written as one set, loaded as one generation.

A calibration folder holds one FITS file per product, each with a header that records what it was
made for::

    dark.fits      (H, W) float32      wfsdark
    ref.fits       (19,) float32       wfsref
    rm.fits        (19, nbasis)        response matrix, d(signal)/d(mode amplitude, rad)
    cmat.fits      (nmodes, 19)        control matrix -> cmat stream
    dmmodes.fits   (nmodes, 50, 50)    control modes as DM shapes, um -> dmmodes stream
    sv.fits        (nbasis,)           singular values of rm
    ports.fits     (2, H, W) float32   the measured port map (rtc.calib.ports) -> wfsmask

**Headers, and what a load checks** (`identity`): every product carries CONFHASH (hash of the
conf's optics section), LOOP (loop name) and KIND (``measured`` | ``synthetic``); the products of
the basis (rm, sv, rmzonal) add BASIS and NBASIS (``control.basis``, ``control.nmodes``); the
control products (cmat, dmmodes) add SVDMODES, NMODES (the modes controlled) and CTLHASH (hash of
the control keys that make the control matrix: basis, nmodes, svd_modes, regularisation; gain,
leak and the watchdog are left out, they do not change the products). `read_products` refuses a
product whose header differs from the running conf in any of them, naming the folder, the product,
the field, the value found and the value expected; a non-finite value is refused when a product is
written and when it is read.

**A set is written atomically** (`write_products`): the new folder is built beside the old one
(the products not replaced are hard links to the old files, never rewritten in place), every file
and the folder are fsynced, then the new folder takes the old one's name in one step
(``renameat2(RENAME_EXCHANGE)``, `rtc.durable.swap_dir`), the parent is fsynced and the old set
removed. A writer killed at any moment leaves the old set or the new one under the name, never a
mix; what a killed writer left beside it (``.NAME.new-PID-*``) is removed by the next writer.
Writers of one folder are serialised by a lock file beside it (``.NAME.lock``). A reader opens the
files through one handle on the folder, so it reads one set even while a new one is swapped in.

**A load is one generation** (`load_into_loop`): the products are written to their streams
(``{loop}_wfsdark``, ``_wfsref``, ``_cmat``, ``_dmmodes``), then ``{loop}_calgen`` (int64,
`CALGEN_WORDS`) is written once: the generation number, the modes, the kind, the time, and the
frame counter and segment id of each product stream as this generation left them. Readers take a
new calibration when calgen moves, never when a product stream moves (`Follower`, `current`), so a
loop never runs a new control matrix with old control modes, and a re-created product stream
(a new segment id) is re-attached rather than silently ignored.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from rtc.config import Section, controlled_modes, section_hash, wfs_signals
from rtc.durable import create_exclusive, fsync_dir, swap_dir, tmp_name
from rtc.errors import CalibrationError
from streams.liveness import pid_alive

__all__ = ["Calibration", "write_products", "read_products", "load_into_loop", "expected_shapes", "identity",
           "control_hash", "Generation", "Follower", "current", "read_generation", "calgen_name", "CALGEN",
           "CALGEN_WORDS", "KINDS"]

FILES = {"dark": "dark.fits", "ref": "ref.fits", "rm": "rm.fits", "cmat": "cmat.fits",
         "dmmodes": "dmmodes.fits", "sv": "sv.fits", "ports": "ports.fits"}
STREAMS = {"dark": "wfsdark", "ref": "wfsref", "cmat": "cmat", "dmmodes": "dmmodes", "ports": "wfsmask"}
KINDS = ("measured", "synthetic")
BASIS_PRODUCTS = ("rm", "sv", "rmzonal")
CONTROL_PRODUCTS = ("cmat", "dmmodes")
CONTROL_KEYS = ("control.basis", "control.nmodes", "control.svd_modes", "control.regularisation")
_RECALIBRATE = "measure it again for this conf (rtc calib all) or load a folder made for it"

# ----------------------------------------------------------------------------- the calgen stream
CALGEN = "calgen"            # {loop}_calgen: one frame per load
CALGEN_WORDS = 14            # int64 words of a calgen frame:
G_GEN = 0                    # generation number (0: nothing loaded yet; increases across restarts)
G_NMODES = 1                 # modes controlled (rows of cmat)
G_KIND = 2                   # the control matrix's kind: 1 measured, 2 synthetic (0 none)
G_TIME = 3                   # CLOCK_MONOTONIC ns of the load
PRODUCT_ORDER = tuple(STREAMS)  # dark, ref, cmat, dmmodes, ports: the order of the G_CNT and G_ID words
G_CNT = 4                    # 5 words: frames_written of wfsdark, wfsref, cmat, dmmodes, wfsmask as this generation left them
G_ID = G_CNT + len(PRODUCT_ORDER)  # 5 words: creation_id of those segments (a re-created stream has a new one)


@dataclass
class Calibration:
    """A set of calibration products (any may be None) and the header facts they share.

    ``meta["kind"]`` is ``measured`` or ``synthetic`` (required to write); read back, ``meta`` has
    ``kind`` (the control matrix's, else the first product's), ``kinds`` (per product), ``files``,
    ``folder`` and ``date`` (the control matrix's DATE, else the newest).
    """

    dark: np.ndarray | None = None
    ref: np.ndarray | None = None
    rm: np.ndarray | None = None
    cmat: np.ndarray | None = None
    dmmodes: np.ndarray | None = None
    sv: np.ndarray | None = None
    ports: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


def expected_shapes(conf: Section) -> dict[str, tuple]:
    """The shape each stream-bound product must have for this conf."""
    n = controlled_modes(conf)
    a = conf.optics.dm.actuators
    return {
        "dark": tuple(conf.optics.detector.shape),
        "ref": (wfs_signals(conf),),
        "cmat": (n, wfs_signals(conf)),
        "dmmodes": (n, a, a),
        "ports": (2, *conf.optics.detector.shape),
    }


def control_hash(conf: Section) -> str:
    """Hash of the control keys that make the control products (`CONTROL_KEYS`)."""
    return section_hash(conf, *CONTROL_KEYS)


def identity(conf: Section, product: str) -> dict[str, Any]:
    """The header fields a product must carry, with their values, to fit this conf's loop."""
    ident: dict[str, Any] = {"CONFHASH": section_hash(conf, "optics"), "LOOP": conf.loop.name}
    if product in BASIS_PRODUCTS or product in CONTROL_PRODUCTS:
        ident.update(BASIS=conf.control.basis, NBASIS=int(conf.control.nmodes))
    if product in CONTROL_PRODUCTS:
        ident.update(SVDMODES=int(conf.control.svd_modes), NMODES=int(controlled_modes(conf)),
                     CTLHASH=control_hash(conf))
    return ident


def _check_array(key: str, arr: np.ndarray, want: dict, where: str) -> None:
    if key in want and arr.shape != want[key]:
        raise CalibrationError(f"{where}: shape {arr.shape} does not fit this loop; expected {want[key]}")
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise CalibrationError(f"{where}: holds {bad} non-finite values (NaN or inf); nothing was written or loaded")


def _header_value(v):
    return v if isinstance(v, (str, bool, int, float, np.integer, np.floating)) else None


# ----------------------------------------------------------------------------- writing a set
@contextmanager
def _set_lock(folder: Path):
    """Serialise the writers of one calibration folder (a lock file beside it)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder.parent / f".{folder.name}.lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _remove_leftovers(folder: Path) -> None:
    """Remove the staging folders (and old sets) that killed writers left beside `folder`."""
    prefix = f".{folder.name}.new-"
    for p in folder.parent.iterdir():
        if not p.name.startswith(prefix):
            continue
        try:
            pid = int(p.name[len(prefix):].split("-")[0])
        except ValueError:
            continue
        if pid != os.getpid() and not pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def write_set(folder: str | Path, files: dict[str, Any]) -> Path:
    """Write FITS files (name -> HDUList) into `folder` as one new set, atomically (module doc).

    The files of the old set that `files` does not replace are kept (hard links). A folder
    holding anything but files is refused (nothing is written).
    """
    folder = Path(folder)
    with _set_lock(folder):
        _remove_leftovers(folder)
        keep = []
        if folder.exists():
            if not folder.is_dir():
                raise CalibrationError(f"{folder}: exists and is not a folder")
            for p in folder.iterdir():
                if p.is_symlink() or not p.is_file():
                    raise CalibrationError(f"{folder}: holds {p.name}, which is not a product file; "
                                           "a calibration folder holds FITS files only")
                if p.name not in files:
                    keep.append(p)
        staging = tmp_name(folder, "new")
        os.mkdir(staging, 0o755)
        try:
            for p in keep:
                os.link(p, staging / p.name)
            for fname, hdul in files.items():
                with os.fdopen(create_exclusive(staging / fname), "wb") as f:
                    hdul.writeto(f)
                    f.flush()
                    os.fsync(f.fileno())
            fsync_dir(staging)
            old = swap_dir(staging, folder)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
            fsync_dir(folder.parent)
    return folder


def product_hdu(conf: Section, key: str, arr: np.ndarray, meta: dict):
    """A FITS HDU of one product with its header: `meta` (extra facts), then `identity`, PRODUCT, DATE."""
    from astropy.io import fits

    hdu = fits.PrimaryHDU(arr)
    for k, v in meta.items():
        v = _header_value(v)
        if v is not None:
            hdu.header[k.upper()[:8]] = v
    for k, v in identity(conf, key).items():
        hdu.header[k] = v
    hdu.header["PRODUCT"] = key
    hdu.header["DATE"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return hdu


def write_products(conf: Section, cal: Calibration, folder: str | Path | None = None,
                   extra: dict | None = None) -> Path:
    """Write every product present in `cal` under `folder` (default the conf's calib_dir) as one new set.

    Every product is checked first (``meta["kind"]``, shape, finite values): a bad one raises
    CalibrationError and nothing is written. `extra` maps more file names to HDULists (rmzonal).
    """
    from astropy.io import fits

    out = Path(folder) if folder is not None else Path(conf.loop.calib_dir)
    kind = cal.meta.get("kind")
    if kind not in KINDS:
        raise CalibrationError(f"calibration for {out}: kind {kind!r}; expected one of {', '.join(KINDS)}")
    want = expected_shapes(conf)
    meta = {k: v for k, v in cal.meta.items() if k not in ("files", "kinds", "folder", "date", "source")}
    files = {}
    for key, fname in FILES.items():
        arr = getattr(cal, key)
        if arr is None or FILES[key] in (extra or {}):  # the file given whole (ports.fits with its extensions)
            continue
        arr = np.ascontiguousarray(arr, np.float32)
        _check_array(key, arr, want, f"{out / fname}: {key}")
        files[fname] = fits.HDUList([product_hdu(conf, key, arr, meta)])
    files.update(extra or {})
    if not files:
        raise CalibrationError(f"calibration for {out}: no product to write")
    return write_set(out, files)


# ----------------------------------------------------------------------------- reading a set
def check_header(conf: Section, folder: Path, key: str, fname: str, header: dict) -> str:
    """Refuse a product whose header does not fit this conf's loop; return its KIND."""
    kind = header.get("KIND")
    if kind not in KINDS:
        raise CalibrationError(f"{folder}: {key} ({fname}): KIND is {kind!r}, expected one of {', '.join(KINDS)}; "
                               + _RECALIBRATE)
    for name, want in identity(conf, key).items():
        got = header.get(name)
        if got != want:
            what = "another conf" if name == "CONFHASH" else "another set-up"
            raise CalibrationError(f"{folder}: {key} ({fname}) was made for {what}: {name} is {got!r}, "
                                   f"loop {conf.loop.name} ({getattr(conf, 'path', 'its conf')}) expects {want!r}; "
                                   + _RECALIBRATE)
    return kind


def _read_fits(fd: int, folder: Path, fname: str):
    """The data and header of the FITS file open as `fd` (closed here)."""
    from astropy.io import fits

    try:
        with os.fdopen(fd, "rb") as f, fits.open(f, memmap=False) as hdul:
            return np.asarray(hdul[0].data, np.float32), dict(hdul[0].header)
    except Exception as exc:  # astropy raises OSError, ValueError, TypeError on corrupt files
        raise CalibrationError(f"{folder / fname}: not a readable FITS file ({exc})") from None


def read_products(folder: str | Path, conf: Section, keys=PRODUCT_ORDER) -> Calibration:
    """Read and check products for this conf; raise CalibrationError naming the folder, product and problem.

    The files are opened through one handle on the folder, all of them before any is read: a set
    swapped in meanwhile is not mixed in, and the old set's files stay readable once open. Only a
    swap within the few microseconds of the opens starts the read again, on the new set.
    """
    folder = Path(folder)
    for _ in range(20):
        if not folder.is_dir():
            raise CalibrationError(f"{folder}: no such calibration folder")
        dfd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            cal = _read_set(dfd, folder, conf, keys)
            if cal is not None:
                return cal
        finally:
            os.close(dfd)
    raise CalibrationError(f"{folder}: the calibration set kept changing while it was read")


def _open_set(dfd: int, folder: Path, keys) -> dict | None:
    """Product -> open fd of each of `keys` present in the folder open as `dfd`; None if a new set
    replaced the folder while they were opened (a product missing from the set itself is left out)."""
    fds = {}
    for key in keys:
        try:
            fds[key] = os.open(FILES[key], os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW, dir_fd=dfd)
        except FileNotFoundError:
            try:
                swapped = os.stat(folder).st_ino != os.fstat(dfd).st_ino
            except FileNotFoundError:
                swapped = True
            if swapped:
                for fd in fds.values():
                    os.close(fd)
                return None
    return fds


def _read_set(dfd: int, folder: Path, conf: Section, keys) -> Calibration | None:
    """The products of the folder open as `dfd`; None if a new set replaced it during the read."""
    want = expected_shapes(conf)
    cal = Calibration()
    kinds, dates = {}, {}
    fds = _open_set(dfd, folder, keys)
    if fds is None:
        return None
    try:
        for key in list(fds):
            fname = FILES[key]
            data, header = _read_fits(fds.pop(key), folder, fname)
            kinds[key] = check_header(conf, folder, key, fname, header)
            dates[key] = str(header.get("DATE", ""))
            _check_array(key, data, want, f"{folder / fname}")
            setattr(cal, key, data)
            cal.meta.setdefault("files", []).append(str(folder / fname))
    finally:
        for fd in fds.values():
            os.close(fd)
    if not kinds:
        raise CalibrationError(f"{folder}: none of {', '.join(FILES[k] for k in keys)} found")
    main = "cmat" if "cmat" in kinds else next(iter(kinds))
    cal.meta.update(kind=kinds[main], kinds=kinds, folder=str(folder),
                    date=dates.get("cmat") or max(dates.values()))
    return cal


# ----------------------------------------------------------------------------- generations
class Generation(NamedTuple):
    """One frame of ``{loop}_calgen``: a load of calibration products into the loop."""

    gen: int                 # 0: nothing loaded yet
    nmodes: int
    kind: str                # measured | synthetic | none
    loaded_ns: int           # CLOCK_MONOTONIC ns of the load
    cnt: dict                # product -> frames_written of its stream as this generation left it (0: none)
    ids: dict                # product -> creation_id of its stream's segment (0: none)


def calgen_name(conf: Section) -> str:
    """``{loop}_calgen``."""
    from rtc.runtime.proc import stream_name

    return stream_name(conf, CALGEN)


def read_generation(words: np.ndarray) -> Generation:
    """Decode a calgen frame (`CALGEN_WORDS` int64)."""
    w = np.asarray(words, np.int64)
    ids = w[G_ID:G_ID + len(PRODUCT_ORDER)].view(np.uint64)
    kind = {1: "measured", 2: "synthetic"}.get(int(w[G_KIND]), "none")
    return Generation(int(w[G_GEN]), int(w[G_NMODES]), kind, int(w[G_TIME]),
                      {k: int(w[G_CNT + i]) for i, k in enumerate(PRODUCT_ORDER)},
                      {k: int(ids[i]) for i, k in enumerate(PRODUCT_ORDER)})


def _open_or_create(conf: Section, name: str, shape, dtype, history: int = 0):
    import streams

    try:
        return streams.open(name, shape=shape, dtype=dtype)
    except streams.StreamNotFoundError:
        try:
            return streams.create(name, shape, dtype, replace=False, history=history)
        except streams.StreamExistsError:  # lost a creation race
            return streams.open(name, shape=shape, dtype=dtype)
    except streams.StreamMismatchError as exc:
        raise CalibrationError(f"loop {conf.loop.name}: stream {name} has another shape than this conf needs ({exc}); "
                               f"nothing was loaded: restart the loop on this conf (scripts/stop.sh, scripts/start.sh)"
                               ) from None


def open_calgen(conf: Section):
    """The loop's calgen stream, created (generation 0, nothing loaded) if missing. For loops and tools."""
    return _open_or_create(conf, calgen_name(conf), (CALGEN_WORDS,), np.int64)


@contextmanager
def _load_lock(conf: Section):
    """One load at a time per loop; the lock file keeps the last generation number across restarts."""
    run = Path(conf.loop.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    fd = os.open(run / ".calgen", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield fd
    finally:
        os.close(fd)


CLAIM_WAIT_S = 2.0  # s a load waits for another tool's writer claim on a calibration stream


def _claim_all(conf: Section, handles: list) -> None:
    """Take the writer claim of every stream a load writes before writing any (streams with claims).

    A stream another live process holds for writing refuses the load whole, naming it.
    """
    import streams

    taken = []
    for h in handles:
        if not hasattr(h, "release"):
            return  # a streams package without exclusive writer claims (claim(wait), release)
        try:
            h.claim(wait=CLAIM_WAIT_S)
        except streams.StreamError as exc:
            for t in taken:
                t.release()
            raise CalibrationError(f"loop {conf.loop.name}: cannot write {h.name} ({exc}); nothing was loaded") from None
        taken.append(h)


def load_into_loop(conf: Section, cal: Calibration) -> list[str]:
    """Write the stream-bound products of `cal` to the loop's streams, then one calgen frame; return the streams.

    Every product is checked first (kind, shape, finite) and every stream opened (or created)
    before anything is written, so a bad product or a stream of another shape leaves the loop's
    calibration as it was. The new generation number is in ``cal.meta["generation"]``.
    """
    import streams
    from rtc.runtime.proc import stream_history, stream_name

    kind = cal.meta.get("kind")
    if kind not in KINDS:
        raise CalibrationError(f"calibration kind {kind!r}; expected one of {', '.join(KINDS)}; nothing was loaded")
    want = expected_shapes(conf)
    todo = {}
    for key in PRODUCT_ORDER:
        arr = getattr(cal, key)
        if arr is not None:
            arr = np.ascontiguousarray(arr, np.float32)
            _check_array(key, arr, want, f"{key} for loop {conf.loop.name}")
            todo[key] = arr
    if not todo:
        raise CalibrationError(f"no stream-bound product ({', '.join(PRODUCT_ORDER)}) to load")
    handles = {}
    with _load_lock(conf) as lockfd:
        try:
            for key in PRODUCT_ORDER:  # the streams loaded now are created if missing; the others only named
                name = stream_name(conf, STREAMS[key])
                if key in todo:
                    handles[key] = _open_or_create(conf, name, want[key], np.float32, stream_history(conf, name))
                else:
                    try:
                        handles[key] = streams.open(name)
                    except streams.StreamNotFoundError:
                        pass
            calgen = open_calgen(conf)
            handles["calgen"] = calgen
            _claim_all(conf, [handles[k] for k in todo] + [calgen])
            for key, arr in todo.items():
                handles[key].write(arr)
            last = calgen.read().data
            prev = int(last[G_GEN])
            stored = os.pread(lockfd, 32, 0).decode(errors="replace").strip()
            gen = max(prev, int(stored) if stored.isdigit() else 0) + 1
            words = np.zeros(CALGEN_WORDS, np.int64)
            words[G_GEN] = gen
            words[G_NMODES] = want["cmat"][0]
            words[G_KIND] = 1 + KINDS.index(kind) if "cmat" in todo else last[G_KIND]  # the control matrix's kind
            words[G_TIME] = time.monotonic_ns()
            ids = np.zeros(len(PRODUCT_ORDER), np.uint64)
            for i, key in enumerate(PRODUCT_ORDER):
                if key in handles:
                    words[G_CNT + i] = handles[key].cnt
                    ids[i] = handles[key].creation_id
            words[G_ID:G_ID + len(PRODUCT_ORDER)] = ids.view(np.int64)
            calgen.write(words)
            os.ftruncate(lockfd, 0)
            os.pwrite(lockfd, f"{gen}\n".encode(), 0)
        finally:
            for h in handles.values():
                h.close()  # closing releases the writer claim (the streams' hand-over)
    cal.meta["generation"] = gen
    return [stream_name(conf, STREAMS[k]) for k in todo] + [calgen_name(conf)]


class Follower:
    """A reader's hold on the loop's calibration: takes a new generation's products when calgen moves.

    For the loop's processes (between frames, in Python) and for tests::

        f = Follower(conf, ("cmat",))          # mvm; ("dmmodes",) for ctrl; ("dark", "ref", "ports") for wfsproc
        if f.moved():                          # calgen's frame counter moved (or calgen was re-created)
            g = f.take({"cmat": incoming})     # copies this generation's products; g.gen is its number
            if "cmat" in f.changed: ...        # the products this generation changed (a dark-only load: none)

    Generation 0 (calgen created by a loop before any load) names no product: nothing is copied.

    A product stream re-created since (another segment id than the generation names) is
    re-attached before it is read; a product whose stream has moved past the generation's counter
    (the next load is being written) is waited for until calgen moves again, so what `take`
    returns is always one generation's products, whole.
    """

    def __init__(self, conf: Section, keys=("cmat",)):
        import streams
        from rtc.runtime.proc import stream_name

        self.conf = conf
        self.keys = tuple(keys)
        self.calgen = open_calgen(conf)
        self.handles = {}
        for k in self.keys:
            try:
                self.handles[k] = streams.open(stream_name(conf, STREAMS[k]))
            except streams.StreamNotFoundError:
                self.handles[k] = None  # opened when a generation names it
        self.seen = -1           # calgen frame counter last taken
        self.generation: Generation | None = None
        self.changed: tuple = ()  # the keys whose product the last `take` found new

    def moved(self) -> bool:
        """True if calgen was written (or re-created) since the last `take`."""
        return self.calgen.obsolete or self.calgen.cnt != self.seen

    def _handle(self, key: str, ident: int):
        import streams
        from rtc.runtime.proc import stream_name

        h = self.handles[key]
        if h is None:
            h = self.handles[key] = streams.open(stream_name(self.conf, STREAMS[key]))
        if h.obsolete or h.creation_id != ident:
            h.reattach()
        return h

    def take(self, out: dict, timeout: float = 1.0) -> Generation:
        """Copy the current generation's products into ``out[key]`` (arrays of the streams' shapes)."""
        import streams

        deadline = time.monotonic() + timeout
        while True:
            if self.calgen.obsolete:
                self.calgen.reattach()
            stamp_cnt = self.calgen.cnt
            g = read_generation(self.calgen.read().data)
            ok = True
            try:
                for k in self.keys:
                    if g.ids[k] == 0:
                        continue  # this product was never loaded
                    h = self._handle(k, g.ids[k])
                    if h.creation_id != g.ids[k] or h.read_into(out[k]).cnt != g.cnt[k]:
                        ok = False  # a newer load is being written (or the stream is being re-created)
                        break
            except streams.StreamError:
                ok = False
            if ok and self.calgen.cnt == stamp_cnt and not self.calgen.obsolete:
                prev = self.generation
                self.changed = tuple(k for k in self.keys if g.ids[k] and (
                    prev is None or (g.cnt[k], g.ids[k]) != (prev.cnt[k], prev.ids[k])))
                self.seen = stamp_cnt
                self.generation = g
                return g
            if time.monotonic() > deadline:
                raise CalibrationError(f"loop {self.conf.loop.name}: generation {g.gen} of the calibration could "
                                       f"not be read whole within {timeout:.1f} s (a load in progress that died?)")
            time.sleep(0.001)

    def close(self) -> None:
        for h in (self.calgen, *self.handles.values()):
            if h is not None:
                h.close()


def current(conf: Section, keys=PRODUCT_ORDER, timeout: float = 1.0) -> tuple[Generation, Calibration]:
    """The loop's current calibration generation and its products as the streams hold them.

    Raises CalibrationError if no calibration was ever loaded into the loop.
    """
    import streams

    try:
        streams.open(calgen_name(conf)).close()
    except streams.StreamNotFoundError:
        raise CalibrationError(f"loop {conf.loop.name}: no calibration loaded ({calgen_name(conf)} does not exist)") from None
    want = expected_shapes(conf)
    f = Follower(conf, keys)
    try:
        out = {k: np.zeros(want[k], np.float32) for k in keys}
        g = f.take(out, timeout)
    finally:
        f.close()
    cal = Calibration(**{k: v for k, v in out.items() if g.ids[k]}, meta={"kind": g.kind, "generation": g.gen})
    return g, cal
