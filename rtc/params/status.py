"""A process's status block: state, counters, recent iteration times and heartbeat in shared memory.

Layout of ``/dev/shm/{loop}.{proc}.status`` (little-endian, offsets in bytes)::

    0    8s   magic b"RTCSTATE"
    8    u32  format version (1)
    12   u32  schema length S (JSON list of extra names, zero-padded to a multiple of 8)
    16   i64  owner pid
    24   u64  owner start time (clock ticks since boot)
    32   u64  started, CLOCK_MONOTONIC ns
    40   u64  loop_count: frames processed
    48   u64  missed_frames
    56   u64  heartbeat, CLOCK_MONOTONIC ns
    64   u64  state seqlock sequence (odd while state/reason are being written)
    72   u32  state code (index in STATES)
    76   u32  reason length in bytes
    80   240s reason, utf-8
    320  S    schema (extra names)
    320+S     float64[n_extra] extra values, then u64[1024] iteration times (ns) and u64[1024]
              tick times (CLOCK_MONOTONIC ns), both indexed by loop_count % 1024
    then      the missed-frame history (format 2): u64 missed_frames when the process first
              became "running", u64 its time (ns, 0 before), u64 samples taken K, u64 spare,
              then SAMPLES pairs (u64 time ns, u64 missed_frames), sample k at k % SAMPLES

The history gives "missed since running" and "missed over the last 10 s"
(``snapshot()['missed_running']``, ``['missed_10s']``): the baseline is taken by `set_state` the
first time the state is "running" (``RTProcess.running_now``); a sample is appended at most once
per `SAMPLE_PERIOD_NS` by `sample`, which the Python loop's `tick` and `heartbeat` call and a
compiled loop's housekeeping must call (``rt.status.sample()``, cheap when not due).

One writer (the owning process); readers take no lock. Counters and rings are read without
a seqlock: a snapshot may mix a tick with the next one, which statistics do not notice.
"""

from __future__ import annotations

import json
import os
import struct
import time
from typing import NamedTuple

import numpy as np

from rtc.params import segment as seg
from rtc.params.errors import ParamError

__all__ = ["StatusBlock", "StatusViews", "STATES", "RING", "WORD_LOOP", "WORD_MISSED", "WORD_BEAT", "SAMPLES",
           "SAMPLE_PERIOD_NS", "RECENT_S", "frame_rate", "missed_since"]

MAGIC = b"RTCSTATE"
FORMAT = 2
STATES = ("starting", "waiting", "running", "open", "stopped", "error", "held")  # append only: codes are stored
RING = 1024
HEADER = 320
REASON_MAX = 240
_LOOP, _MISSED, _BEAT, _SSEQ = 5, 6, 7, 8  # u64 indices
WORD_LOOP, WORD_MISSED, WORD_BEAT = _LOOP, _MISSED, _BEAT  # for compiled writers (rtc.fast.prims.tick)
_STATE = struct.Struct("<II")  # at 72: code, reason length
_now = time.monotonic_ns
SAMPLES = 32                     # missed-frame samples kept (~30 s at one a second)
SAMPLE_PERIOD_NS = 1_000_000_000
RECENT_S = 10.0                  # the window of snapshot()["missed_10s"]
_H_BASE, _H_BASE_T, _H_K = 0, 1, 2  # u64 indices in the history region
_HIST_WORDS = 4 + 2 * SAMPLES


def missed_since(samples: np.ndarray, missed_now: int, now_ns: int, window_ns: int,
                 stale_ns: int = 5 * SAMPLE_PERIOD_NS) -> tuple[int | None, float]:
    """Frames missed over the last ``window_ns``, from (time ns, missed) samples.

    Parameters
    ----------
    samples : ndarray (k, 2) of int64
        The samples held, any order (time ns, missed_frames at that time).
    missed_now : int
        missed_frames now.
    now_ns, window_ns : int
        Time of the reading and the window, ns.
    stale_ns : int
        A reference sample older than the window by more than this means the process stopped
        sampling: the answer is unknown.

    Returns
    -------
    (int or None, float)
        Frames missed since the newest sample at least ``window_ns`` old (or, for a history
        younger than the window, since the oldest sample), and the span it covers in s; (None, 0)
        without a sample or with a stale one.
    """
    if len(samples) == 0:
        return None, 0.0
    old = samples[samples[:, 0] <= now_ns - window_ns]
    ref = old[np.argmax(old[:, 0])] if len(old) else samples[np.argmin(samples[:, 0])]
    span = max(now_ns - int(ref[0]), 0)
    if span > window_ns + stale_ns:  # no sample for a while: the process does not sample (unknown)
        return None, 0.0
    return max(int(missed_now - ref[1]), 0), span / 1e9


