"""One websocket message per page refresh: the Bokeh server's document changes sent together.

Bokeh's server sends every change of a model property (a Div's text, a table's data, a stream
of rows) as a PATCH-DOC message of its own, and each message builds a serializer over every
model of the document (about 340 on the dashboard's page): the cost of a refresh is (changes) x
(models), and it was most of the dashboard server's CPU with a browser on the page. The PATCH-DOC
message carries a list of events, so `install` makes the server send the changes of one
document-locked callback (a page refresh, a control's answer) as one message per connection, in
the order they were made, when the callback returns: Bokeh awaits a callback's pending writes
then, still under the document lock. What each browser receives is the same set of changes in
the same order; a change that came from a browser is still not echoed back to it.

The message is made here, not by Bokeh's ``patch_doc.create``, for two costs of that one:

- its serializer is made over every model of the document (``Model.ref`` of ~340 models, at
  every message); here the references of a document's models are made once and reused while
  the document's set of models stays the same (its model dict is the same object and no model
  is new). A document with new models gets Bokeh's own message (which announces them);
- it sends every array as a binary buffer, two websocket frames each (a header and the bytes)
  after the message's three; here arrays go inline (base64 in the JSON content, which BokehJS
  decodes as it decodes buffers), so a message is always three frames. Bokeh gzips an inline
  array first (``settings.compression_level``, 2 by default): `install` sets level 0 for this
  server (gzip saved 7% of a float32 DM map and took 8 times as long as the base64).

This replaces ``ServerSession._document_patched``, a private method (bokeh 3.4 .. 3.9 have the
one used here, with ``_pending_writes``, ``_current_patch_connection``,
``_subscribed_connections`` and ``ServerConnection._socket``), and uses the private
``Serializer._references`` and ``DocumentModelManager._models`` / ``_new_models``. If the
installed Bokeh lacks any of them, `install` changes nothing and returns False: the page then
works as before, one message per change.
"""

from __future__ import annotations

from math import isfinite
from typing import Any

from bokeh.core.serialization import Serializer

__all__ = ["install", "Floats", "SENT"]

SENT = {"messages": 0, "bytes": 0}  # PATCH-DOC messages sent by this server (all pages), and their bytes


class Floats(list):
    """A list of floats that a message encodes in one pass (Bokeh's serializer sends each item of
    a plain list through a chain of type checks: the strip charts' few dozen numbers a refresh
    were most of a message's encoding). NaN and infinities are encoded as Bokeh encodes them."""


def _encode_floats(obj: Floats, serializer: Any) -> list:
    return [x if isfinite(x) else {"type": "number", "value": "nan" if x != x else ("-inf" if x < 0 else "+inf")}
            for x in obj]


Serializer.register(Floats, _encode_floats)

_NEEDED = ("_pending_writes", "_current_patch_connection", "_subscribed_connections")


def _has_state(session_class: Any) -> bool:
    """True if a session, a document and a serializer of this Bokeh have the private state used here."""
    from bokeh.document import Document

    doc = Document()
    if not isinstance(getattr(Serializer(deferred=False), "_references", None), dict) or not all(
            hasattr(doc.models, name) for name in ("_models", "_new_models")):
        return False
    session = session_class("rtc-batching-probe", doc, io_loop=None)
    try:
        return all(hasattr(session, name) for name in _NEEDED)
    finally:
        session.destroy()


class _Refs:
    """The references of one document's models, made again only when its set of models changed."""

    def __init__(self) -> None:
        self._models: Any = None  # the document's model dict they were made from (a new dict on a recompute)
        self._count = 0  # and its size then (a model set into the same dict)
        self._refs: dict[int, Any] = {}

    def patch(self, events: list, protocol: Any) -> Any:
        """The PATCH-DOC message of `events` (all of one document)."""
        from bokeh.protocol.messages.patch_doc import patch_doc

        models = events[0].document.models
        if models._new_models:  # models the browsers do not have yet: Bokeh's own message announces them
            self._models = None
            return protocol.create("PATCH-DOC", events)
        if models._models is not self._models or len(models._models) != self._count:
            self._models, self._count = models._models, len(models._models)
            self._refs = {id(m): m.ref for m in models._models.values()}
        serializer = Serializer(deferred=False)  # arrays inline: three websocket frames a message
        serializer._references = dict(self._refs)  # (a copy: encoding adds to it)
        return patch_doc(patch_doc.create_header(), {}, {"events": serializer.encode(events)})


def install() -> bool:
    """Batch the Bokeh server's PATCH-DOC messages (once per process); True if they are batched."""
    from bokeh.server.connection import ServerConnection
    from bokeh.server.session import ServerSession

    if getattr(ServerSession, "_rtc_batched", False):
        return True
    original = getattr(ServerSession, "_document_patched", None)
    if original is None or not hasattr(ServerConnection, "send_patch_document") or not _has_state(ServerSession):
        return False

    def _document_patched(self: Any, event: Any) -> None:
        if any(not hasattr(self, name) for name in _NEEDED) or self._pending_writes is None:
            return original(self, event)  # not the Bokeh this was written for, or Bokeh's own error
        skip = self._current_patch_connection if event.setter is self else None  # the browser it came from
        batch = self.__dict__.get("_rtc_batch")
        if batch is None:
            batch = self._rtc_batch = []
            self._pending_writes.append(_flush(self))  # runs once the callback returned
        batch.append((event, skip))

    async def _flush(self: Any) -> None:
        batch, self._rtc_batch = self._rtc_batch, None
        refs = self.__dict__.setdefault("_rtc_refs", _Refs())
        made: dict[tuple, Any] = {}  # one message for the connections that get the same events
        for connection in list(self._subscribed_connections):
            events = [event for event, skip in batch if connection is not skip]
            if events:
                key = tuple(skip is connection for _, skip in batch)
                if key not in made:
                    made[key] = refs.patch(events, connection.protocol)
                msg = made[key]
                await connection._socket.send_message(msg)
                SENT["messages"] += 1
                SENT["bytes"] += len(msg.header_json) + len(msg.metadata_json) + len(msg.content_json) + sum(
                    len(b.data) for b in msg.buffers)

    ServerSession._document_patched = _document_patched
    ServerSession._rtc_batched = True
    from bokeh.settings import settings

    settings.compression_level.set_value(0)  # inline arrays stored, not compressed (see the module doc)
    return True
