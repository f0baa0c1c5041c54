"""``python -m streams`` on ImageStreamIO streams: their rows in ``list``, and ``show`` / ``watch``.

A name is an ImageStreamIO stream's when written ``isio:NAME``, or when no project stream has
that name and ``$MILK_SHM_DIR/NAME.im.shm`` exists.
"""

from __future__ import annotations

import os
import time

import numpy as np

from . import isio
from . import isio_layout as IL
from . import layout as L
from .admin import summary
from .errors import StreamFormatError, StreamNotFoundError
from .isio_keywords import read_keywords

__all__ = ["PREFIX", "resolve", "counters", "print_list", "show", "watch"]

PREFIX = "isio:"


def resolve(name: str) -> str | None:
    """The ImageStreamIO stream ``name`` means, or None if it means a project stream."""
    if name.startswith(PREFIX):
        return name[len(PREFIX):]
    if not os.path.exists(L.stream_path(name)) and isio.exists(name):
        return name
    return None


def counters() -> dict[str, int]:
    """cnt0 of every readable ImageStreamIO stream (to count rates)."""
    return {i.name: i.cnt0 for i in isio.list_isio() if i.error is None}


def _ago(tai_ns: int) -> str:
    return f"{(time.clock_gettime_ns(IL.CLOCK_TAI) - tai_ns) / 1e6:.3f} ms ago" if tai_ns else "never written"


def print_list(first: dict[str, int], dt: float, no_rate: bool) -> None:
    """The table of ImageStreamIO streams (KIND isio), rates from ``first`` (counters dt s ago)."""
    infos = isio.list_isio()
    try:
        where = IL.shm_dir()
    except Exception as exc:  # noqa: BLE001 - reported, not raised: the list goes on
        where = f"? ({exc})"
    if not infos:
        print(f"no ImageStreamIO streams in {where}")
        return
    print(f"ImageStreamIO streams in {where}:")
    rows = [("NAME", "KIND", "SHAPE", "DTYPE", "CNT0", "RATE_HZ", "WRITER", "READERS")]
    for i in infos:
        if i.error:
            rows.append((i.name, "isio", "?", "?", "?", "?", "?", f"unreadable: {i.error}"))
            continue
        rate = "-" if no_rate or i.name not in first else f"{(i.cnt0 - first[i.name]) / dt:.1f}"
        live = sum(alive for _, _, alive in i.readers)
        readers = f"{live}" + (f" (+{len(i.readers) - live} dead)" if live < len(i.readers) else "")
        rows.append((i.name, "isio", "x".join(map(str, i.shape)), i.dtype, str(i.cnt0), rate,
                     f"{i.writer_pid} ({'alive' if i.writer_alive else 'dead'})", readers))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)) + "  " + r[-1])


def show(name: str) -> int:
    """Every metadata field of an ImageStreamIO stream, its semaphores, and its latest frame's summary."""
    info = next((i for i in isio.list_isio() if i.name == name), None)
    if info is None:
        isio.open(name).close()  # raises the not-found error naming the path
    if info.error:
        raise StreamFormatError(info.error)
    print(f"name            {info.name} (ImageStreamIO {IL.VERSION.decode()})")
    print(f"path            {info.path} ({info.size_bytes} bytes)")
    print(f"shape, dtype    {info.shape} {info.dtype}")
    print(f"cnt0            {info.cnt0}{'  (being written)' if info.writing else ''}")
    print(f"writetime       {info.write_time_ns} TAI ns ({_ago(info.write_time_ns)})")
    print(f"atime           {info.atime_ns} TAI ns ({_ago(info.atime_ns)})")
    print(f"creator         {info.creator_pid}")
    print(f"writer          {info.writer_pid} ({'alive' if info.writer_alive else 'dead'})")
    with isio.open(name) as s:
        print(f"semaphores      {s.nsem}: values {[_value(a) for a in s.view.sems]}")
        for idx, pid, alive in info.readers:
            print(f"  sem {idx:2d}  read by pid {pid} ({'alive' if alive else 'dead'})")
        a, _ = s.read()
        kws = read_keywords(s)
    print(f"keywords        {len(kws)}" + ("" if kws else " (none in use)"))
    for k in kws:
        print(f"  {k.name:15s} {k.type}  {k.value!r:24s} {k.comment}")
    sm = summary(a)
    print(f"data            min {sm['min']:.6g}  max {sm['max']:.6g}  mean {sm['mean']:.6g}  "
          f"rms {sm['rms']:.6g}  non-finite {sm['nonfinite']}")
    return 0


def _value(addr) -> int:
    import ctypes
    v = ctypes.c_int()
    isio._libc.sem_getvalue(ctypes.c_void_p(int(addr)), ctypes.byref(v))
    return v.value


def watch(name: str, seconds: float | None, line) -> int:
    """Each second ``line(got, missed, dt, lat_ns, src_ns)``: latency from the frame's writetime and atime."""
    s = isio.open(name)
    out = np.empty(s.shape, s.dtype)
    s.read_into(out)  # compiles the read and the wait before the first second is counted
    rd = s.reader()
    rd.wait(0)
    end = None if seconds is None else time.monotonic() + seconds
    print(f"watching ImageStreamIO {s.name} {s.shape} {s.dtype} on semaphore {rd.semindex} (Ctrl-C to stop)")
    got, missed, lat, src, t_line = 0, 0, [], [], time.monotonic()
    try:
        while end is None or time.monotonic() < end:
            r = rd.wait(0.5)
            if r is isio.OK:
                st = s.read_into(out)
                now = time.monotonic_ns()
                got, missed = got + 1, missed + rd.missed
                lat.append(now - st.write_time_ns)
                src.append(now - st.source_time_ns)
            elif r in (isio.RECREATED, isio.GONE):
                print(f"{s.name} was {'re-created' if r is isio.RECREATED else 'removed'}; re-attaching")
                rd.close()
                while end is None or time.monotonic() < end:
                    try:
                        s.reattach()
                        break
                    except StreamNotFoundError:
                        time.sleep(0.2)
                rd = s.reader()
                out = np.empty(s.shape, s.dtype)
            t = time.monotonic()
            if t - t_line >= 1.0:
                line(got, missed, t - t_line, lat, src)
                got, missed, lat, src, t_line = 0, 0, [], [], t
    except KeyboardInterrupt:
        pass
    finally:
        rd.close()
        s.close()
    return 0
