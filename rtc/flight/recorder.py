"""The flight recorder: every frame of the chosen streams, continuously, in rotated compressed segments.

Layout under ``{run_dir}/flight/`` (`reader.load` opens it like any recording)::

    flight.json              format, loop, streams (shape, dtype), codec, provenance of the recorder
    STREAM/UTC.plfr          segments (`rtc.flight.segment`), one open per stream, rotated at
                             logger.rotate_mb or logger.rotate_s
    kept/UTC-REASON/         the frames around a trigger, as an ordinary recording (`rtc.ops.record`)

Frames are taken by one recording thread holding one semaphore on every stream (a
`streams.Reader`): it blocks until a frame is written, drains the semaphore, takes every frame
each stream's history ring holds since its last visit (`rtc.ops.record`'s per-stream reader),
then lets frames gather for `BATCH_S` before it waits again, so it wakes ~1/`BATCH_S` times a
second rather than once a frame, and loses nothing unless a ring (``logger.history`` frames)
fills meanwhile; a frame it could not take shows as a gap in ``cnt`` and is counted as lost.
They are handed, in chunks of ``logger.chunk_frames`` (or every `CHUNK_S`), to one writer thread that
compresses them (`rtc.flight.codec`) and appends them to the stream's open segment. The writer's
queue is bounded (`QUEUE_BYTES`): a chunk beyond it is dropped and its frames counted as lost.

Retention (`Retention`) removes the oldest segments first until the flight folder holds at most
``logger.keep_gb`` and nothing older than ``logger.keep_days``. With less than
``logger.min_free_gb`` free on its disk the recorder stops writing (``paused``: the frames are
counted, not kept) and says so, and starts again with 1.5 times that free; the loop never waits.
"""

from __future__ import annotations

import json
import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import streams
from rtc.durable import write_atomic
from rtc.errors import RTCError
from rtc.flight.segment import SUFFIX, SegmentWriter
from rtc.ops import record as rec

__all__ = ["FlightRecorder", "Retention", "flight_dir", "flight_streams", "FORMAT"]

FORMAT = "plwfs-rtc flight recorder"
CHUNK_S = 1.0            # s: a chunk is written at least this often, however few frames it holds
BATCH_S = 0.02           # s the recording thread lets frames gather in the rings between two visits
QUEUE_BYTES = 64 << 20   # raw bytes waiting for the writer; beyond, chunks are dropped (counted as lost)
RESUME_FACTOR = 1.5      # recording starts again with this many times logger.min_free_gb free


def flight_dir(conf) -> Path:
    return Path(conf.loop.run_dir) / "flight"


def flight_streams(conf) -> list[str]:
    """The conf's ``logger.flight_streams``, ``dmdisp`` standing for the loop's ``dm{NN}disp``."""
    dm = f"dm{conf.loop.dm_index:02d}disp"
    return [dm if n == "dmdisp" else n for n in conf.logger.flight_streams]


def _utc(t: float | None = None) -> str:
    t = time.time() if t is None else t
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime(t)) + f".{int((t % 1) * 1000):03d}Z"


@dataclass
class _Counters:
    frames: int = 0        # frames written to segments
    raw_bytes: int = 0
    bytes: int = 0         # compressed, with headers
    lost: int = 0          # dropped by a full queue
    paused: int = 0        # not kept while the disk was nearly full
    per_stream: dict = field(default_factory=dict)


