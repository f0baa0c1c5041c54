"""Byte layout of a stream segment (the single source of truth; docs/streams.md describes it).

A stream is one file, ``/dev/shm/<name>.stream``: a 4096-byte header followed by the payload.
Every integer is little-endian. The header's word fields are all 8-byte aligned so that the
Python side can see the header as an array of uint64 words (``WORD_*`` indices below).

A stream created with a *history* of N frames also keeps its last N frames, each with its
stamp, in a ring after the payload (``history_geometry``); with N = 0 (the default) the file
is the header and the payload only.
"""

from __future__ import annotations

import os
import re

import numpy as np

from .errors import StreamError

__all__ = [
    "SHM_DIR", "MAGIC", "VERSION", "HEADER_BYTES", "SLOT_COUNT", "SLOT_BYTES", "MAX_NDIM",
    "MAX_HISTORY", "HIST_STAMP_BYTES", "WRITER_NONE", "WRITER_ACTIVE", "WRITER_CLOSED", "stream_path",
    "check_name", "encode_dtype", "decode_dtype", "check_shape", "check_history", "history_geometry",
]

#: where segments live; ``PLWFS_SHM_DIR`` overrides it (e.g. a small tmpfs in a test). Semaphores
#: stay in /dev/shm whatever this says (sem_open's place).
SHM_DIR = os.environ.get("PLWFS_SHM_DIR", "/dev/shm")
SUFFIX = ".stream"
MAGIC = b"PLWFSSTM"
VERSION = 3  # 3: tag, writer_state, stamp_backsteps, the writer claim; 2: history ring
HEADER_BYTES = 4096
MAX_NDIM = 8
NAME_BYTES = 64
DTYPE_BYTES = 8
SLOT_COUNT = 32
SLOT_BYTES = 64
SEM_NAME_BYTES = 40

# byte offsets of the static part (written once at creation)
OFF_MAGIC = 0          # char[8]
OFF_VERSION = 8        # u32
OFF_HEADER_BYTES = 12  # u32
OFF_NAME = 16          # char[64], NUL padded
OFF_DTYPE = 80         # char[8], numpy typestr ("<f4"), NUL padded
OFF_NDIM = 88          # u32
OFF_ITEMSIZE = 92      # u32, bytes per element
OFF_SHAPE = 96         # u64[8], unused dimensions are 0
OFF_DATA_BYTES = 160   # u64
OFF_CREATION_ID = 168  # u64
OFF_FLAGS = 176        # u64
OFF_SLOT_COUNT = 184   # u32
OFF_SLOT_BYTES = 188   # u32
# the dynamic part, starting on its own 64-byte cache line
OFF_SEQ = 192             # u64, seqlock: odd while a write is in progress
OFF_FRAMES_WRITTEN = 200  # u64, CACAO's cnt0
OFF_WRITE_TIME = 208      # u64, CLOCK_MONOTONIC ns of the last commit
OFF_SOURCE_CNT = 216      # u64, origin frame counter carried forward
OFF_SOURCE_TIME = 224     # u64, CLOCK_MONOTONIC ns of the origin frame
OFF_WRITER_PID = 232      # u64, the writer (or last writer); its claim is an OFD lock on these 8 bytes
OFF_WRITER_START = 240    # u64, field 22 of /proc/<pid>/stat (detects pid reuse), 0 if unknown
OFF_SLOTS_VERSION = 248   # u64, bumped by every slot registration or release
OFF_SLOTS = 256           # SLOT_COUNT slots of SLOT_BYTES each
# inside a slot
SLOT_GEN = 0       # u64, odd = active, even = free
SLOT_PID = 8       # u64, reader pid
SLOT_LAST_CNT = 16 # u64, frames_written the reader last consumed (informational)
SLOT_SEM = 24      # char[40], POSIX semaphore name with its leading '/', NUL padded
# the history ring's geometry, static (written once at creation; all 0 when the stream has none)
OFF_HIST_DEPTH = 2304   # u64, frames the ring keeps (N)
OFF_HIST_OFFSET = 2312  # u64, byte offset of the ring from the start of the file (64-byte aligned)
OFF_HIST_ENTRY = 2320   # u64, bytes per ring entry (a multiple of 64)
# more dynamic words (version 3)
OFF_TAG = 2328              # u64, the tag of the last frame (a writer's own per-frame word; 0 if unused)
OFF_WRITER_STATE = 2336     # u64, WRITER_*: is the writer active, or did it close cleanly
OFF_STAMP_BACKSTEPS = 2344  # u64, frames whose source_cnt was below the previous frame's
OFF_RESERVED = 2352     # zero up to HEADER_BYTES
# inside a ring entry: five u64 stamp words, then the frame's payload
HIST_CNT = 0            # u64, frames_written of the frame held; 0 = empty or being rewritten
HIST_WRITE_TIME = 8     # u64, its write_time_ns
HIST_SOURCE_CNT = 16    # u64, its source_cnt
HIST_SOURCE_TIME = 24   # u64, its source_time_ns
HIST_TAG = 32           # u64, its tag
HIST_STAMP_BYTES = 40   # the payload starts here
STAMP_WORDS = 5         # cnt, write_time_ns, source_cnt, source_time_ns, tag
HIST_ALIGN = 64
MAX_HISTORY = 1 << 20         # frames
MAX_HISTORY_BYTES = 1 << 30   # bytes of ring per stream

FLAG_OBSOLETE = 1  # the segment was re-created or removed: readers must re-attach

# writer_state
WRITER_NONE = 0    # nobody has claimed the stream since its creation (writer_pid: the creator)
WRITER_ACTIVE = 1  # writer_pid holds the claim (if that pid is dead, it died without closing)
WRITER_CLOSED = 2  # writer_pid released its claim cleanly (closed the stream, or handed it over),
                   # or the creator closed a stream nobody claimed