def frame_rate(times: np.ndarray, n: int, started_ns: int, now_ns: int, window_ns: int = 1_000_000_000) -> float:
    """Frames per second over the last ``window_ns`` (or the span of a full ring, if shorter).

    Parameters
    ----------
    times : ndarray of int64
        Tick times held in the ring (CLOCK_MONOTONIC ns), any order.
    n : int
        Ticks since creation (the ring holds the last ``min(n, RING)``).
    started_ns, now_ns : int
        Creation time of the block and the time of the reading, ns.

    Returns
    -------
    float
        Hz; falls to 0 within one window once the ticks stop.
    """
    if len(times) == 0:
        return 0.0
    start = now_ns - window_ns
    # a full ring may span less than the window: count from its oldest tick; a young block from its birth
    start = max(start, int(times.min()) if n > len(times) else started_ns)
    span = now_ns - start
    return float(np.count_nonzero(times > start)) * 1e9 / span if span > 0 else 0.0


class StatusViews(NamedTuple):
    """int64/float64 numpy views of a status block, for compiled writers (`rtc.fast.prims.tick`)."""

    words: np.ndarray   # int64 header words (WORD_LOOP, WORD_MISSED, WORD_BEAT)
    ring_iter: np.ndarray  # int64[RING] iteration times, ns
    ring_time: np.ndarray  # int64[RING] tick times, CLOCK_MONOTONIC ns
    extras: np.ndarray  # float64[n_extra], in the order of ``extra``