class _StreamSink:
    """One stream's chunking and its open segment (rotated); `put` is called by the recording thread."""

    def __init__(self, owner: FlightRecorder, name: str, shape: tuple, dtype: np.dtype):
        self.owner, self.name, self.shape, self.dtype = owner, name, tuple(shape), np.dtype(dtype)
        self.folder = owner.root / name
        self.folder.mkdir(parents=True, exist_ok=True)
        self.parts: list[tuple[np.ndarray, np.ndarray]] = []
        self.held, self.t_part = 0, time.monotonic()
        self.seg: SegmentWriter | None = None
        self.seg_t0 = 0.0
        self.dropped = 0   # frames `rtc.ops.record._Track.finish` asks about (none: losses are `gaps`)
        self.gaps = 0      # frames the stream wrote that the recorder could not take
        self.last_cnt = -1

    # recording thread -------------------------------------------------------------------------
    def put(self, data: np.ndarray, stamps: np.ndarray) -> None:
        cnt = stamps[:, 0]
        if len(cnt):
            first = self.last_cnt if self.last_cnt >= 0 else cnt[0] - 1
            self.gaps += int(cnt[-1] - first) - len(cnt)
            self.last_cnt = int(cnt[-1])
        self.parts.append((data, stamps))  # `_Track.flush` hands over a buffer it no longer uses
        self.held += len(stamps)
        if self.held >= self.owner.chunk_frames or time.monotonic() - self.t_part >= CHUNK_S:
            self.hand_over()

    def hand_over_due(self) -> None:
        """Hand over what is held if it has waited `CHUNK_S` (a stream that went quiet)."""
        if self.parts and time.monotonic() - self.t_part >= CHUNK_S:
            self.hand_over()

    def hand_over(self) -> None:
        if not self.parts:
            return
        parts, self.parts, self.held, self.t_part = self.parts, [], 0, time.monotonic()
        self.owner.submit(self, parts)  # joined by the writer thread: the recording thread only takes frames

    def close(self) -> tuple[np.ndarray, np.ndarray]:  # `rtc.ops.record._Track.finish` asks for the frames kept
        self.hand_over()
        return np.empty((0, *self.shape), self.dtype), np.empty((0, 5), np.int64)

    # writer thread -----------------------------------------------------------------------------
    def write(self, parts: list[tuple[np.ndarray, np.ndarray]]) -> int:
        data = np.concatenate([p[0] for p in parts])
        stamps = np.concatenate([p[1] for p in parts])
        o = self.owner
        if self.seg is not None and (self.seg.bytes >= o.rotate_bytes or time.time() - self.seg_t0 >= o.rotate_s):
            self.rotate()
        if self.seg is None:
            self.seg_t0 = time.time()
            meta = {"stream": self.name, "shape": list(self.shape), "dtype": str(self.dtype),
                    "stamp_columns": list(rec.STAMP_COLUMNS), "mono_to_unix": o.mono_to_unix,
                    "loop": o.conf.loop.name, "provenance": o.provenance, "created": _utc(self.seg_t0)}
            path = self.folder / f"{_utc(self.seg_t0)}{SUFFIX}"
            self.seg = SegmentWriter(path, meta, o.codec, o.level)
        return self.seg.write(data, stamps)

    def rotate(self) -> None:
        if self.seg is not None:
            self.seg.close()
            self.seg = None


