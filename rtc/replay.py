"""Camera replay: play a recorded cube of detector frames as the loop's camera, for offline debugging.

A cube is one of
    * a recording folder (`rtc.ops.record`: ``meta.json``, ``NAME.npy``, ``NAME_stamps.npy``), of
      which the camera stream is played (``stream``, default the one named ``*_wfsim``, or the
      only one with 2-D frames);
    * a ``.npy`` file of (N, ny, nx) frames, with its stamps beside it if there is a
      ``<stem>_stamps.npy`` ((N, 5) int64, `rtc.ops.record.STAMP_COLUMNS`, or (N, 4) without the tag);
    * a FITS file (``.fits``, ``.fit``, ``.fits.gz``) whose first image HDU holds (N, ny, nx)
      frames, as real lantern frames are often kept; with a ``<stem>.txt`` beside it, the timing
      file of milk's logger (``milk-streamFITSlog``: milk-org/milk src/COREMOD_memory/logshmim.c,
      read at commit 00a690d), its stamps (`milk_timing`).

`Replay` paces the frames at the conf's rate (``rate_hz``), or at the intervals they were
recorded with (``rate_hz=None``, from their write times), once or looping, and hands each frame
with its own stamp: the frame's counter in the recording (its source cnt, or its index + 1 when
the cube has no stamps) and the time it is played (CLOCK_MONOTONIC ns), so that the loop's
latencies stay meaningful while every product of a replayed frame can be traced back to it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtc.errors import RTCError
from rtc.ops.record import NSTAMP, STAMP_COLUMNS

__all__ = ["Cube", "load_cube", "milk_timing", "KINDS", "Replay", "PlayedFrame"]

FITS_SUFFIXES = (".fits", ".fit", ".fits.gz", ".fts")


@dataclass(frozen=True)
class Cube:
    """Frames (N, ny, nx), their recorded stamps (N, 5: `rtc.ops.record.STAMP_COLUMNS`) or None, and
    where they came from."""

    frames: np.ndarray
    stamps: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.frames.shape[1:])

    def counter(self, i: int) -> int:
        """The frame's own counter: its recorded source cnt, else i + 1."""
        return int(self.stamps[i, 2]) if self.stamps is not None else i + 1

    def intervals_ns(self) -> np.ndarray | None:
        """Recorded intervals between consecutive frames (from their write times), or None."""
        if self.stamps is None or len(self) < 2:
            return None
        return np.diff(self.stamps[:, 1].astype(np.int64))


def _check(frames: np.ndarray, stamps, source: str) -> Cube:
    if frames.ndim != 3 or min(frames.shape) < 1:
        raise RTCError(f"{source}: a camera cube is (N, ny, nx) frames; got shape {frames.shape}")
    if frames.dtype.kind not in "uif":
        raise RTCError(f"{source}: frames of dtype {frames.dtype}; expected integers or floats")
    if stamps is not None:
        stamps = np.asarray(stamps, np.int64)
        if stamps.ndim != 2 or len(stamps) != len(frames) or stamps.shape[1] not in (4, NSTAMP):
            raise RTCError(f"{source}: stamps of shape {stamps.shape}; expected ({len(frames)}, {NSTAMP}) "
                           f"({', '.join(STAMP_COLUMNS)} per frame; a version-1 recording's "
                           f"({len(frames)}, 4) has no tag)")
        if stamps.shape[1] == 4:
            stamps = np.hstack([stamps, np.zeros((len(stamps), 1), np.int64)])
    return Cube(frames, stamps, source)


def _recording(p: Path, stream: str | None) -> Cube:
    """A recording folder of the loop's recorder (versions 1 and 2)."""
    from rtc.ops import record
    recs = record.load(p)
    if stream is None:
        cams = [n for n in recs if n.endswith("_wfsim")] or [n for n, r in recs.items() if r.data.ndim == 3]
        if len(cams) != 1:
            raise RTCError(f"{p}: say which stream to replay (camera.replay.stream); it holds {sorted(recs)}")
        stream = cams[0]
    if stream not in recs:
        raise RTCError(f"{p}: no stream {stream!r} in this recording; it holds {sorted(recs)}")
    return _check(recs[stream].data, recs[stream].stamps, f"{p}/{stream}")


def _npy(p: Path, stream: str | None) -> Cube:
    """A .npy cube, with ``<stem>_stamps.npy`` beside it if there is one."""
    try:
        frames = np.load(p, mmap_mode="r")
    except ValueError as exc:
        raise RTCError(f"{p}: not a numpy array file ({exc})") from None
    st = p.with_name(p.name[:-4] + "_stamps.npy")
    return _check(frames, np.load(st) if st.exists() else None, str(p))


def _fits(p: Path, stream: str | None) -> Cube:
    """A FITS cube; with milk's timing file beside it (`milk_timing`), its stamps too."""
    from astropy.io import fits
    try:
        with fits.open(p, memmap=False) as hdul:
            img = next((h for h in hdul if getattr(h, "is_image", False) and h.data is not None), None)
            if img is None:
                raise RTCError(f"{p}: no image HDU with data")
            frames = np.array(img.data)
    except OSError as exc:
        raise RTCError(f"{p}: not a FITS file ({exc})") from None
    timing = _milk_timing_file(p)
    stamps = None if timing is None else milk_timing(timing)
    return _check(frames.astype(frames.dtype.newbyteorder("=")), stamps, str(p))


