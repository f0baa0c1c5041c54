"""Republishing one shared-memory stream on ``rtc/{loop}/stream/{name}``, in a thread.

The thread blocks on its own stream reader's semaphore (posix_ipc waits release the GIL), reads
the frames it needs and hands them to a `Batcher`. It opens the stream when it appears,
re-opens it when its writer dies or re-creates it, and never touches the loop's processes.

In batch mode it reads the stream's history (`streams.Stream.read_history`): every frame since
the last one it published, so a late gateway loses nothing unless it falls more than the
history's depth behind (the loss is then exact, in the messages' ``gap`` and the gateway's
``stream_gaps``). With a history it also paces itself: after a read it sleeps until the batch
should be full (at the frame period measured off the write times; at most `PACE_MAX_S` and a
quarter of the history), instead of waking at every frame: one wake-up per message. A stream
created without history is read as before (the latest frame at each wake-up; frames overwritten
meanwhile are gaps).

It reads and publishes only while a subscriber matches its key (zenoh's matching status, checked
every `MATCH_EVERY_S`): with nobody listening it neither opens the stream nor wakes on its
frames. A subscriber that comes gets the frames from then on (batches: from the frame after
the one current when it came); one that goes stops the reading within `MATCH_EVERY_S`.
"""

from __future__ import annotations

import threading
import time

import zenoh

import streams
from rtc.gateway.batcher import Batcher
from rtc.gateway.keys import stream_key
from rtc.gateway.settings import StreamSpec
from rtc.runtime.osthread import name_os_thread

__all__ = ["StreamPublisher", "resolve_stream"]

_WAIT_S = 0.2  # s, longest block on the semaphore, so stop requests are seen quickly
_RETRY_S = 0.5  # s, between attempts to open a stream that does not exist yet
PACE_MAX_S = 0.1  # s, longest sleep between two history reads of a batch stream (a 100-frame batch at 1 kHz)
_PACE_MIN_S = 0.002  # s, shorter sleeps are not worth it: wait for the next frame instead
MATCH_EVERY_S = 0.2  # s, between two checks that a subscriber still matches


def resolve_stream(loop: str, name: str) -> streams.Stream | None:
    """Open ``{loop}_{name}``, else ``{name}`` (e.g. ``dm00disp``); None if neither exists."""
    for candidate in (f"{loop}_{name}", name):
        try:
            return streams.open(candidate)
        except streams.StreamNotFoundError:
            continue
    return None


