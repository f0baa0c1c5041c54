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

This replaces ``ServerSession._document_patched``, a private method (bokeh 3.4 .. 3.9 have the
one used here, with ``_pending_writes``, ``_current_patch_connection``,
``_subscribed_connections`` and ``ServerConnection._socket``). If the installed Bokeh lacks any
of them, `install` changes nothing and returns False: the page then works as before, one
message per change.
"""

from __future__ import annotations

from typing import Any

__all__ = ["install"]

_NEEDED = ("_pending_writes", "_current_patch_connection", "_subscribed_connections")


def _has_state(session_class: Any) -> bool:
    """True if a session of this Bokeh has the private state the batching uses."""
    from bokeh.document import Document

    session = session_class("rtc-batching-probe", Document(), io_loop=None)
    try:
        return all(hasattr(session, name) for name in _NEEDED)
    finally:
        session.destroy()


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
        for connection in list(self._subscribed_connections):
            events = [event for event, skip in batch if connection is not skip]
            if events:
                msg = connection.protocol.create("PATCH-DOC", events)
                await connection._socket.send_message(msg)

    ServerSession._document_patched = _document_patched
    ServerSession._rtc_batched = True
    return True