class FlightRecorder:
    """Record `names` continuously into ``{run_dir}/flight`` until `stop`; see the module doc.

    Parameters
    ----------
    conf : rtc.config.Section
        The loop's conf (``logger.*`` keys).
    names : list of str, optional
        Streams (short or full names); default `flight_streams`.
    root : Path, optional
        The flight folder (default `flight_dir`).
    provenance : dict, optional
        What this recorder runs (git commit, conf hash, calibration generation), in each segment.
    """

    def __init__(self, conf, names: list[str] | None = None, root: Path | None = None,
                 provenance: dict | None = None):
        lg = conf.logger
        self.conf, self.root = conf, Path(root) if root is not None else flight_dir(conf)
        self.codec, self.level, self.chunk_frames = lg.codec, lg.level, lg.chunk_frames
        self.rotate_bytes, self.rotate_s = int(lg.rotate_mb * 1e6), lg.rotate_s
        self.min_free = lg.min_free_gb * 1e9
        self.provenance = dict(provenance or {})
        self.mono_to_unix = time.time() - time.monotonic()
        self.names = rec.resolve_names(conf, names or flight_streams(conf))
        self.retention = Retention(self.root, lg.keep_gb, lg.keep_days)
        self.counters = _Counters()
        self.paused = False
        self.error: Exception | None = None
        self._q: queue.Queue = queue.Queue()
        self._queued = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader = None
        self._recorder: threading.Thread | None = None
        self.recorder_error: BaseException | None = None
        self._tracks: list = []
        self._writer = threading.Thread(target=self._write_loop, name="flight writer", daemon=True)

    # ------------------------------------------------------------------------- life
    def start(self) -> None:
        """Open the streams and start the recording and writer threads."""
        self.root.mkdir(parents=True, exist_ok=True)
        prio = max(self.conf.loop.rt_priority - 1, 0)  # below the loop's processes: it never delays them
        try:
            for n in self.names:
                t = rec._Track(n, None, prio)
                t.sink = _StreamSink(self, n, t.stream.shape, t.stream.dtype)
                self.counters.per_stream[n] = {"frames": 0, "raw_bytes": 0, "bytes": 0}
                self._tracks.append(t)
            self._reader = streams.Reader([t.stream for t in self._tracks])  # registered now: nothing after is lost
        except BaseException:
            for t in self._tracks:
                t.finish()
            raise
        self._recorder = threading.Thread(target=self._record, args=(prio, time.monotonic_ns()),
                                          name="flight recorder", daemon=True)
        self._write_index()
        self._writer.start()
        self._recorder.start()

    def _record(self, prio: int, t_start: int) -> None:
        rd = self._reader
        try:
            rec._set_priority(prio)
            while not self._stop.is_set():
                res = rd.wait(0.25)
                now = time.monotonic_ns()
                if res.status not in (streams.OK, streams.TIMEOUT):
                    names = ", ".join(s.name for s in (res.stream or []))
                    raise RTCError(f"stream {names} stopped ({res.status.name})")
                rd.drain()  # one visit takes every frame the posts announced
                for t in self._tracks:
                    if res.status == streams.OK:
                        t.take(t_start)
                    t.flush_due(now)
                    t.sink.hand_over_due()
                self._stop.wait(BATCH_S)
            for t in self._tracks:  # what the rings took since the last visit
                t.take(t_start)
        except BaseException as exc:
            self.recorder_error = exc
        finally:
            rd.close()

    def _write_index(self) -> None:
        index = {"format": FORMAT, "version": 1, "loop": self.conf.loop.name, "rate_hz": self.conf.loop.rate_hz,
                 "codec": self.codec, "level": self.level, "provenance": self.provenance, "started": _utc(),
                 "streams": {t.name: {"shape": list(t.stream.shape), "dtype": str(t.stream.dtype)}
                             for t in self._tracks}}
        write_atomic(self.root / "flight.json", json.dumps(index, indent=1))

    @property
    def alive(self) -> bool:
        """False once the recording thread ended (a stream stopped, or `stop`)."""
        return self._recorder is not None and self._recorder.is_alive()

    def stop(self) -> None:
        """End the recording: every frame taken reaches its segment, every segment is closed."""
        self._stop.set()
        if self._recorder is not None:
            self._recorder.join()
        for t in self._tracks:
            t.finish()  # hands the last frames to the writer
        self._q.put(None)
        if self._writer.is_alive():
            self._writer.join()
        for t in self._tracks:
            t.sink.rotate()

    # ------------------------------------------------------------------------- writing
    def submit(self, sink: _StreamSink, parts: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Queue a chunk (its parts: frames, stamps) for the writer, or count it lost (queue full)
        or paused (disk nearly full)."""
        nbytes, frames = sum(p[0].nbytes for p in parts), sum(len(p[1]) for p in parts)
        with self._lock:
            if self.paused:
                self.counters.paused += frames
                return
            if self._queued and self._queued + nbytes > QUEUE_BYTES:
                self.counters.lost += frames
                return
            self._queued += nbytes
        self._q.put((sink, parts, nbytes, frames))

    def _write_loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            sink, parts, nbytes, frames = item
            raw = nbytes + frames * 8 * len(rec.STAMP_COLUMNS)
            try:
                if self.error is None:
                    n = sink.write(parts)
                    for c in (self.counters.__dict__, self.counters.per_stream[sink.name]):
                        c["frames"] += frames
                        c["bytes"] += n
                        c["raw_bytes"] += raw
                else:
                    self.counters.lost += frames
            except OSError as exc:  # disk full, removed folder: said by `housekeeping`, the loop goes on
                self.error = exc
                self.counters.lost += frames
            with self._lock:
                self._queued -= nbytes

    # ------------------------------------------------------------------------- between frames
    def housekeeping(self) -> str | None:
        """Retention and the disk guard (call about once a second); a message when the state changed."""
        self.retention.enforce(keep={t.sink.seg.path for t in self._tracks if t.sink.seg is not None})
        free = shutil.disk_usage(self.root).free
        with self._lock:
            was = self.paused
            if not was and free < self.min_free:
                self.paused = True
            elif was and free >= self.min_free * RESUME_FACTOR:
                self.paused = False
            now = self.paused
        if now != was:
            if now:
                return (f"disk nearly full: {free / 1e9:.2f} GB free under {self.root} (< logger.min_free_gb "
                        f"{self.min_free / 1e9:g}); recording stopped, the loop goes on")
            return f"disk has {free / 1e9:.2f} GB free again; recording resumed"
        return None

    def stats(self) -> dict:
        c = self.counters
        gaps = sum(t.sink.gaps for t in self._tracks)
        return {"frames": c.frames, "bytes": c.bytes, "raw_bytes": c.raw_bytes, "lost": c.lost + gaps,
                "paused_frames": c.paused, "paused": int(self.paused),
                "ratio": c.raw_bytes / c.bytes if c.bytes else 0.0, "per_stream": c.per_stream}


class Retention:
    """Keep a flight folder to `keep_gb` and `keep_days`: the oldest segments go first."""

    def __init__(self, root: Path, keep_gb: float, keep_days: float):
        self.root, self.keep_bytes, self.keep_s = Path(root), keep_gb * 1e9, keep_days * 86400.0
        self.removed = 0

    def segments(self) -> list[tuple[float, int, Path]]:
        """(mtime, size, path) of every segment, oldest first."""
        out = []
        for p in self.root.glob(f"*/*{SUFFIX}"):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            out.append((st.st_mtime, st.st_size, p))
        return sorted(out)

    def enforce(self, keep: set[Path] = frozenset(), now: float | None = None) -> int:
        """Remove what is too old or beyond the size, never a segment in `keep` (open); return how many."""
        now = time.time() if now is None else now
        segs = self.segments()
        total = sum(s for _, s, _ in segs)
        gone = 0
        for mtime, size, path in segs:
            if path in keep:
                continue
            if total <= self.keep_bytes and now - mtime <= self.keep_s:
                break
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            total -= size
            gone += 1
        self.removed += gone
        return gone