class StreamPublisher(threading.Thread):
    """Publishes one stream per its `StreamSpec` until `stop` is set.

    Parameters
    ----------
    session : zenoh.Session
        The gateway's session.
    loop : str
        Loop name.
    spec : StreamSpec
        Which stream, decimated or batched.
    stop : threading.Event
        Set to end the thread (it exits within about 0.2 s).
    """

    def __init__(self, session: zenoh.Session, loop: str, spec: StreamSpec, stop: threading.Event):
        super().__init__(name=f"stream-{spec.name}", daemon=True)
        self.spec = spec
        self.loop = loop
        self._halt = stop
        self._pub = session.declare_publisher(stream_key(loop, spec.name))
        self.messages = 0
        self.frames_sent = 0
        self.gaps = 0
        self.error: str | None = None
        self._from_start = False  # the stream was re-created: every frame of the new one is news
        self._checked = 0.0  # monotonic time of the last matching check
        self._watched = False

    @property
    def watching(self) -> bool:
        """The last answer of `watched` (does not ask zenoh): the publisher reads the stream only while True."""
        return self._watched

    def watched(self, now: float | None = None) -> bool:
        """True while a subscriber matches (asked of zenoh at most every `MATCH_EVERY_S`)."""
        now = time.monotonic() if now is None else now
        if now - self._checked >= MATCH_EVERY_S:
            self._checked, self._watched = now, bool(self._pub.matching_status.matching)
        return self._watched

    def run(self) -> None:
        name_os_thread(self.name)
        try:
            while not self._halt.is_set():
                if not self.watched():
                    self._halt.wait(MATCH_EVERY_S)  # nobody listens: read nothing
                    continue
                stream = resolve_stream(self.loop, self.spec.name)
                if stream is None:
                    self._halt.wait(_RETRY_S)
                    continue
                try:
                    self._pump(stream)
                finally:
                    stream.close()
                if self._watched:
                    self._halt.wait(_RETRY_S)  # writer dead or stream re-created: give it time to come back
        except Exception as exc:  # keep the gateway serving params and telemetry; report it in status
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._pub.undeclare()

    def _send(self, messages: list[bytes], batcher: Batcher) -> None:
        for m in messages:
            self._pub.put(m)
            self.messages += 1
        self.frames_sent, self.gaps = self._base_frames + batcher.frames_sent, self._base_gaps + batcher.gaps

    def _pump(self, stream: streams.Stream) -> None:
        self._base_frames, self._base_gaps = self.frames_sent, self.gaps
        batcher = Batcher(self.spec, stream.name, tuple(stream.shape), stream.dtype, seq=self.messages)
        reader = streams.Reader(stream)
        try:
            if self.spec.mode == "batch":
                self._pump_batches(stream, reader, batcher)
            else:
                self._pump_decimated(stream, reader, batcher)
            self._send(batcher.flush(), batcher)
        finally:
            reader.close()

    def _pump_decimated(self, stream: streams.Stream, reader: streams.Reader, batcher: Batcher) -> None:
        while not self._halt.is_set() and self.watched():
            res = reader.wait(_WAIT_S)
            if res.status is streams.TIMEOUT:
                self._send(batcher.flush(), batcher)  # the stream paused: do not sit on frames
                continue
            if res.status is not streams.OK:  # writer dead or stream re-created: re-open from scratch
                return
            if not batcher.wants(stream.cnt):
                continue
            stamp = stream.read_into(batcher.row)
            self._send(batcher.push(stamp.cnt, stamp.write_time_ns, stamp.source_cnt), batcher)

    def _pump_batches(self, stream: streams.Stream, reader: streams.Reader, batcher: Batcher) -> None:
        # frames written before the gateway came are not its to send; a re-created stream's are
        self._after = 0 if self._from_start else stream.cnt
        self._from_start = False
        self._last = (0, self._after)  # write time (ns) and counter of the newest frame read
        self._period = 0.0  # s between frames, estimated from their write times
        while not self._halt.is_set() and self.watched():
            res = reader.wait(_WAIT_S)
            if res.status is streams.TIMEOUT:
                self._send(batcher.flush(), batcher)  # the stream paused: do not sit on frames
                continue
            if res.status is streams.WRITER_DEAD:  # its history stays; a new writer may go on with it
                self._read_all(stream, batcher)
                self._send(batcher.flush(), batcher)
                continue
            if res.status is not streams.OK:  # re-created or removed: the rest of the old one, then re-open
                self._read_all(stream, batcher)
                self._from_start = True
                return
            reader.drain()  # the posts of the frames read below
            self._read_all(stream, batcher)
            if stream.history and self._period > 0:
                frames = max(batcher.spec.size - batcher.filled, 1)
                pace = min(PACE_MAX_S, frames * self._period, stream.history * self._period / 4)
                if pace >= _PACE_MIN_S:
                    self._halt.wait(pace)

    def _read_all(self, stream: streams.Stream, batcher: Batcher) -> None:
        """Every frame since the last one read, a batch's worth at a time, into messages."""
        while True:
            room = len(batcher.free_rows)
            got = stream.read_history(self._after, batcher.free_rows, batcher.free_stamps)
            if got.count:
                t = int(batcher.free_stamps[got.count - 1, 1])  # write time of the newest
                t0, c0 = self._last
                if t0 and got.last > c0:
                    self._period = (t - t0) / (got.last - c0) / 1e9
                self._last = (t, got.last)
                self._send(batcher.commit(got.first, got.count), batcher)
            self._after = got.last
            if got.count < room:
                return