def _milk_timing_file(p: Path) -> Path | None:
    for suffix in FITS_SUFFIXES:
        if p.name.lower().endswith(suffix):
            t = p.with_name(p.name[: -len(suffix)] + ".txt")
            return t if t.is_file() else None
    return None


def _ns(text: str) -> int:
    """Seconds written in decimal (``1762424400.509419918``) as integer ns, every digit kept."""
    whole, _, frac = text.partition(".")
    return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])


def milk_timing(path: Path) -> np.ndarray:
    """The stamps of a cube that milk's logger (``milk-streamFITSlog``, logshmim.c) wrote, from its
    timing file: lines of 7 columns after ``#`` comments (cube index, main index, time since the cube's
    start, logging time, acquisition time, cnt0, cnt1; times in s since the epoch). The stamps are
    cnt0, the logging time, cnt0 and the acquisition time (the logging time where the camera gave none:
    0), in ns, tag 0. Raises RTCError naming the file and line of a malformed one."""
    rows = []
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = line.split()
        try:
            if len(f) != 7:
                raise ValueError(f"{len(f)} columns")
            cnt, t_log, t_acq = int(f[5]), _ns(f[3]), _ns(f[4])
        except ValueError as exc:
            raise RTCError(f"{path}, line {k}: not a milk timing line (7 columns: index, main index, dt, "
                           f"logging time, acquisition time, cnt0, cnt1): {exc}") from None
        rows.append((cnt, t_log, cnt, t_acq if t_acq > 0 else t_log, 0))
    return np.array(rows, np.int64).reshape(-1, NSTAMP)


# the kinds of cube, each with its test on the path and its loader: a new kind is one more row
KINDS = (
    ("recording", lambda p: p.is_dir(), _recording),
    ("npy", lambda p: p.name.lower().endswith(".npy"), _npy),
    ("fits", lambda p: p.name.lower().endswith(FITS_SUFFIXES), _fits),
)


def load_cube(path: str | Path, stream: str | None = None) -> Cube:
    """Open a cube (module doc): the first of `KINDS` whose test takes the path loads it.

    Raises RTCError naming the file and what is wrong (missing, not 3-D, no such stream, ...).
    """
    p = Path(path)
    if not p.exists():
        raise RTCError(f"camera replay: {p} does not exist (a recording folder, a .npy or a FITS cube)")
    for _kind, takes, loader in KINDS:
        if takes(p):
            return loader(p, stream)
    raise RTCError(f"camera replay: {p} is neither a recording folder, a .npy nor a FITS file "
                   f"({', '.join(FITS_SUFFIXES)})")


@dataclass(frozen=True)
class PlayedFrame:
    """One frame as played: the data, its index in the cube, its own counter, the time it was played."""

    data: np.ndarray
    index: int
    source_cnt: int
    time_ns: int
    lap: int


class Replay:
    """Plays a Cube: at ``rate_hz`` (None: the recorded intervals), once or looping.

    Parameters
    ----------
    cube : Cube
    rate_hz : float or None
    loop : bool
        True: start again after the last frame (a lap); False: stop after it.
    shape : (ny, nx), optional
        The camera's frame shape, checked against the cube's (RTCError naming both).
    """

    def __init__(self, cube: Cube, rate_hz: float | None, loop: bool, shape=None):
        if shape is not None and tuple(shape) != cube.shape:
            raise RTCError(f"{cube.source}: frames of {cube.shape}, but the camera's are {tuple(shape)}")
        if rate_hz is None:
            iv = cube.intervals_ns()
            if iv is None:
                raise RTCError(f"{cube.source}: no recorded stamps to take the rate from; give camera.rate_hz")
            if np.any(iv <= 0):
                raise RTCError(f"{cube.source}: recorded write times do not increase; give camera.rate_hz")
            self._intervals = iv
        elif not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise RTCError(f"camera replay: rate_hz={rate_hz!r}; expected a positive number")
        else:
            self._intervals = None
        self.cube, self.rate_hz, self.loop = cube, rate_hz, loop
        self.period_ns = None if rate_hz is None else int(round(1e9 / rate_hz))

    def _gap_ns(self, i: int) -> int:
        """Time from frame i - 1 to frame i (of the same lap; the lap's first follows the last by one period)."""
        if self._intervals is None:
            return self.period_ns
        return int(self._intervals[i - 1]) if i > 0 else int(np.median(self._intervals))

    def frames(self, sleep: Callable[[float], None] = time.sleep, stop: Callable[[], bool] = lambda: False
               ) -> Iterator[PlayedFrame]:
        """Yield the frames at their times (absolute deadlines: no drift); ends after the last unless looping."""
        n = len(self.cube)
        due = time.monotonic_ns()
        lap = 0
        while True:
            for i in range(n):
                if stop():
                    return
                if lap or i:
                    due += self._gap_ns(i)
                    left = due - time.monotonic_ns()
                    if left > 0:
                        sleep(left / 1e9)
                yield PlayedFrame(self.cube.frames[i], i, self.cube.counter(i), time.monotonic_ns(), lap)
            if not self.loop:
                return
            lap += 1
