"""Full-rate recordings of streams: every frame with its counter and stamps, gaps counted, crash-safe.

A recording is a folder an AO engineer opens with numpy alone (``np.load``)::

    meta.json            what was recorded: loop, conf, streams, frames, gaps, drops, times, this layout,
                         and "complete" (false until the recorder closed it cleanly)
    NAME.npy             (N, *shape) frames of stream NAME, in the stream's dtype
    NAME_stamps.npy      (N, 5) int64, one row per frame: cnt (the stream's frames_written),
                         write_time_ns, source_cnt, source_time_ns (CLOCK_MONOTONIC ns), tag (the
                         writer's per-frame word, e.g. mvm's calibration generation; 0 if none)

NAME is the full stream name (``pl0_wfssig``, ``dm00disp``). Frames are in the order written;
``diff(cnt) - 1`` is the number of frames the recorder could not take between two rows (a gap),
which ``meta.json`` also lists. `load` gives the same `Recording` objects `record` returns, for a
complete recording and for one whose recorder was killed.

**Crash safety.** ``meta.json`` is written first, atomically (a temporary file opened
``O_CREAT|O_EXCL|O_NOFOLLOW``, fsynced, renamed), with ``"complete": false`` and every stream's
file names, shape and dtype. Frames and stamps are streamed to their two ``.npy`` files by a disk
writer per stream, at least every `FLUSH_S` (and every `CHUNK` frames); after each flush the writer
rewrites both files' fixed-size headers with the count they now hold, data first. A recorder killed
at any moment (SIGKILL) leaves every frame up to its last flush readable, with its stamps: `load`
takes the smaller of the two counts. A clean close fsyncs both files, then rewrites
``meta.json`` with ``"complete": true`` and the totals.

**Bounded queue.** Each disk writer's queue holds at most `QUEUE_BYTES` of frames; a chunk that
would exceed it is dropped, and its frames counted (``dropped`` per stream and in total in
``meta.json``, the logger's status): they show as gaps in ``cnt``, never as invented data.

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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import streams
from rtc.durable import create_exclusive, fsync_dir, write_atomic
from rtc.errors import RTCError

__all__ = ["Recording", "record", "load", "save", "read_meta", "resolve_names", "STAMP_COLUMNS"]

STAMP_COLUMNS = ("cnt", "write_time_ns", "source_cnt", "source_time_ns", "tag")
NSTAMP = len(STAMP_COLUMNS)
_STREAM_STAMP = len(streams.Stamp._fields)  # what this streams package stamps a frame with (4, or 5 with a tag)
FORMAT = "plwfs-rtc recording"
VERSION = 2           # 2: meta first (complete false), frames and stamps streamed; `load` reads 1 and 2
CHUNK = 1024          # frames per buffer handed to the writer
FLUSH_S = 0.25        # s: frames taken are handed to the disk at least this often
QUEUE_BYTES = 64 << 20  # bytes of frames a stream's disk queue may hold; beyond, chunks are dropped (counted)
HEADER_BYTES = 256    # fixed .npy header size, rewritten in place with the count after each flush
GAP_LIST_MAX = 100    # gaps itemised in meta.json (all are counted)
HISTORY_CHUNK = 256   # frames fetched from a history ring per call


@dataclass
class Recording:
    """The frames of one stream and their stamps (see the module doc for the file layout)."""

    name: str
    data: np.ndarray                  # (N, *shape)
    stamps: np.ndarray                # (N, 5) int64, columns STAMP_COLUMNS ((N, 4) in version-1 recordings)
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
    def tag(self) -> np.ndarray:
        """The writer's per-frame word (0 where it wrote none, and in version-1 recordings)."""
        return self.stamps[:, 4] if self.stamps.shape[1] > 4 else np.zeros(len(self.stamps), np.int64)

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

    @property
    def complete(self) -> bool:
        """False for a recording whose recorder died before closing it (it holds what was flushed)."""
        return bool(self.meta.get("complete", True))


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
    d = f"{{'descr': {np.lib.format.dtype_to_descr(dtype)!r}, 'fortran_order': False, 'shape': {tuple(shape)!r}, }}"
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
    """Frames and stamps of one stream streamed to NAME.npy and NAME_stamps.npy by a writer thread.

    After each chunk both headers are rewritten with the count written (data first), so the files
    are valid .npy files of every flushed frame at any moment; `close` fsyncs them.
    """

    def __init__(self, folder: Path, name: str, dtype: np.dtype, frame_shape: tuple, priority: int = 0,
                 queue_bytes: int = QUEUE_BYTES, start: bool = True):
        self.dtype, self.frame_shape, self.priority = dtype, frame_shape, priority
        self.paths = (folder / f"{name}.npy", folder / f"{name}_stamps.npy")
        self.shapes = (frame_shape, (NSTAMP,))
        self.dtypes = (np.dtype(dtype), np.dtype(np.int64))
        self.fds: list[int] = []
        try:
            for path in self.paths:
                self.fds.append(create_exclusive(path))
        except FileExistsError:
            self._close_fds()
            raise RTCError(f"{folder}: already holds a recording of {name}; record into a new folder") from None
        self.offsets = [HEADER_BYTES, HEADER_BYTES]
        self.n = 0
        self._headers(0)
        self.q: queue.Queue = queue.Queue()
        self.queue_bytes, self.queued = queue_bytes, 0
        self.lock = threading.Lock()
        self.dropped = 0
        self.error: Exception | None = None
        self.thread = threading.Thread(target=self._run, name=f"write {self.paths[0].name}", daemon=True)
        if start:
            self.thread.start()

    def _headers(self, n: int) -> None:
        for fd, dt, shape in zip(self.fds, self.dtypes, self.shapes):
            os.pwrite(fd, _npy_header(dt, (n, *shape)), 0)

    def _append(self, i: int, arr: np.ndarray) -> None:
        view = memoryview(np.ascontiguousarray(arr)).cast("B")
        while view:
            k = os.pwrite(self.fds[i], view, self.offsets[i])
            self.offsets[i] += k
            view = view[k:]

    def _run(self) -> None:
        _set_priority(self.priority)  # a preempted writer holding the GIL would stall the recorder
        while True:
            item = self.q.get()
            if item is None:
                return
            data, stamps = item
            try:
                if self.error is None:
                    self._append(0, data)
                    self._append(1, stamps)
                    self.n += len(stamps)
                    self._headers(self.n)  # data header first: a reader takes the smaller count
            except Exception as exc:  # disk full ...: reported by close()
                self.error = exc
            with self.lock:
                self.queued -= data.nbytes

    def put(self, data: np.ndarray, stamps: np.ndarray) -> None:
        """Queue a chunk for the disk, or drop it (counted) if the queue holds `queue_bytes` already."""
        with self.lock:
            if self.queued and self.queued + data.nbytes > self.queue_bytes:
                self.dropped += len(stamps)
                return
            self.queued += data.nbytes
        self.q.put((data, stamps))

    def _close_fds(self) -> None:
        for fd in self.fds:
            os.close(fd)
        self.fds = []

    def close(self) -> tuple[np.ndarray, np.ndarray]:
        """Write what is queued, fsync both files; the frames and stamps (memory maps)."""
        self.q.put(None)
        if not self.thread.is_alive() and self.thread.ident is None:
            self.thread.start()
        self.thread.join()
        try:
            for fd in self.fds:
                os.fsync(fd)
        finally:
            self._close_fds()
        if self.error is not None:
            raise RTCError(f"writing {self.paths[0]} failed: {self.error}")
        return _open_pair(*self.paths, mmap=True)


