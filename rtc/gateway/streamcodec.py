"""The byte layout of a republished stream message (``rtc/{loop}/stream/{name}``).

One message holds ``count`` consecutive frames of one stream:

=========  ========  ==============================================================
offset     size      content
=========  ========  ==============================================================
0          4         magic ``b"RTCS"``
4          4         H, uint32 little-endian: length of the JSON header
8          H         JSON header, UTF-8 (fields below)
8 + H      rest      the frames: ``count`` x ``shape``, C order, ``dtype`` little-endian
=========  ========  ==============================================================

JSON header fields: ``stream`` (shared-memory name), ``name`` (key name), ``mode``
(``decimate`` | ``batch``), ``seq`` (message counter of this publisher, from 0: a gap in
``seq`` is a lost message), ``first_cnt`` (frame counter, ``frames_written``, of the first
frame; frames are ``first_cnt, first_cnt + 1, ...`` in batch mode), ``count``, ``shape``
(one frame), ``dtype`` (numpy name), ``step`` (frame-counter step between frames of the
message: 1 in batch mode), ``first_time_ns`` / ``last_time_ns`` (CLOCK_MONOTONIC ns write
times), ``first_source_cnt`` (camera frame counter the first frame derives from), ``gap``
(frames of the stream skipped between the previous message's last frame and this one's first,
0 when contiguous, null for the first message; in decimate mode, relative to the decimation).
A batch ends early (``count`` < the conf's batch) when the gateway missed a frame, so a message
never hides a gap.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

from rtc.gateway.errors import GatewayError

__all__ = ["MAGIC", "encode", "decode"]

MAGIC = b"RTCS"
_PREFIX = struct.Struct("<4sI")


def encode(header: dict, frames: np.ndarray) -> bytes:
    """One message: `header` (JSON-ready dict) and `frames` (count, *shape).

    ``count``, ``shape`` and ``dtype`` are filled in from `frames`.
    """
    frames = np.ascontiguousarray(frames)
    dtype = frames.dtype.newbyteorder("<") if frames.dtype.byteorder == ">" else frames.dtype
    head = dict(header, count=int(frames.shape[0]), shape=list(frames.shape[1:]), dtype=dtype.name)
    text = json.dumps(head, separators=(",", ":"), allow_nan=False).encode()
    return _PREFIX.pack(MAGIC, len(text)) + text + frames.astype(dtype.newbyteorder("<"), copy=False).tobytes()


def decode(payload: bytes) -> tuple[dict, np.ndarray]:
    """A message -> (header dict, frames ndarray of shape (count, *shape)).

    Raises
    ------
    GatewayError
        Wrong magic, truncated message, or a data size that does not match the header.
    """
    payload = bytes(payload)
    if len(payload) < _PREFIX.size:
        raise GatewayError(f"stream message of {len(payload)} bytes is shorter than its 8-byte prefix")
    magic, hlen = _PREFIX.unpack_from(payload)
    if magic != MAGIC:
        raise GatewayError(f"stream message magic {magic!r}, expected {MAGIC!r}")
    head = json.loads(payload[8:8 + hlen])
    dtype = np.dtype(head["dtype"]).newbyteorder("<")
    shape = (int(head["count"]), *head["shape"])
    data = payload[8 + hlen:]
    want = math.prod(shape) * dtype.itemsize  # math.prod: np.prod on a small tuple costs more than the decode
    if len(data) != want:
        raise GatewayError(f"stream message {head.get('name')!r}: {len(data)} data bytes, header says {want}")
    return head, np.frombuffer(data, dtype=dtype).reshape(shape)
