"""The flight recorder's compression codecs: one name each, bytes in, bytes out.

=========  ==========================================  ===========================================
name       library                                     what it does to a chunk
=========  ==========================================  ===========================================
``zstd``   zstandard (``ZstdCompressor(level)``)       Zstandard on the raw bytes
``lz4``    lz4 (``lz4.frame``)                         LZ4 frame on the raw bytes
``blosc2`` blosc2 (``blosc2.compress2``)               byte-shuffle by the item size, then Zstandard
``none``   (none)                                      the raw bytes
=========  ==========================================  ===========================================

Each chunk is compressed whole: its stamps, then its frames (`rtc.flight.segment`). The codec's
number is written in every chunk's header, so a reader needs no conf to decompress it.
``docs/telemetry.md`` gives the ratios and speeds measured on the loop's own streams
(``python -m rtc.flight.bench``).
"""

from __future__ import annotations

from collections.abc import Callable

from rtc.errors import RTCError

__all__ = ["CODECS", "codec_id", "compress", "decompress"]

CODECS = ("none", "zstd", "lz4", "blosc2")  # the position is the number written in each chunk's header


def codec_id(name: str) -> int:
    if name not in CODECS:
        raise RTCError(f"codec {name!r} unknown; choose one of {', '.join(CODECS)}")
    return CODECS.index(name)


def _zstd(level: int) -> tuple[Callable, Callable]:
    import zstandard

    c, d = zstandard.ZstdCompressor(level=level), zstandard.ZstdDecompressor()
    return c.compress, lambda b, n: d.decompress(b, max_output_size=n)


def _lz4(level: int) -> tuple[Callable, Callable]:
    import lz4.frame

    return (lambda b: lz4.frame.compress(b, compression_level=level, store_size=True),
            lambda b, n: lz4.frame.decompress(b))


def _blosc2(level: int, typesize: int) -> tuple[Callable, Callable]:
    import blosc2

    cp = {"codec": blosc2.Codec.ZSTD, "clevel": min(max(level, 0), 9), "typesize": typesize,
          "filters": [blosc2.Filter.SHUFFLE], "nthreads": 1}  # one thread: the loop has the other cores
    return lambda b: blosc2.compress2(b, **cp), lambda b, n: blosc2.decompress2(b, nthreads=1)


_cache: dict[tuple, tuple[Callable, Callable]] = {}


def _pair(codec: int, level: int, typesize: int) -> tuple[Callable, Callable]:
    key = (codec, level, typesize)
    if key not in _cache:
        name = CODECS[codec] if 0 <= codec < len(CODECS) else f"#{codec}"
        try:
            if name == "none":
                pair = (bytes, lambda b, n: bytes(b))
            elif name == "zstd":
                pair = _zstd(level)
            elif name == "lz4":
                pair = _lz4(level)
            elif name == "blosc2":
                pair = _blosc2(level, typesize)
            else:
                raise RTCError(f"codec number {codec} unknown; this reader knows {', '.join(CODECS)}")
        except ImportError as exc:
            raise RTCError(f"codec {name} needs the Python package {exc.name} (pip install {exc.name})") from None
        _cache[key] = pair
    return _cache[key]


def compress(codec: int, data: bytes | memoryview, level: int = 3, typesize: int = 4) -> bytes:
    """`data` compressed with codec number `codec` (`codec_id`); `typesize` guides blosc2's shuffle."""
    return _pair(codec, level, typesize)[0](data)


def decompress(codec: int, blob: bytes | memoryview, size: int, typesize: int = 4) -> bytes:
    """The `size` bytes `compress` gave `blob` from; an error if they are not that many."""
    out = _pair(codec, 0, typesize)[1](blob, size)
    if len(out) != size:
        raise RTCError(f"chunk decompressed to {len(out)} bytes, its header says {size}")
    return out
