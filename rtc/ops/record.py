"""Full-rate recordings of streams: every frame with its counter and stamps, gaps counted.

A recording is a folder an AO engineer opens with numpy alone (``np.load``)::

    meta.json            what was recorded: loop, conf, streams, frames, gaps, times, this layout
    NAME.npy             (N, *shape) frames of stream NAME, in the stream's dtype
    NAME_stamps.npy      (N, 4) int64, one row per frame: cnt (the stream's frames_written),
                         write_time_ns, source_cnt, source_time_ns (CLOCK_MONOTONIC ns)

NAME is the full stream name (``pl0_wfssig``, ``dm00disp``). Frames are in the order written;
``diff(cnt) - 1`` is the number of frames the recorder could not take between two rows (a gap),
which ``meta.json`` also lists. `load` gives the same `Recording` objects `record` returns.

`record` runs in the caller's process: one recorder thread with one `streams.Reader` on every
stream (it blocks on the semaphore, never polls), and with a folder a disk-writer thread per
stream, so a recording is not limited by memory. A stream with a history ring (conf
``logger.history``) is drained from the ring at each wake: recorded without gaps unless the
recorder falls the ring's depth behind. It is what ``processes.logger`` runs, and what
experiments call to take telemetry.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

import streams
from rtc.errors import RTCError

__all__ = ["Recording", "record", "load", "save", "resolve_names", "STAMP_COLUMNS"]

STAMP_COLUMNS = ("cnt", "write_time_ns", "source_cnt", "source_time_ns")
FORMAT = "plwfs-rtc recording"
VERSION = 1
CHUNK = 1024          # frames per buffer handed to the writer
HEADER_BYTES = 256    # fixed .npy header size, rewritten with the final shape at the end
GAP_LIST_MAX = 100    # gaps itemised in meta.json (all are counted)
HISTORY_CHUNK = 256   # frames fetched from a history ring per call


@dataclass
class Recording:
    """The frames of one stream and their stamps (see the module doc for the file layout)."""

    name: str
    data: np.ndarray                  # (N, *shape)
    stamps: np.ndarray                # (N, 4) int64, columns STAMP_COLUMNS
    meta: dict = field(default_factory=dict)

    @property
    def cnt(self) -> np.ndarray:
        return self.stamps[:, 0]

    @property
    def write_time_ns(self) -> np.ndarray:
        return self.stamps[:, 1]

    @property
    def source_cnt(self) -> np.ndarray:
        return self.stamps[:, 2]

    @property
    def source_time_ns(self) -> np.ndarray:
        return self.stamps[:, 3]

    @property
    def gaps(self) -> int:
        """Frames written during the recording that it does not hold."""
        return int(np.sum(np.diff(self.cnt) - 1)) if len(self.cnt) > 1 else 0

    def gap_list(self) -> list[tuple[int, int]]:
        """(cnt of the frame before the gap, frames missing) for every gap."""
        d = np.diff(self.cnt) - 1
        idx = np.nonzero(d > 0)[0]
        return [(int(self.cnt[i]), int(d[i])) for i in idx]

    def __len__(self) -> int:
        return len(self.stamps)


def _exists(name: str) -> bool:
    try:
        streams.open(name).close()
        return True
    except streams.StreamNotFoundError:
        return False


def resolve_names(conf, names: Sequence[str]) -> list[str]:
    """Full stream names: ``wfssig`` -> ``{loop}_wfssig``; a name that exists as given is kept."""
    out = []
    for n in names:
        full = f"{conf.loop.name}_{n}"
        if _exists(full):
            out.append(full)
        elif _exists(n):
            out.append(n)
        else:
            have = sorted(i.name for i in streams.list_streams() if i.name.startswith(conf.loop.name + "_"))
            raise RTCError(f"stream {n!r} (as {full!r} or {n!r}) does not exist; is loop {conf.loop.name} running? "
                           f"its streams: {', '.join(have) or 'none'}")
    return out


# ----------------------------------------------------------------------------- .npy on the fly
def _npy_header(dtype: np.dtype, shape: tuple) -> bytes:
    """A version-1.0 .npy header padded to HEADER_BYTES (so it can be rewritten in place)."""
    d = "{'descr': %r, 'fortran_order': False, 'shape': %r, }" % (np.lib.format.dtype_to_descr(dtype), tuple(shape))
    body = d.encode("latin1")
    pad = HEADER_BYTES - 10 - len(body) - 1
    if pad < 0:
        raise RTCError(f"recording header for shape {shape} does not fit {HEADER_BYTES} bytes")
    return b"\x93NUMPY\x01\x00" + (HEADER_BYTES - 10).to_bytes(2, "little") + body + b" " * pad + b"\n"


def _set_priority(priority: int) -> None:
    """SCHED_FIFO for the calling thread only (Linux: pid 0 is the thread), if allowed."""
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            pass


class _DiskSink:
    """Frames of one stream appended to NAME.npy by a writer thread; header fixed at close."""

    def __init__(self, path: Path, dtype: np.dtype, frame_shape: tuple, priority: int = 0):
        self.path, self.dtype, self.frame_shape = path, dtype, frame_shape
        self.priority = priority
        self.f = open(path, "wb")
        self.f.write(_npy_header(dtype, (0, *frame_shape)))
        self.q: queue.Queue = queue.Queue()
        self.n = 0
        self.error: Exception | None = None
        self.thread = threading.Thread(target=self._run, name=f"write {path.name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        _set_priority(self.priority)  # a preempted writer holding the GIL would stall the recorder
        while True:
            item = self.q.get()
            if item is None:
                return
            try:
                self.f.write(memoryview(np.ascontiguousarray(item)).cast("B"))
                self.n += len(item)
            except Exception as exc:  # disk full ...: reported by close()
                self.error = exc

    def put(self, chunk: np.ndarray) -> None:
        self.q.put(chunk)

    def close(self) -> np.ndarray:
        self.q.put(None)
        self.thread.join()
        self.f.seek(0)
        self.f.write(_npy_header(self.dtype, (self.n, *self.frame_shape)))
        self.f.close()
        if self.error is not None:
            raise RTCError(f"writing {self.path} failed: {self.error}")
        return np.load(self.path, mmap_mode="r")


class _MemSink:
    def __init__(self, dtype: np.dtype, frame_shape: tuple):
        self.chunks: list[np.ndarray] = [np.empty((0, *frame_shape), dtype)]

    def put(self, chunk: np.ndarray) -> None:
        self.chunks.append(chunk)

    def close(self) -> np.ndarray:
        return np.concatenate(self.chunks)


class _Track:
    """One stream of a recording: its handle, buffer, sink and stamps.

    A stream with a history ring (``streams.create(..., history=N)``; conf ``logger.history``)
    is read from the ring: every frame since the last one taken, so a late wake-up loses
    nothing unless the recorder falls N frames behind. Without a ring, each wake takes the
    latest frame, and frames overwritten meanwhile are gaps.
    """

    def __init__(self, name: str, sink_dir: Path | None, priority: int):
        self.stream = s = streams.open(name)
        self.name = name
        self.sink = _DiskSink(sink_dir / f"{name}.npy", s.dtype, s.shape, priority) if sink_dir else _MemSink(s.dtype, s.shape)
        self.buf = np.empty((CHUNK, *s.shape), s.dtype)
        self.i = 0
        self.stamps: list[tuple] = []
        self.t_stop: int | None = None
        self.frames: int | None = None
        self.done = False
        self.last = s.cnt  # frames written before the recording are not wanted
        if s.history:
            k = min(s.history, HISTORY_CHUNK)
            self.hbuf = np.empty((k, *s.shape), s.dtype)
            self.hstamps = np.empty((k, 4), np.int64)

    def take(self, t_start: int) -> None:
        """Take what the stream wrote since the last call (the latest frame, without a ring)."""
        if not self.stream.history:
            self._keep(tuple(self.stream.read_into(self.buf[self.i]))[:4], t_start)  # STAMP_COLUMNS: no tag
            return
        while not self.done:
            h = self.stream.read_history(self.last, self.hbuf, self.hstamps)
            self.last = max(self.last, h.last)
            for j in range(h.count):
                self.buf[self.i] = self.hbuf[j]
                self._keep(tuple(int(v) for v in self.hstamps[j]), t_start)
                if self.done:
                    break
            if h.count < len(self.hbuf):
                return

    def _keep(self, stamp: tuple, t_start: int) -> None:
        """Keep the frame in ``buf[i]`` (stamps ``stamp``) if it falls in the recording window."""
        if stamp[1] < t_start:
            return
        if self.t_stop is not None and stamp[1] >= self.t_stop:
            self.done = True
            return
        self.stamps.append(stamp)
        self.i += 1
        if self.i == CHUNK:
            self.sink.put(self.buf)
            self.buf = np.empty_like(self.buf)
            self.i = 0
        if self.frames is not None and len(self.stamps) >= self.frames:
            self.done = True

    def finish(self) -> Recording:
        self.sink.put(self.buf[: self.i].copy())
        self.stream.close()
        data = self.sink.close()
        stamps = np.array(self.stamps, dtype=np.int64).reshape(-1, 4)
        rec = Recording(self.name, data, stamps)
        rec.meta = {"shape": list(data.shape[1:]), "dtype": str(data.dtype), "frames": len(rec),
                    "gaps": rec.gaps, "gap_list": rec.gap_list()[:GAP_LIST_MAX]}
        return rec


class _Recorder(threading.Thread):
    """One thread, one semaphore registered on every stream: wakes at each write, takes the frame.

    A single thread (rather than one per stream) never waits for the GIL held by a sibling.
    """

    def __init__(self, tracks: list[_Track], priority: int):
        super().__init__(name="recorder", daemon=True)
        self.tracks = tracks
        self.by_id = {id(t.stream): t for t in tracks}
        self.reader = streams.Reader([t.stream for t in tracks])  # registered now: nothing after is lost
        self.priority = priority
        self.t_start = 0
        self.error: BaseException | None = None
        self.stop_now = threading.Event()
        self.stop: threading.Event | None = None
        self.deadline_ns = 2**62
        self.ended_early = False

    def run(self) -> None:
        try:
            _set_priority(self.priority)
            self._loop()
        except BaseException as exc:
            self.error = exc
        finally:
            self.reader.close()

    def _end_others(self) -> None:
        """The first stream took its last frame: the others stop at the same write time."""
        first = self.tracks[0]
        end = first.stamps[-1][1] + 1 if first.stamps else time.monotonic_ns()
        for t in self.tracks[1:]:
            if t.t_stop is None or t.t_stop > end:
                t.t_stop = end

    def _loop(self) -> None:
        rd, tracks, first = self.reader, self.tracks, self.tracks[0]
        ended = False
        while not all(t.done for t in tracks):
            now = time.monotonic_ns()
            if self.stop_now.is_set() or (self.stop is not None and self.stop.is_set()) or now > self.deadline_ns:
                self.ended_early = True
                break
            for t in tracks:  # a stream that stopped writing past its end
                if not t.done and t.t_stop is not None and now > t.t_stop + 200_000_000:
                    t.done = True
            res = rd.wait(0.05)  # a signal landing on this wait returns TIMEOUT (streams.Reader)
            if res.status == streams.TIMEOUT:
                continue
            if res.status != streams.OK:
                names = ", ".join(s.name for s in (res.stream or []))
                raise RTCError(f"stream {names} stopped during the recording ({res.status.name})")
            woken = {id(s) for s in res.stream}
            for t in tracks:  # the first first: when it ends, the others end with its last frame
                if id(t.stream) in woken and not t.done:
                    t.take(self.t_start)
                    if t is first and first.done and first.frames is not None and not ended:
                        ended = True
                        self._end_others()


# ----------------------------------------------------------------------------- public
def record(conf, names: Sequence[str], frames: int | None = None, seconds: float | None = None,
           folder: str | Path | None = None, priority: int | None = None, stop: threading.Event | None = None,
           timeout: float | None = None) -> dict[str, Recording]:
    """Record streams of a running loop at full rate.

    Parameters
    ----------
    conf : rtc.config.Section
        The loop's conf (short names resolve to ``{loop}_NAME``).
    names : sequence of str
        Streams, short (``wfssig``) or full (``dm00disp``). The first one is the clock of `frames`.
    frames : int, optional
        Stop when the first stream has this many frames; the others stop at the same time.
    seconds : float, optional
        Record every frame written during this many seconds (one of `frames`, `seconds` is needed).
    folder : str or Path, optional
        Write the recording there (the layout of the module doc) as it comes; the returned
        arrays are then read-only memory maps of the files. None: keep it in memory.
    priority : int, optional
        SCHED_FIFO priority of the recording thread (0: time-shared; default conf.loop.rt_priority,
        as the loop's processes: on a loaded machine a time-shared recorder misses frames). The
        thread blocks on a semaphore between frames, so it takes no more CPU than it needs.
    stop : threading.Event, optional
        Set it to end the recording early (what was taken is kept).
    timeout : float, optional
        s: fail if a `frames` recording is not done by then (default: 10 s + 2 s per 1000 frames).

    Returns
    -------
    dict name -> Recording, in the order of `names`
    """
    if (frames is None) == (seconds is None):
        raise RTCError("record: give exactly one of frames= (a count) and seconds= (a duration)")
    if frames is not None and (isinstance(frames, bool) or int(frames) != frames or frames < 1):
        raise RTCError(f"record: frames={frames!r} must be an integer >= 1")
    if seconds is not None and not (np.isfinite(seconds) and seconds > 0):
        raise RTCError(f"record: seconds={seconds!r} must be a finite number > 0")
    full = resolve_names(conf, names)
    if len(set(full)) != len(full):
        raise RTCError(f"record: a stream is named twice in {list(names)}")
    sink_dir = None
    if folder is not None:
        sink_dir = Path(folder)
        sink_dir.mkdir(parents=True, exist_ok=True)
    prio = conf.loop.rt_priority if priority is None else int(priority)
    tracks = [_Track(n, sink_dir, prio) for n in full]
    rec_thread = _Recorder(tracks, prio)
    first = tracks[0]
    t0 = time.monotonic_ns()
    rec_thread.t_start = t0
    if seconds is not None:
        for t in tracks:
            t.t_stop = t0 + int(seconds * 1e9)
        limit = seconds + (timeout if timeout is not None else 10.0)
    else:
        first.frames = int(frames)
        limit = timeout if timeout is not None else 10.0 + 2e-3 * frames
    rec_thread.stop = stop
    rec_thread.deadline_ns = t0 + int(limit * 1e9)
    rec_thread.start()
    try:  # one long join: this thread holds no GIL the recorder could wait for
        rec_thread.join(limit + 5.0)
    finally:
        rec_thread.stop_now.set()
    rec_thread.join()
    recs = {t.name: t.finish() for t in tracks}
    if rec_thread.error is not None:
        raise RTCError(f"record: {rec_thread.error}")
    if frames is not None and len(recs[full[0]]) < frames and not (stop is not None and stop.is_set()):
        raise RTCError(f"record: {full[0]} gave {len(recs[full[0]])} of {frames} frames within {limit:.0f} s")
    if seconds is not None and rec_thread.ended_early and not (stop is not None and stop.is_set()):
        raise RTCError(f"record: the recording of {seconds:g} s did not end within {limit:.0f} s")
    if sink_dir is not None:
        _write_meta(conf, recs, sink_dir, {"frames": frames, "seconds": seconds}, t0)
    return recs


def _write_meta(conf, recs: dict[str, Recording], folder: Path, requested: dict, t0: int) -> None:
    for name, rec in recs.items():
        np.save(folder / f"{name}_stamps.npy", rec.stamps)
        rec.meta.update(file=f"{name}.npy", stamps=f"{name}_stamps.npy")
    meta = {
        "format": FORMAT, "version": VERSION,
        "layout": {"NAME.npy": "(N, *shape) frames", "NAME_stamps.npy": "(N, 4) int64: " + ", ".join(STAMP_COLUMNS)},
        "loop": conf.loop.name, "conf": str(getattr(conf, "path", "")) if "path" in conf else "",
        "rate_hz": conf.loop.rate_hz, "requested": requested, "started_ns": t0,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "streams": {n: r.meta for n, r in recs.items()},
        "gaps": int(sum(r.gaps for r in recs.values())),
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=1))


def save(conf, recs: dict[str, Recording], folder: str | Path) -> Path:
    """Write in-memory recordings to `folder` in the layout of the module doc; return the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, rec in recs.items():
        np.save(folder / f"{name}.npy", np.asarray(rec.data))
        rec.meta.update(shape=list(rec.data.shape[1:]), dtype=str(rec.data.dtype), frames=len(rec),
                        gaps=rec.gaps, gap_list=rec.gap_list()[:GAP_LIST_MAX])
    _write_meta(conf, recs, folder, {}, int(recs[next(iter(recs))].write_time_ns[0]) if recs else 0)
    return folder


def load(folder: str | Path, mmap: bool = True) -> dict[str, Recording]:
    """Open a recording folder: name -> Recording (frames memory-mapped unless ``mmap=False``)."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except FileNotFoundError:
        raise RTCError(f"{folder}: not a recording (no meta.json)") from None
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise RTCError(f"{folder}/meta.json: format {meta.get('format')!r} version {meta.get('version')!r}; "
                       f"this reader knows {FORMAT!r} version {VERSION}")
    out = {}
    for name, m in meta["streams"].items():
        data = np.load(folder / m["file"], mmap_mode="r" if mmap else None)
        out[name] = Recording(name, data, np.load(folder / m["stamps"]), m)
    return out
