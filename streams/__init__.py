"""Shared-memory streams: one writer, many readers, per-reader semaphores, in /dev/shm.

The public package surface is intentionally small::

    s = streams.create("pl0_wfssig", (19,), "float32")   # writer
    s.write(x, source_cnt=c, source_time_ns=t)
    r = streams.open("pl0_wfssig", (19,), "float32")      # reader
    with streams.Reader(r) as rd:
        res = rd.wait(1.0)
        if res.status is streams.OK:
            stamp = r.read_into(buf)
    h = streams.create("pl0_modeval", (12,), "float32", history=2000)  # keeps its last 2000 frames
    got = h.read_history(after, frames, stamps)        # every frame since `after`, and how many were lost

One writer per stream at a time: the first write through a handle (``claim()`` explicitly)
takes the writer claim until the handle is closed or ``release()``d (``with s.writer(): ...`` for
a block), except the creator's first frame, an initial value that leaves the claim free; a
second writer gets StreamWriterError naming the holder's pid. Files are 0600 unless
``streams.access.configure(group)`` (conf ``loop.shm_group``, env ``PLWFS_SHM_GROUP``) says 0660.

The byte layout is documented in docs/streams.md; the CLI is ``python -m streams``.
"""

from . import access
from .access import StreamPermissionError
from .admin import ReaderInfo, StreamInfo, list_streams, remove, remove_stale
from .errors import (
                     StreamClosedError,
                     StreamError,
                     StreamExistsError,
                     StreamFormatError,
                     StreamMismatchError,
                     StreamNotFoundError,
                     StreamWriterError,
)
from .reader import OK, RECREATED, TIMEOUT, WRITER_DEAD, Reader, Status, WaitResult
from .segment import Frame, History, Stamp, Stream, create, open_or_create
from .segment import open_stream as open  # noqa: A001 - streams.open is the documented name

__all__ = [
    "create", "open", "open_or_create", "remove", "remove_stale", "list_streams",
    "Stream", "Reader", "Frame", "Stamp", "History", "WaitResult", "Status", "StreamInfo", "ReaderInfo",
    "OK", "TIMEOUT", "WRITER_DEAD", "RECREATED",
    "StreamError", "StreamNotFoundError", "StreamExistsError", "StreamMismatchError",
    "StreamFormatError", "StreamClosedError", "StreamWriterError", "StreamPermissionError", "access",
]
