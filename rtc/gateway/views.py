"""Images for viewers: the latest frame of a loop stream, published at a few Hz and on request.

A live page wants the camera frame and the DM map a few times a second, whatever the loop's
rate, and a static channel (an injection written once) as well as a busy one. So, beside the
frame-counted republishing of ``zenoh.streams`` (rtc/gateway/streampub.py):

- every stream of ``conf.dashboard.views``, and every channel of the loop's DM as ``dmdispCC``
  (the channel a page shows), is published on ``rtc/{loop}/stream/{name}`` at
  ``conf.dashboard.image_hz``, the latest frame, when it is new or at least once a second (so a
  viewer that joins late gets a static frame within a second); only while a subscriber matches
  (zenoh matching status): with no dashboard open this costs one check per view and tick;
- a get on ``rtc/{loop}/view/{name}`` answers the latest frame of any stream of the loop, e.g.
  a DM channel chosen on the page, or the dark.

Names: a loop stream without its prefix (``wfsim`` is ``{loop}_wfsim``), ``dmdisp`` for the loop's
DM (``dm{NN}disp``), ``dmdispCC`` for one of its channels. Nothing else is served. The messages
are those of `rtc.gateway.streamcodec` with ``mode`` ``"view"`` and ``count`` 1.
"""

from __future__ import annotations

import json
import re
import threading
import time
from typing import Any

import numpy as np
import zenoh

import streams
from rtc.gateway import streamcodec
from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import check_chunk, stream_key, view_key
from rtc.runtime.osthread import name_os_thread

__all__ = ["resolve_view", "read_view", "published_views", "ViewPublisher", "register", "aimed_at"]

_DM_CHANNEL = re.compile(r"dmdisp(\d\d)")
_KEEPALIVE_S = 1.0  # s, longest time between two messages of a view that a subscriber watches


def aimed_at(key: str, kind: str) -> bool:
    """True if query key `key` is ``rtc/{loop}/{kind}/...`` with `kind` spelled out (not a wildcard)."""
    parts = key.split("/")
    return len(parts) == 4 and parts[2] == kind


def published_views(conf: Any) -> list[str]:
    """The views `ViewPublisher` publishes: ``conf.dashboard.views``, then the DM channels not among them."""
    from rtc.runtime.proc import nchannels

    names = list(conf.dashboard.views)
    return names + [c for c in (f"dmdisp{k:02d}" for k in range(nchannels(conf))) if c not in names]


def resolve_view(conf: Any, name: str) -> str:
    """The shared-memory stream of view `name` (see the module doc).

    Raises
    ------
    GatewayError
        `name` is not a valid key chunk, or names a DM channel that does not exist.
    """
    from rtc.runtime.proc import dm_channel, dm_output

    check_chunk("view", name)
    if name == "dmdisp":
        return dm_output(conf)
    m = _DM_CHANNEL.fullmatch(name)
    if m:
        try:
            return dm_channel(conf, int(m.group(1)))
        except ValueError as exc:
            raise GatewayError(f"view {name!r}: {exc}") from None
    return f"{conf.loop.name}_{name}"


class _Source:
    """One view's stream, opened when it appears and re-opened when its writer re-creates it."""

    def __init__(self, stream_name: str):
        self.stream_name = stream_name
        self._s: streams.Stream | None = None
        self._lock = threading.Lock()  # the publisher thread and zenoh's query threads both read

    def read(self) -> tuple[Any, np.ndarray] | None:
        """(stamp, frame copy) of the latest frame, or None if the stream is not there."""
        with self._lock:
            for _ in range(2):  # a re-created stream: re-open once
                if self._s is None:
                    try:
                        self._s = streams.open(self.stream_name)
                    except streams.StreamError:
                        return None
                if self._s.obsolete:  # re-created by its writer: open the new one
                    self.close_locked()
                    continue
                try:
                    frame = self._s.read()  # a copy with its stamp
                    return frame, frame.data
                except streams.StreamError:
                    self.close_locked()
            return None

    def close_locked(self) -> None:
        if self._s is not None:
            self._s.close()
            self._s = None

    def close(self) -> None:
        with self._lock:
            self.close_locked()


