"""Republishing one shared-memory stream on ``rtc/{loop}/stream/{name}``, in a thread.

The thread blocks on its own stream reader's semaphore (posix_ipc waits release the GIL), reads
the frames it needs and hands them to a `Batcher`. It opens the stream when it appears,
re-opens it when its writer dies or re-creates it, and never touches the loop's processes: a
slow gateway only makes the gateway miss frames, which the messages' counters then show.
"""

from __future__ import annotations

import threading

import zenoh

import streams
from rtc.gateway.batcher import Batcher
from rtc.gateway.keys import stream_key
from rtc.gateway.settings import StreamSpec

__all__ = ["StreamPublisher", "resolve_stream"]

_WAIT_S = 0.2  # s, longest block on the semaphore, so stop requests are seen quickly
_RETRY_S = 0.5  # s, between attempts to open a stream that does not exist yet


def resolve_stream(loop: str, name: str) -> "streams.Stream | None":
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

    def run(self) -> None:
        try:
            while not self._halt.is_set():
                stream = resolve_stream(self.loop, self.spec.name)
                if stream is None:
                    self._halt.wait(_RETRY_S)
                    continue
                try:
                    self._pump(stream)
                finally:
                    stream.close()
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

    def _pump(self, stream: "streams.Stream") -> None:
        self._base_frames, self._base_gaps = self.frames_sent, self.gaps
        batcher = Batcher(self.spec, stream.name, tuple(stream.shape), stream.dtype)
        reader = streams.Reader(stream)
        try:
            while not self._halt.is_set():
                res = reader.wait(_WAIT_S)
                if res.status is streams.TIMEOUT:
                    self._send(batcher.flush(), batcher)  # the stream paused: do not sit on frames
                    continue
                if res.status is not streams.OK:  # writer dead or stream re-created: re-open from scratch
                    break
                if not batcher.wants(stream.cnt):
                    continue
                stamp = stream.read_into(batcher.row)
                self._send(batcher.push(stamp.cnt, stamp.write_time_ns, stamp.source_cnt), batcher)
            self._send(batcher.flush(), batcher)
        finally:
            reader.close()