# the same offsets as indices into the header seen as uint64 words
WORD_FLAGS = OFF_FLAGS // 8
WORD_SEQ = OFF_SEQ // 8
WORD_FRAMES_WRITTEN = OFF_FRAMES_WRITTEN // 8
WORD_WRITE_TIME = OFF_WRITE_TIME // 8
WORD_SOURCE_CNT = OFF_SOURCE_CNT // 8
WORD_SOURCE_TIME = OFF_SOURCE_TIME // 8
WORD_WRITER_PID = OFF_WRITER_PID // 8
WORD_WRITER_START = OFF_WRITER_START // 8
WORD_SLOTS_VERSION = OFF_SLOTS_VERSION // 8
WORD_HIST_DEPTH = OFF_HIST_DEPTH // 8
WORD_HIST_OFFSET = OFF_HIST_OFFSET // 8
WORD_HIST_ENTRY = OFF_HIST_ENTRY // 8
WORD_TAG = OFF_TAG // 8
WORD_WRITER_STATE = OFF_WRITER_STATE // 8
WORD_STAMP_BACKSTEPS = OFF_STAMP_BACKSTEPS // 8


def slot_word(slot: int, field: int) -> int:
    """Index, in the header as uint64 words, of ``field`` (a SLOT_* offset) of reader slot ``slot``."""
    return (OFF_SLOTS + slot * SLOT_BYTES + field) // 8


def slot_offset(slot: int, field: int) -> int:
    """Byte offset in the header of ``field`` (a SLOT_* offset) of reader slot ``slot``."""
    return OFF_SLOTS + slot * SLOT_BYTES + field


assert OFF_SLOTS + SLOT_COUNT * SLOT_BYTES <= OFF_HIST_DEPTH < OFF_RESERVED <= HEADER_BYTES


def _align(n: int) -> int:
    return -(-n // HIST_ALIGN) * HIST_ALIGN


def history_geometry(data_bytes: int, depth: int) -> tuple[int, int, int]:
    """(ring offset, entry bytes, file bytes) of a segment with ``depth`` frames of history.

    With ``depth`` 0 the ring offset and entry size are 0 and the file is header + payload.
    """
    if depth == 0:
        return 0, 0, HEADER_BYTES + data_bytes
    offset = _align(HEADER_BYTES + data_bytes)
    entry = _align(HIST_STAMP_BYTES + data_bytes)
    return offset, entry, offset + depth * entry


def check_history(name: str, history, data_bytes: int) -> int:
    """Return ``history`` (frames) as an int, or raise StreamError naming the bad value."""
    if isinstance(history, bool) or not isinstance(history, (int, np.integer)) \
            or not 0 <= history <= MAX_HISTORY:
        raise StreamError(f"stream {name!r}: history={history!r} frames; expected an integer "
                          f"in 0..{MAX_HISTORY} (0: no history)")
    history = int(history)
    ring = history * _align(HIST_STAMP_BYTES + data_bytes)
    if ring > MAX_HISTORY_BYTES:
        raise StreamError(f"stream {name!r}: history={history} frames of {data_bytes} bytes needs a "
                          f"{ring / 2**20:.0f} MiB ring; at most {MAX_HISTORY_BYTES >> 20} MiB per stream")
    return history

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_KINDS = "biufc"  # bool, signed, unsigned, float, complex


def stream_path(name: str) -> str:
    """Path of the segment file of stream ``name``."""
    return os.path.join(SHM_DIR, name + SUFFIX)


def check_name(name: str) -> str:
    """Return ``name`` if it is a valid stream name, else raise StreamError saying why."""
    if not isinstance(name, str) or not _NAME_RE.match(name) or len(name) >= NAME_BYTES:
        raise StreamError(
            f"invalid stream name {name!r}: use 1 to {NAME_BYTES - 1} characters from "
            "A-Z a-z 0-9 _ . - (not starting with . or -)")
    return name


def check_shape(shape) -> tuple[int, ...]:
    """Return ``shape`` as a tuple of positive ints, or raise StreamError naming the bad value."""
    if isinstance(shape, (int, np.integer)):
        shape = (int(shape),)
    try:
        dims = tuple(int(d) for d in shape)
    except TypeError:
        raise StreamError(f"invalid stream shape {shape!r}: expected a tuple of positive ints") from None
    if len(dims) > MAX_NDIM or any(d <= 0 for d in dims) or any(int(d) != d for d in shape):
        raise StreamError(
            f"invalid stream shape {shape!r}: expected 0 to {MAX_NDIM} dimensions, each >= 1")
    return dims


def encode_dtype(dtype) -> tuple[np.dtype, bytes]:
    """Return the numpy dtype and its 8-byte typestr field; raise StreamError if unsupported."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise StreamError(f"invalid stream dtype {dtype!r}: not a numpy dtype") from None
    if dt.kind not in _KINDS or dt.fields is not None or dt.subdtype is not None:
        raise StreamError(
            f"invalid stream dtype {dt}: only plain bool, integer, float and complex dtypes are allowed")
    if dt.byteorder == ">" or (dt.byteorder == "=" and np.little_endian is False):
        raise StreamError(f"invalid stream dtype {dt}: streams are little-endian")
    dt = dt.newbyteorder("<") if dt.itemsize > 1 else dt
    return dt, dt.str.encode().ljust(DTYPE_BYTES, b"\0")


def decode_dtype(field: bytes) -> np.dtype:
    """Inverse of encode_dtype: numpy dtype from the 8-byte typestr field."""
    return np.dtype(field.rstrip(b"\0").decode("ascii"))