def _message(name: str, stream_name: str, seq: int, frame: Any, data: np.ndarray) -> bytes:
    header = {"stream": stream_name, "name": name, "mode": "view", "seq": seq, "first_cnt": int(frame.cnt),
              "step": 1, "first_time_ns": int(frame.write_time_ns), "last_time_ns": int(frame.write_time_ns),
              "first_source_cnt": int(frame.source_cnt), "gap": None}
    return streamcodec.encode(header, data[None])


def read_view(conf: Any, name: str, sources: dict[str, _Source]) -> bytes:
    """The message of the latest frame of view `name` (sources caches the opened streams).

    Raises
    ------
    GatewayError
        Unknown name, or the stream does not exist (now).
    """
    stream_name = resolve_view(conf, name)
    src = sources.setdefault(stream_name, _Source(stream_name))
    got = src.read()
    if got is None:
        raise GatewayError(f"view {name!r}: no stream {stream_name} in loop {conf.loop.name!r} (not written yet?)")
    frame, data = got
    return _message(name, stream_name, 0, frame, data)


class ViewPublisher(threading.Thread):
    """Publishes the views of `published_views` at ``conf.dashboard.image_hz`` until `stop`."""

    def __init__(self, session: zenoh.Session, conf: Any, stop: threading.Event):
        super().__init__(name="views", daemon=True)
        self.conf = conf
        self._halt = stop
        self.period = 1.0 / float(conf.dashboard.image_hz)
        self.views = [(n, _Source(resolve_view(conf, n))) for n in published_views(conf)]
        self._pubs = [session.declare_publisher(stream_key(conf.loop.name, n)) for n, _ in self.views]
        self.messages = 0
        self.error: str | None = None

    def run(self) -> None:
        name_os_thread(self.name)
        seq = [0] * len(self.views)
        last = [(-1, 0.0)] * len(self.views)  # (frame counter, time) of each view's last message
        next_tick = time.monotonic()
        try:
            while not self._halt.is_set():
                now = time.monotonic()
                for i, ((name, src), pub) in enumerate(zip(self.views, self._pubs)):
                    if not pub.matching_status.matching:
                        continue  # nobody watches: read nothing
                    got = src.read()
                    if got is None:
                        continue
                    frame, data = got
                    if frame.cnt == last[i][0] and now - last[i][1] < _KEEPALIVE_S:
                        continue
                    pub.put(_message(name, src.stream_name, seq[i], frame, data))
                    seq[i] += 1
                    self.messages += 1
                    last[i] = (frame.cnt, now)
                next_tick += self.period
                delay = next_tick - time.monotonic()
                if delay < 0:
                    next_tick, delay = time.monotonic(), 0.0
                self._halt.wait(delay)
        except Exception as exc:  # keep the gateway serving; say why the images stopped
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            for pub in self._pubs:
                pub.undeclare()
            for _, src in self.views:
                src.close()

    def undeclare(self) -> None:
        """Stop and join (the gateway's clean-up calls this like a zenoh undeclare)."""
        self._halt.set()
        self.join(timeout=1.0)


class _Queryable:
    """The ``rtc/{loop}/view/*`` queryable and the streams it opened."""

    def __init__(self, session: zenoh.Session, conf: Any):
        self.conf = conf
        self.sources: dict[str, _Source] = {}
        self._lock = threading.Lock()
        self._q = session.declare_queryable(view_key(conf.loop.name, "*"), self._answer)

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if not aimed_at(key, "view"):
            return  # a wildcard query for something else (rtc/{loop}/*/telemetry): not ours to answer
        name = key.rsplit("/", 1)[-1]
        try:
            with self._lock:
                msg = read_view(self.conf, name, self.sources)
            query.reply(view_key(self.conf.loop.name, name), msg)
        except GatewayError as exc:
            query.reply_err(json.dumps({"error": str(exc), "key": key}))
        except Exception as exc:  # never kill zenoh's thread silently
            query.reply_err(json.dumps({"error": f"gateway error: {type(exc).__name__}: {exc}", "key": key}))

    def undeclare(self) -> None:
        self._q.undeclare()
        with self._lock:
            for src in self.sources.values():
                src.close()


def register(session: zenoh.Session, settings: Any, stop: threading.Event) -> list[Any]:
    """Start the view publisher and declare the view queryable; return them (each has ``undeclare``)."""
    conf = settings.conf
    if conf is None:
        return []
    pub = ViewPublisher(session, conf, stop)
    pub.start()
    return [pub, _Queryable(session, conf)]
