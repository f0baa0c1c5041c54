"""ImageStreamIO keywords (``IMAGE_KEYWORD``: name, type, value, comment): read and written in place.

A stream file holds NBkw keyword slots of 128 bytes after its data (`streams.isio_layout`): a name
(15 characters at most), a type (``N`` unused, ``L`` int64, ``D`` double, ``S`` a string of 15
characters at most), the value, a write counter and a comment (79 characters at most). Camera drivers
publish their frame rate and exposure there (the usual names below), and CACAO tools their settings.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from . import isio_layout as IL
from .errors import StreamError

__all__ = ["Keyword", "read_keywords", "write_keywords", "camera_rate_hz", "RATE_NAMES", "EXPOSURE_NAMES"]

RATE_NAMES = ("FRATE", "fps", "FPS", "framerate")       # Hz
EXPOSURE_NAMES = ("EXPTIME", "tint", "TINT", "exptime")  # s


class Keyword(NamedTuple):
    name: str
    type: str       # "L", "D" or "S"
    value: object   # int, float or str
    comment: str


def _slots(stream) -> tuple:
    lay = stream._md.layout
    return lay["kw"], (lay["sem"] - lay["kw"]) // IL.KW_BYTES


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("ascii", "replace")


def read_keywords(stream) -> list[Keyword]:
    """The keywords in use of an open `streams.isio.IsioStream`, in slot order."""
    mm = stream._mm
    off, n = _slots(stream)
    out = []
    for k in range(n):
        o = off + k * IL.KW_BYTES
        kind = chr(mm[o + IL.KW_TYPE])
        if kind not in "LDS":
            continue
        v = mm[o + IL.KW_VALUE:o + IL.KW_VALUE + IL.KW_NAME_BYTES]
        value = struct.unpack_from("<q", v)[0] if kind == "L" else struct.unpack_from("<d", v)[0] if kind == "D" \
            else _cstr(bytes(v))
        out.append(Keyword(_cstr(bytes(mm[o:o + IL.KW_NAME_BYTES])), kind, value,
                           _cstr(bytes(mm[o + IL.KW_COMMENT:o + IL.KW_COMMENT + IL.KW_COMMENT_BYTES]))))
    return out


def _encode(stream, name: str, value, comment: str) -> tuple[str, bytes, bytes, bytes]:
    def ascii_(text: str, limit: int, what: str) -> bytes:
        b = str(text).encode("ascii", "replace")
        if len(b) >= limit:
            raise StreamError(f"ImageStreamIO stream {stream.name!r}: keyword {name!r}: {what} {text!r} is "
                              f"{len(b)} characters; at most {limit - 1}")
        return b.ljust(limit, b"\0")
    nb = ascii_(name, IL.KW_NAME_BYTES, "name")
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise StreamError(f"ImageStreamIO stream {stream.name!r}: keyword {name!r} = {value!r}: an int, a float "
                          "or a string")
    if isinstance(value, int):
        kind, vb = "L", struct.pack("<q", value).ljust(IL.KW_NAME_BYTES, b"\0")
    elif isinstance(value, float):
        kind, vb = "D", struct.pack("<d", value).ljust(IL.KW_NAME_BYTES, b"\0")
    else:
        kind, vb = "S", ascii_(value, IL.KW_NAME_BYTES, "value")
    return kind, nb, vb, ascii_(comment, IL.KW_COMMENT_BYTES, "comment")


def write_keywords(stream, items: dict) -> None:
    """Set keywords of an open stream: ``{name: (value, comment)}``, each in the slot of that name or else
    the first unused one. All are checked before any is written (StreamError naming the bad one, or
    saying how many slots the stream has)."""
    mm = stream._mm
    off, n = _slots(stream)
    names = {_cstr(bytes(mm[off + k * IL.KW_BYTES:off + k * IL.KW_BYTES + IL.KW_NAME_BYTES])): k
             for k in range(n) if chr(mm[off + k * IL.KW_BYTES + IL.KW_TYPE]) in "LDS"}
    free = [k for k in range(n) if chr(mm[off + k * IL.KW_BYTES + IL.KW_TYPE]) not in "LDS"]
    plan = []
    for name, (value, comment) in items.items():
        enc = _encode(stream, name, value, comment)
        if name in names:
            plan.append((names[name], enc))
        elif free:
            plan.append((free.pop(0), enc))
        else:
            raise StreamError(f"ImageStreamIO stream {stream.name!r}: no free keyword slot for {name!r} (it has {n})")
    for k, (kind, nb, vb, cb) in plan:
        o = off + k * IL.KW_BYTES
        mm[o + IL.KW_TYPE] = ord("N")  # unused while it is rewritten
        mm[o:o + IL.KW_NAME_BYTES] = nb
        mm[o + IL.KW_VALUE:o + IL.KW_VALUE + IL.KW_NAME_BYTES] = vb
        mm[o + IL.KW_COMMENT:o + IL.KW_COMMENT + IL.KW_COMMENT_BYTES] = cb
        (cnt,) = struct.unpack_from("<Q", mm, o + IL.KW_CNT)
        struct.pack_into("<Q", mm, o + IL.KW_CNT, cnt + 1)
        mm[o + IL.KW_TYPE] = ord(kind)


def camera_rate_hz(keywords: list[Keyword]) -> tuple[float | None, str | None]:
    """The frame rate a camera publishes (Hz): a rate keyword, else 1 / an exposure keyword (s); with the
    keyword's name, or (None, None) if it publishes neither (or a value that is not a positive number)."""
    by = {k.name: k for k in keywords if k.type in "LD"}
    for name in RATE_NAMES:
        if name in by and by[name].value > 0:
            return float(by[name].value), name
    for name in EXPOSURE_NAMES:
        if name in by and by[name].value > 0:
            return 1.0 / float(by[name].value), name
    return None, None
