"""The ImageStreamIO (milk/CACAO) stream format 2.00 on x86-64: where a stream lives and its byte layout.

Facts of the format (milk-org/ImageStreamIO ``ImageStruct.h`` and ``ImageStreamIO.c``, format
version "2.00"), written here once for `streams.isio` and `streams.isio_fast`; the tests check
every offset against the real header with ``offsetof`` (tests/test_isio.py).

A stream is one file ``<dir>/<name>.im.shm``, where ``<dir>`` is ``$MILK_SHM_DIR`` if that names
an existing directory, else ``/milk/shm`` if it exists, else ``/tmp`` (the library's own order).
The file is, each part rounded up to a multiple of 8 bytes:

    IMAGE_METADATA (384 bytes) | data | keywords (NBkw x 128) | semaphores (sem x sem_t, 32)
    | semlog (sem_t) | semReadPID (sem x int32) | semWritePID (sem x int32) | semctrl (sem x u32)
    | semstatus (sem x u32) | stream proc trace (NBproctrace x 64)
    | [circular buffers with a temporal z axis: atime, writetime (size[2] x timespec), cnt (size[2] x u64)]
    | fast circular buffer metadata (CBsize x 48) | fast circular buffer data (CBsize x data)

and its size is exactly that sum (libImageStreamIO refuses any other). The semaphores are
process-shared ``sem_t`` inside the file: a writer posts each of them (if its value is below
SEMAPHORE_MAXVAL) after a frame; a reader waits on one index it holds by writing its pid into
semReadPID. Times are ``struct timespec`` on CLOCK_TAI (CLOCK_ISIO). Element (i, j) of a 2-D
image is ``array[j * size[0] + i]``: numpy's shape of a stream is ``size[:naxis]`` reversed.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import StreamError

__all__ = ["VERSION", "SUFFIX", "shm_dir", "path", "check_name", "datatype_of", "dtype_of",
           "file_layout", "MD_BYTES", "SEM_BYTES", "NB_SEM", "NB_PROCTRACE", "SEM_MAXVAL"]

VERSION = b"2.00"
SUFFIX = ".im.shm"
DEFAULT_DIR = "/milk/shm"
FALLBACK_DIR = "/tmp"
NAME_BYTES = 80            # STRINGMAXLEN_IMAGE_NAME
NB_SEM = 10                # IMAGE_NB_SEMAPHORE: semaphores of a stream made by ImageStreamIO_createIm
NB_PROCTRACE = 10          # IMAGE_NB_PROCTRACE
SEM_MAXVAL = 10            # SEMAPHORE_MAXVAL: a writer does not post a semaphore whose value is this high
MATH_DATA = 0x2            # imagetype of ImageStreamIO_createIm
CIRCULAR_BUFFER = 0x1
ZAXIS_TEMPORAL = 0x20000
CLOCK_TAI = 11             # CLOCK_ISIO on Linux

# IMAGE_METADATA byte offsets
MD_VERSION = 0             # char[32]
MD_NAME = 32               # char[80]
MD_NAXIS = 112             # u8
MD_SIZE = 116              # u32[3]
MD_NELEMENT = 128          # u64
MD_DATATYPE = 136          # u8
MD_IMAGETYPE = 144         # u64
MD_CREATIONTIME = 152      # timespec
MD_LASTACCESSTIME = 168    # timespec
MD_ATIME = 184             # timespec: when the data was acquired (may be copied from input to output)
MD_WRITETIME = 200         # timespec: last write
MD_CREATORPID = 216        # i32
MD_OWNERPID = 220          # i32
MD_SHARED = 224            # u8
MD_INODE = 232             # u64
MD_LOCATION = 240          # i8, -1: CPU memory
MD_STATUS = 241            # u8
MD_FLAG = 248              # u64
MD_LOGFLAG = 256           # u8
MD_SEM = 258               # u16, semaphores in the file
MD_NBPROCTRACE = 260       # u16
MD_CNT0 = 264              # u64, frames written
MD_CNT1 = 272              # u64, last slice written (3-D rolling buffers)
MD_CNT2 = 280              # u64
MD_WRITE = 288             # u8, 1 while a frame is being written
MD_NBKW = 290              # u16
MD_CBSIZE = 292            # u32
MD_CBINDEX = 296           # u32
MD_CBCYCLE = 304           # u64
MD_IMDATAMEMSIZE = 312     # u64, bytes of data
MD_BYTES = 384             # sizeof(IMAGE_METADATA), cudaMemHandle[64] at 320 included

KW_BYTES = 128             # sizeof(IMAGE_KEYWORD); its type char at 16 ('N': unused)
KW_TYPE = 16
KW_VALUE = 24             # union: int64 numl ('L'), double numf ('D'), char valstr[16] ('S')
KW_CNT = 40               # u64, incremented at each write of the keyword
KW_COMMENT = 48           # char[80]
KW_NAME_BYTES = 16        # KEYWORD_MAX_STRING: name and string values, NUL included
KW_COMMENT_BYTES = 80     # KEYWORD_MAX_COMMENT
SEM_BYTES = 32             # sizeof(sem_t)
TRACE_BYTES = 64           # sizeof(STREAM_PROC_TRACE)
TRACE_PID = 4              # i32 procwrite_PID: process writing the stream, 0 if no entry
TRACE_INODE = 8            # u64 trigger_inode
TRACE_PROCSTART = 16       # timespec ts_procstart: when the writer was triggered
TRACE_UPDATE = 32          # timespec ts_streamupdate: when it wrote this stream
TRACE_TRIGSEM = 48         # i32 trigsemindex
TRACE_CNT0 = 56            # u64 cnt0 of the trigger stream at trigger
CBMD_BYTES = 48            # sizeof(CBFRAMEMD)

SEM_STATUS_CONNECTED = 0x1

# word (8-byte) indices of the u64/timespec fields, for the compiled code's int64 view of the file
W_ATIME = MD_ATIME // 8
W_WRITETIME = MD_WRITETIME // 8
W_CNT0 = MD_CNT0 // 8
W_CNT1 = MD_CNT1 // 8

# datatype codes (_DATATYPE_*) and numpy dtypes
_CODES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<u8", 8: "<i8",
          9: "<f4", 10: "<f8", 11: "<c8", 12: "<c16", 13: "<f2"}
_BY_DTYPE = {np.dtype(v): k for k, v in _CODES.items()}


def _r8(n: int) -> int:
    return (n + 7) & -8


def shm_dir() -> str:
    """The directory of ImageStreamIO streams, chosen as libImageStreamIO chooses it."""
    env = os.environ.get("MILK_SHM_DIR")
    for d in (env, DEFAULT_DIR, FALLBACK_DIR):
        if d and os.path.isdir(d):
            return d
    raise StreamError(f"no directory for ImageStreamIO streams: $MILK_SHM_DIR={env!r}, "
                      f"{DEFAULT_DIR} and {FALLBACK_DIR} do not exist")


def path(name: str) -> str:
    """File of ImageStreamIO stream ``name``."""
    return os.path.join(shm_dir(), check_name(name) + SUFFIX)


def check_name(name: str) -> str:
    """Return ``name`` if it can name an ImageStreamIO stream, else raise StreamError saying why."""
    if (not isinstance(name, str) or not name or len(name) >= NAME_BYTES or "/" in name
            or name.startswith(".") or not name.isascii() or not name.isprintable()):
        raise StreamError(f"invalid ImageStreamIO stream name {name!r}: use 1 to {NAME_BYTES - 1} "
                          "printable ASCII characters, no '/', not starting with '.'")
    return name


def datatype_of(dtype) -> int:
    """The _DATATYPE_ code of a numpy dtype; StreamError naming the allowed ones if it has none."""
    try:
        dt = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    except TypeError:
        dt = None
    if dt not in _BY_DTYPE:
        allowed = ", ".join(str(np.dtype(v)) for v in _CODES.values())
        raise StreamError(f"ImageStreamIO has no datatype for {dtype!r}; allowed: {allowed}")
    return _BY_DTYPE[dt]


def dtype_of(code: int) -> np.dtype:
    """The numpy dtype of _DATATYPE_ code ``code`` (StreamError if unknown)."""
    if code not in _CODES:
        raise StreamError(f"unknown ImageStreamIO datatype code {code}")
    return np.dtype(_CODES[code])


def file_layout(nbytes: int, nkw: int, nsem: int, nproctrace: int, imagetype: int, zsize: int,
                cbsize: int) -> dict:
    """Byte offsets of the parts of a stream file, and its total size ("size")."""
    off = {"data": MD_BYTES}
    pos = MD_BYTES + _r8(nbytes)
    for part, n in (("kw", KW_BYTES * nkw), ("sem", SEM_BYTES * nsem), ("semlog", SEM_BYTES),
                    ("readpid", 4 * nsem), ("writepid", 4 * nsem), ("semctrl", 4 * nsem),
                    ("semstatus", 4 * nsem), ("trace", TRACE_BYTES * nproctrace)):
        off[part] = pos
        pos += _r8(n)
    if imagetype & 0xF000F == CIRCULAR_BUFFER | ZAXIS_TEMPORAL:
        pos += 2 * _r8(16 * zsize) + _r8(8 * zsize)
    off["cbmd"] = pos
    pos += _r8(CBMD_BYTES * cbsize)
    if cbsize > 0:
        pos += _r8(nbytes * cbsize)
    off["size"] = pos
    return off
