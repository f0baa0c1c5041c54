"""A flight-recorder segment: one stream's frames, in compressed chunks, in one append-only file.

A segment file (``{flight}/{stream}/{UTC start}.plfr``) reads alone, with no conf::

    b"PLFS" u32 n   then n bytes of JSON: stream, shape, dtype, stamp_columns, codec, level,
                    mono_to_unix (s to add to a CLOCK_MONOTONIC time to get a Unix time), provenance
    chunk*          each: a fixed header (`HEADER`, little-endian) then `comp_bytes` of payload

A chunk's header holds ``b"PLFC"``, the codec number (`rtc.flight.codec.CODECS`), the frame
count, the raw and compressed sizes, the first and last ``cnt`` and the first and last write
times (CLOCK_MONOTONIC ns). Its payload, decompressed, is the stamps ``(n, 5) int64``
(`rtc.ops.record.STAMP_COLUMNS`) followed by the frames ``(n, *shape)`` in the stream's dtype.
A chunk is written with one ``write`` after it is whole, so a recorder killed mid-chunk leaves a
short tail that `read_segment` ignores: every chunk before it is intact.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtc.errors import RTCError
from rtc.flight import codec as codecs

__all__ = ["SegmentWriter", "ChunkInfo", "read_header", "iter_chunks", "read_chunk", "SUFFIX"]

SUFFIX = ".plfr"
FILE_MAGIC, CHUNK_MAGIC = b"PLFS", b"PLFC"
HEADER = struct.Struct("<4sBBHIQQqqqq")  # magic, codec, version, spare, n, raw, comp, cnt0, cnt1, t0, t1
CHUNK_VERSION = 1
NSTAMP = 5


@dataclass(frozen=True)
class ChunkInfo:
    """Where one chunk is and what it holds (from its header alone)."""

    offset: int       # of the payload in the file
    codec: int
    frames: int
    raw_bytes: int
    comp_bytes: int
    cnt_first: int
    cnt_last: int
    t_first_ns: int   # CLOCK_MONOTONIC write time of its first and last frame
    t_last_ns: int


class SegmentWriter:
    """Append compressed chunks of one stream to a new segment file.

    Parameters
    ----------
    path : Path
        The file (created; an existing file is an error).
    meta : dict
        The JSON header: at least ``stream``, ``shape``, ``dtype``; `codec` and `level` are added.
    """

    def __init__(self, path: Path, meta: dict, codec: str, level: int):
        self.path = path
        self.codec, self.level = codecs.codec_id(codec), level
        self.dtype = np.dtype(meta["dtype"])
        head = json.dumps({**meta, "codec": codec, "level": level, "chunk_header": HEADER.format,
                           "stamp_columns": meta.get("stamp_columns")}).encode()
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        os.write(self.fd, FILE_MAGIC + struct.pack("<I", len(head)) + head)
        self.bytes = 4 + 4 + len(head)
        self.raw = 0
        self.frames = 0

    def write(self, data: np.ndarray, stamps: np.ndarray) -> int:
        """Compress and append one chunk (frames `data`, stamps `stamps`); return the bytes written."""
        raw = np.ascontiguousarray(stamps, np.int64).tobytes() + np.ascontiguousarray(data, self.dtype).tobytes()
        blob = codecs.compress(self.codec, raw, self.level, self.dtype.itemsize)
        head = HEADER.pack(CHUNK_MAGIC, self.codec, CHUNK_VERSION, 0, len(stamps), len(raw), len(blob),
                           int(stamps[0, 0]), int(stamps[-1, 0]), int(stamps[0, 1]), int(stamps[-1, 1]))
        os.write(self.fd, head + blob)  # one write: a chunk is whole or is a short tail
        self.bytes += len(head) + len(blob)
        self.raw += len(raw)
        self.frames += len(stamps)
        return len(head) + len(blob)

    def close(self) -> None:
        if self.fd >= 0:
            os.fsync(self.fd)
            os.close(self.fd)
            self.fd = -1


def read_header(f) -> tuple[dict, int]:
    """The JSON header of an open segment file and the offset of its first chunk."""
    head = f.read(8)
    if len(head) < 8 or head[:4] != FILE_MAGIC:
        raise RTCError(f"{getattr(f, 'name', 'segment')}: not a flight-recorder segment (no {FILE_MAGIC!r} magic)")
    (n,) = struct.unpack("<I", head[4:])
    try:
        meta = json.loads(f.read(n))
    except json.JSONDecodeError as exc:
        raise RTCError(f"{getattr(f, 'name', 'segment')}: segment header is not JSON ({exc})") from None
    return meta, 8 + n


def iter_chunks(path: Path) -> Iterator[ChunkInfo]:
    """The chunks of a segment, in order, from their headers (a short tail is skipped)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        _, off = read_header(f)
        while off + HEADER.size <= size:
            f.seek(off)
            fields = HEADER.unpack(f.read(HEADER.size))
            if fields[0] != CHUNK_MAGIC:
                raise RTCError(f"{path}: chunk at byte {off} has no {CHUNK_MAGIC!r} magic; the file is damaged")
            info = ChunkInfo(off + HEADER.size, *fields[1:2], *fields[4:])
            if info.offset + info.comp_bytes > size:
                return  # the recorder died while writing it
            yield info
            off = info.offset + info.comp_bytes


def read_chunk(path: Path, info: ChunkInfo, meta: dict, f=None) -> tuple[np.ndarray, np.ndarray]:
    """(frames, stamps) of one chunk."""
    dtype, shape = np.dtype(meta["dtype"]), tuple(meta["shape"])
    if f is None:
        with open(path, "rb") as g:
            g.seek(info.offset)
            blob = g.read(info.comp_bytes)
    else:
        f.seek(info.offset)
        blob = f.read(info.comp_bytes)
    raw = codecs.decompress(info.codec, blob, info.raw_bytes, dtype.itemsize)
    k = info.frames * NSTAMP * 8
    stamps = np.frombuffer(raw, np.int64, info.frames * NSTAMP).reshape(info.frames, NSTAMP)
    data = np.frombuffer(raw, dtype, offset=k).reshape(info.frames, *shape)
    return data, stamps