class StatusBlock(seg.SharedBlock):
    """Status of one process, written by it once per frame and read by anyone."""

    def __init__(self, loop: str, proc: str, path: str, fd: int, mm, extra: tuple[str, ...], owner: bool):
        super().__init__(loop, proc, path, fd, mm, owner)
        self.extra = extra
        schema_len = struct.unpack_from("<I", mm, 12)[0]
        off = HEADER + schema_len
        n = len(extra)
        # memoryviews for the per-frame path (item stores cost ~50 ns, no allocation)
        self._q = memoryview(mm)[:HEADER].cast("Q")
        self._ex = memoryview(mm)[off:off + 8 * n].cast("d")
        self._ri = memoryview(mm)[off + 8 * n:off + 8 * (n + RING)].cast("Q")
        self._rt = memoryview(mm)[off + 8 * (n + RING):off + 8 * (n + 2 * RING)].cast("Q")
        h0 = off + 8 * (n + 2 * RING)
        self._h = memoryview(mm)[h0:h0 + 8 * _HIST_WORDS].cast("Q")
        self._next_sample = 0
        self._exi = {name: i for i, name in enumerate(extra)}
        self._views = (self._q, self._ex, self._ri, self._rt, self._h)

    # ------------------------------------------------------------------ life cycle
    @classmethod
    def create(cls, loop: str, proc: str, extra: tuple[str, ...] | list[str] = ()) -> StatusBlock:
        """Create (or replace a dead process's) status block for ``loop.proc``, in state "starting".

        Parameters
        ----------
        loop, proc : str
            Loop and process names.
        extra : sequence of str
            Names of process-specific float values (``set_extra``), e.g. ``("residual_rms",)``.
        """
        extra = tuple(extra)
        if len(set(extra)) != len(extra) or not all(isinstance(e, str) and e for e in extra):
            raise ParamError(f"{loop}.{proc}: status extra names must be distinct non-empty strings, got {extra!r}")
        path = seg.block_path(loop, proc, "status")
        schema = seg.pack_json(list(extra))
        size = HEADER + len(schema) + 8 * (len(extra) + 2 * RING + _HIST_WORDS)

        def fill(mm):
            pid = os.getpid()
            seg.OWNER.pack_into(mm, 0, MAGIC, FORMAT, len(schema), pid, seg.pid_start_ticks(pid), _now())
            struct.pack_into("<Q", mm, 8 * _BEAT, _now())
            mm[HEADER:HEADER + len(schema)] = schema

        fd, mm = seg.create_segment(path, size, fill, f"status block {loop}.{proc}")
        return cls(loop, proc, path, fd, mm, extra, owner=True)

    @classmethod
    def open(cls, loop: str, proc: str) -> StatusBlock:
        """Open the status block of ``loop.proc``; ParamError naming the running processes if absent."""
        path = seg.block_path(loop, proc, "status")
        fd, mm = seg.open_segment(path, MAGIC, FORMAT, loop, proc, "status")
        schema_len = struct.unpack_from("<I", mm, 12)[0]
        extra = tuple(json.loads(bytes(mm[HEADER:HEADER + schema_len]).rstrip(b"\0")))
        return cls(loop, proc, path, fd, mm, extra, owner=False)

    def views(self) -> StatusViews:
        """Numpy views of the header, the rings and the extras (independent of this object's views;
        drop them before `close`)."""
        mm = self._mm
        off = HEADER + struct.unpack_from("<I", mm, 12)[0]
        n = len(self.extra)
        return StatusViews(np.frombuffer(mm, np.int64, HEADER // 8, 0),
                           np.frombuffer(mm, np.int64, RING, off + 8 * n),
                           np.frombuffer(mm, np.int64, RING, off + 8 * (n + RING)),
                           np.frombuffer(mm, np.float64, n, off))

    # ------------------------------------------------------------------ writing (owner)
    def tick(self, iteration_ns: int, missed: int = 0) -> None:
        """Record one processed frame: its iteration time (ns) and frames missed before it.

        Cheap (a few plain stores into the mapped block; no allocation): call it every frame.
        """
        now = _now()
        q = self._q
        n = q[_LOOP]
        i = n & (RING - 1)
        self._ri[i] = iteration_ns
        self._rt[i] = now
        q[_LOOP] = n + 1
        if missed:
            q[_MISSED] += missed
        q[_BEAT] = now
        if now >= self._next_sample:
            self.sample(now)

    def heartbeat(self) -> None:
        """Refresh the heartbeat while blocked with no frames (so the process is seen alive)."""
        now = _now()
        self._q[_BEAT] = now
        if now >= self._next_sample:
            self.sample(now)

    def sample(self, now: int | None = None) -> None:
        """Append (now, missed_frames) to the missed-frame history, at most once per `SAMPLE_PERIOD_NS`.

        Cheap when not due (one comparison): call it from any periodic place of the process (a
        compiled loop's housekeeping; the Python loop's `tick` and `heartbeat` call it already).
        """
        now = _now() if now is None else now
        if now < self._next_sample:
            return
        self._next_sample = now + SAMPLE_PERIOD_NS
        h = self._h
        k = h[_H_K]
        i = 4 + 2 * (k % SAMPLES)
        h[i] = now
        h[i + 1] = self._q[_MISSED]
        h[_H_K] = k + 1  # after the pair: a reader takes only complete samples

    def set_extra(self, name: str, value: float) -> None:
        """Store a process-specific value declared in ``extra`` (e.g. residual RMS)."""
        try:
            self._ex[self._exi[name]] = float(value)
        except KeyError:
            raise ParamError(f"{self.loop}.{self.proc} status has no extra {name!r} "
                             f"(declared: {', '.join(self.extra) or 'none'})") from None

    def set_state(self, state: str, reason: str = "") -> None:
        """Set the process state (one of ``STATES``) and a one-line reason (truncated to 240 bytes)."""
        if state not in STATES:
            raise ParamError(f"{self.loop}.{self.proc}: state {state!r} is not one of {', '.join(STATES)}")
        raw = str(reason).encode()[:REASON_MAX].decode(errors="ignore").encode()
        q = self._q
        if state == "running" and self._h[_H_BASE_T] == 0:  # the baseline of "missed since running"
            self._h[_H_BASE] = q[_MISSED]
            self._h[_H_BASE_T] = _now()
            self._next_sample = 0
            self.sample()
        q[_SSEQ] += 1
        _STATE.pack_into(self._mm, 72, STATES.index(state), len(raw))
        self._mm[80:80 + len(raw)] = raw
        q[_SSEQ] += 1
        q[_BEAT] = _now()

    # ------------------------------------------------------------------ reading (anyone)
    def _state(self) -> tuple[str, str]:
        q = self._q
        for _attempt in range(1000):
            s1 = q[_SSEQ]
            if not s1 & 1:
                code, n = _STATE.unpack_from(self._mm, 72)
                reason = bytes(self._mm[80:80 + min(n, REASON_MAX)])
                if q[_SSEQ] == s1:
                    break
            time.sleep(0)
        else:  # the owner died inside set_state
            code, reason = STATES.index("error"), b"status block left mid-update"
        state = STATES[code] if code < len(STATES) else "error"
        return state, reason.decode(errors="replace")

    @property
    def loop_count(self) -> int:
        """Frames processed so far."""
        return self._q[_LOOP]

    def tick_times(self) -> np.ndarray:
        """CLOCK_MONOTONIC ns of the last up to `RING` frames processed, oldest first."""
        n = self._q[_LOOP]
        k = min(n, RING)
        t = np.array(self._rt[:k], dtype=np.int64)
        return np.sort(t)

    def snapshot(self) -> dict:
        """JSON-ready status, as the gateway publishes it.

        Returns
        -------
        dict
            ``pid``, ``alive`` (the owner still runs), ``state``, ``reason``, ``loop_count``,
            ``missed_frames``, ``heartbeat_age_s`` (s), ``rate_hz`` (frames over the last ~1 s;
            the ring's span when it covers less), ``iter_us_median``, ``iter_us_p99``,
            ``iter_us_max`` (us, over the last up to 1024 frames; None before any),
            ``extra`` {name: value}, ``started_ns`` (CLOCK_MONOTONIC ns), ``uptime_s`` (s),
            ``running_ns`` (CLOCK_MONOTONIC ns when the state was first "running"; None before),
            ``running_s`` (s since the state was first "running"; None before), ``missed_running``
            (frames missed since then; None before), ``missed_10s`` (frames missed over the last
            `RECENT_S`, or since running when younger; None without a history sample) and
            ``missed_10s_span_s`` (s the latter covers).
        """
        pid, ticks, started = struct.unpack_from("<qQQ", self._mm, 16)
        state, reason = self._state()
        q = self._q
        n, missed, beat = q[_LOOP], q[_MISSED], q[_BEAT]
        now = _now()
        k = min(n, RING)
        iters = np.array(self._ri[:k], dtype=np.float64) / 1e3 if k else np.zeros(0)
        times = np.array(self._rt[:k], dtype=np.int64) if k else np.zeros(0, np.int64)
        rate = frame_rate(times, n, started, now)
        h = self._h
        base, base_t, ks = h[_H_BASE], h[_H_BASE_T], min(h[_H_K], SAMPLES)
        pairs = np.array(h[4:4 + 2 * ks], dtype=np.int64).reshape(ks, 2)
        if base_t:  # samples before the baseline (none, as sample() runs from set_state) never count
            pairs = np.vstack([pairs[pairs[:, 0] >= base_t], [[base_t, base]]])
        recent, span = missed_since(pairs, missed, now, int(RECENT_S * 1e9)) if base_t else (None, 0.0)
        return {
            "pid": pid,
            "alive": seg.pid_alive(pid, ticks),
            "state": state,
            "reason": reason,
            "loop_count": n,
            "missed_frames": missed,
            "heartbeat_age_s": max(now - beat, 0) / 1e9,
            "rate_hz": rate,
            "iter_us_median": float(np.median(iters)) if k else None,
            "iter_us_p99": float(np.percentile(iters, 99)) if k else None,
            "iter_us_max": float(iters.max()) if k else None,
            "extra": {name: float(self._ex[i]) for i, name in enumerate(self.extra)},
            "started_ns": started,
            "uptime_s": (now - started) / 1e9,
            "running_ns": base_t or None,
            "running_s": (now - base_t) / 1e9 if base_t else None,
            "missed_running": max(missed - base, 0) if base_t else None,
            "missed_10s": recent,
            "missed_10s_span_s": span,
        }