class _MemSink:
    def __init__(self, dtype: np.dtype, frame_shape: tuple):
        self.chunks: list[np.ndarray] = [np.empty((0, *frame_shape), dtype)]
        self.stamps: list[np.ndarray] = [np.empty((0, NSTAMP), np.int64)]
        self.dropped = 0

    def put(self, data: np.ndarray, stamps: np.ndarray) -> None:
        self.chunks.append(data)
        self.stamps.append(stamps)

    def close(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.chunks), np.concatenate(self.stamps)


class _Track:
    """One stream of a recording: its handle, buffer, sink and stamps.

    A stream with a history ring (``streams.create(..., history=N)``; conf ``logger.history``)
    is read from the ring: every frame since the last one taken, so a late wake-up loses
    nothing unless the recorder falls N frames behind. Without a ring, each wake takes the
    latest frame, and frames overwritten meanwhile are gaps.
    """

    def __init__(self, name: str, sink_dir: Path | None, priority: int, queue_bytes: int = QUEUE_BYTES):
        self.stream = s = streams.open(name)
        self.name = name
        self.sink = (_DiskSink(sink_dir, name, s.dtype, s.shape, priority, queue_bytes) if sink_dir
                     else _MemSink(s.dtype, s.shape))
        self.buf = np.empty((CHUNK, *s.shape), s.dtype)
        self.sbuf = np.zeros((CHUNK, NSTAMP), np.int64)
        self.i = 0
        self.count = 0          # frames kept (handed to the sink or in buf)
        self.last_time = 0      # write time of the last frame kept
        self.t_flush = time.monotonic_ns()
        self.t_stop: int | None = None
        self.frames: int | None = None
        self.done = False
        self.last = s.cnt  # frames written before the recording are not wanted
        if s.history:
            k = min(s.history, HISTORY_CHUNK)
            self.hbuf = np.empty((k, *s.shape), s.dtype)
            self.hstamps = np.empty((k, _STREAM_STAMP), np.int64)

    def take(self, t_start: int) -> None:
        """Take what the stream wrote since the last call (the latest frame, without a ring)."""
        if not self.stream.history:
            self._keep(tuple(self.stream.read_into(self.buf[self.i])), t_start)  # the tag too, as from a ring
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
        self.sbuf[self.i, :len(stamp)] = stamp  # a stream without tags leaves the tag column 0
        self.i += 1
        self.count += 1
        self.last_time = stamp[1]
        if self.i == CHUNK or stamp[1] - self.t_flush >= FLUSH_S * 1e9:
            self.flush(stamp[1])
        if self.frames is not None and self.count >= self.frames:
            self.done = True

    def flush(self, now: int) -> None:
        """Hand the frames taken since the last flush to the sink (the disk writer)."""
        self.t_flush = now
        if not self.i:
            return
        if self.i == CHUNK:
            self.sink.put(self.buf, self.sbuf)
            self.buf, self.sbuf = np.empty_like(self.buf), np.zeros_like(self.sbuf)
        else:
            self.sink.put(self.buf[: self.i].copy(), self.sbuf[: self.i].copy())
        self.i = 0

    def flush_due(self, now: int) -> None:
        if self.i and now - self.t_flush >= FLUSH_S * 1e9:
            self.flush(now)

    def finish(self) -> Recording:
        self.flush(time.monotonic_ns())
        self.stream.close()
        data, stamps = self.sink.close()
        rec = Recording(self.name, data, np.asarray(stamps))
        rec.meta = {"shape": list(data.shape[1:]), "dtype": str(data.dtype), "frames": len(rec),
                    "gaps": rec.gaps, "dropped": self.sink.dropped, "gap_list": rec.gap_list()[:GAP_LIST_MAX]}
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
        end = first.last_time + 1 if first.count else time.monotonic_ns()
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
            now = time.monotonic_ns()
            for t in tracks:  # frames of a quiet stream reach the disk within FLUSH_S too
                t.flush_due(now)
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
           timeout: float | None = None, queue_bytes: int = QUEUE_BYTES) -> dict[str, Recording]:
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
        Write the recording there (the layout of the module doc) as it comes, crash-safe; the
        returned arrays are then read-only memory maps of the files. None: keep it in memory.
    priority : int, optional
        SCHED_FIFO priority of the recording thread (0: time-shared; default conf.loop.rt_priority,
        as the loop's processes: on a loaded machine a time-shared recorder misses frames). The
        thread blocks on a semaphore between frames, so it takes no more CPU than it needs.
    stop : threading.Event, optional
        Set it to end the recording early (what was taken is kept).
    timeout : float, optional
        s: fail if a `frames` recording is not done by then (default: 10 s + 2 s per 1000 frames).
    queue_bytes : int
        With a folder: bytes of frames each stream's disk queue may hold before chunks are dropped
        (counted as ``dropped``, seen as gaps).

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
        if (sink_dir / "meta.json").exists():
            raise RTCError(f"{sink_dir}: already holds a recording; record into a new folder")
    prio = conf.loop.rt_priority if priority is None else int(priority)
    tracks: list[_Track] = []
    t0 = time.monotonic_ns()  # before the readers register: every frame they are woken for is after it
    try:
        for n in full:
            tracks.append(_Track(n, sink_dir, prio, queue_bytes))
        rec_thread = _Recorder(tracks, prio)
    except BaseException:
        for t in tracks:
            t.finish()
        raise
    first = tracks[0]
    rec_thread.t_start = t0
    meta = None
    if sink_dir is not None:  # first, atomically: a recorder killed from now on leaves a readable, partial recording
        meta = _base_meta(conf, {"frames": frames, "seconds": seconds}, t0)
        meta["streams"] = {t.name: _stream_entry(t.name, t.stream.shape, t.stream.dtype) for t in tracks}
        write_atomic(sink_dir / "meta.json", json.dumps(meta, indent=1))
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
    error = None
    if rec_thread.error is not None:
        error = f"record: {rec_thread.error}"
    elif frames is not None and len(recs[full[0]]) < frames and not (stop is not None and stop.is_set()):
        error = f"record: {full[0]} gave {len(recs[full[0]])} of {frames} frames within {limit:.0f} s"
    elif seconds is not None and rec_thread.ended_early and not (stop is not None and stop.is_set()):
        error = f"record: the recording of {seconds:g} s did not end within {limit:.0f} s"
    if meta is not None:
        _finish_meta(meta, recs, sink_dir, error, ended_early=rec_thread.ended_early)
    if error is not None:
        raise RTCError(error)
    return recs


def _base_meta(conf, requested: dict, t0: int) -> dict:
    return {
        "format": FORMAT, "version": VERSION, "complete": False,
        "layout": {"NAME.npy": "(N, *shape) frames", "NAME_stamps.npy": f"(N, {NSTAMP}) int64: " + ", ".join(STAMP_COLUMNS),
                   "complete": "false until the recorder closed the files cleanly (a killed recorder leaves "
                               "every flushed frame; the smaller of the two .npy counts is valid)"},
        "loop": conf.loop.name, "conf": str(getattr(conf, "path", "")) if "path" in conf else "",
        "rate_hz": conf.loop.rate_hz, "requested": requested, "started_ns": t0,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "streams": {},
    }


def _stream_entry(name: str, shape, dtype) -> dict:
    return {"file": f"{name}.npy", "stamps": f"{name}_stamps.npy", "shape": list(shape), "dtype": str(np.dtype(dtype))}


def _finish_meta(meta: dict, recs: dict[str, Recording], folder: Path, error: str | None,
                 ended_early: bool = False) -> None:
    """Rewrite meta.json atomically: complete, with the totals (the files are fsynced already)."""
    for name, rec in recs.items():
        meta["streams"][name] = {**meta["streams"].get(name, {}), **rec.meta}
        rec.meta = meta["streams"][name]
    meta.update(complete=True, ended_early=bool(ended_early), ended_ns=time.monotonic_ns(),
                gaps=int(sum(r.gaps for r in recs.values())),
                dropped=int(sum(r.meta.get("dropped", 0) for r in recs.values())))
    if error:
        meta["error"] = error
    write_atomic(folder / "meta.json", json.dumps(meta, indent=1))
    for rec in recs.values():
        rec.meta["complete"] = True


def save(conf, recs: dict[str, Recording], folder: str | Path) -> Path:
    """Write in-memory recordings to `folder` in the layout of the module doc; return the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = int(recs[next(iter(recs))].write_time_ns[0]) if recs and len(next(iter(recs.values()))) else 0
    meta = _base_meta(conf, {}, t0)
    for name, rec in recs.items():
        meta["streams"][name] = _stream_entry(name, rec.data.shape[1:], rec.data.dtype)
        for path, arr in ((folder / f"{name}.npy", rec.data), (folder / f"{name}_stamps.npy", rec.stamps)):
            with open(path, "wb") as f:
                np.save(f, np.asarray(arr))
                f.flush()
                os.fsync(f.fileno())
        rec.meta.update(shape=list(rec.data.shape[1:]), dtype=str(rec.data.dtype), frames=len(rec),
                        gaps=rec.gaps, gap_list=rec.gap_list()[:GAP_LIST_MAX])
        rec.meta.setdefault("dropped", 0)
    fsync_dir(folder)
    _finish_meta(meta, recs, folder, None)
    return folder


def read_meta(folder: str | Path) -> dict:
    """A recording's meta.json, checked (format, version); ``complete`` is False for a partial recording."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except FileNotFoundError:
        raise RTCError(f"{folder}: not a recording (no meta.json)") from None
    except json.JSONDecodeError as exc:
        raise RTCError(f"{folder}/meta.json: not JSON ({exc})") from None
    if meta.get("format") != FORMAT or meta.get("version") not in (1, VERSION):
        raise RTCError(f"{folder}/meta.json: format {meta.get('format')!r} version {meta.get('version')!r}; "
                       f"this reader knows {FORMAT!r} versions 1 and {VERSION}")
    meta.setdefault("complete", True)  # version 1 wrote meta.json last: a v1 recording with one is complete
    return meta


def _open_pair(data_path: Path, stamps_path: Path, mmap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Frames and stamps of one stream: the rows both files hold (a killed recorder may leave one ahead)."""
    try:
        data = np.load(data_path, mmap_mode="r" if mmap else None)
        stamps = np.load(stamps_path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise RTCError(f"{data_path.parent}: cannot read {data_path.name} or {stamps_path.name} ({exc})") from None
    n = min(len(data), len(stamps))
    return data[:n], np.array(stamps[:n], np.int64)


def load(folder: str | Path, mmap: bool = True) -> dict[str, Recording]:
    """Open a recording folder, complete or partial: name -> Recording (frames memory-mapped unless ``mmap=False``).

    The one reader of recordings. A partial recording (its recorder was killed) gives every frame
    flushed before the kill, with its stamps, and ``Recording.complete`` False.
    """
    folder = Path(folder)
    if (folder / "flight.json").is_file():  # a flight recorder's folder: its own reader (rtc.flight)
        from rtc.flight.reader import load as load_flight
        return load_flight(folder)
    meta = read_meta(folder)
    out = {}
    for name, m in meta["streams"].items():
        data, stamps = _open_pair(folder / m["file"], folder / m["stamps"], mmap)
        m = {**m, "complete": meta["complete"]}
        if not meta["complete"]:
            m.update(frames=len(stamps))
        rec = Recording(name, data, stamps, m)
        if not meta["complete"]:
            rec.meta.update(gaps=rec.gaps, gap_list=rec.gap_list()[:GAP_LIST_MAX])
        out[name] = rec
    return out
