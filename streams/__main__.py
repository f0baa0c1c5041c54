"""``python -m streams``: list, show, watch and remove shared-memory streams.

    python -m streams list                 name, shape, dtype, frames, rate, writer (pid, state), readers
                                           (and the ImageStreamIO streams of $MILK_SHM_DIR)
    python -m streams show NAME            header fields and a summary of the latest frame
    python -m streams watch NAME [-n S]    live rate and latency, one line a second
                                           (NAME or isio:NAME: an ImageStreamIO stream)
    python -m streams rm NAME [NAME ...]   delete streams (segment and reader semaphores)
    python -m streams rm --stale [--prefix P]  delete every stream whose writer is dead
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from . import admin, isio_admin
from .errors import StreamError
from .reader import OK, RECREATED, TIMEOUT, WRITER_DEAD, Reader
from .segment import open_stream

RATE_WINDOW_S = 0.25  # s over which `list` counts frames to estimate rates


def _writer(i: admin.StreamInfo) -> str:
    """The writer's pid and state: alive, closed (closed cleanly or handed over), dead (died without closing)."""
    return f"{i.writer_pid} ({i.writer_state})"


def cmd_list(args: argparse.Namespace) -> int:
    """One line per stream; the rate is counted over RATE_WINDOW_S."""
    first = {i.name: i.frames_written for i in admin.list_streams()}
    isio_first = isio_admin.counters()
    t0 = time.monotonic()
    if (first or isio_first) and not args.no_rate:
        time.sleep(RATE_WINDOW_S)
    infos = admin.list_streams()
    dt = time.monotonic() - t0
    try:
        return _list_native(args, infos, first, dt)
    finally:
        isio_admin.print_list(isio_first, dt, args.no_rate)


def _list_native(args, infos, first, dt) -> int:
    if not infos:
        print("no streams in /dev/shm")
        return 0
    rows = [("NAME", "SHAPE", "DTYPE", "FRAMES", "RATE_HZ", "WRITER", "READERS")]
    for i in infos:
        if i.error:
            rows.append((i.name, "?", "?", "?", "?", "?", f"unreadable: {i.error}"))
            continue
        rate = "-" if args.no_rate or i.name not in first else \
            f"{(i.frames_written - first[i.name]) / dt:.1f}"
        live = sum(r.alive for r in i.readers)
        readers = f"{live}" + (f" (+{len(i.readers) - live} dead)" if live < len(i.readers) else "")
        rows.append((i.name, "x".join(map(str, i.shape)) or "()", i.dtype, str(i.frames_written),
                     rate, _writer(i), readers))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]) - 1)]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)) + "  " + r[-1])
    return 0


def _find(name: str) -> admin.StreamInfo:
    for info in admin.list_streams():
        if info.name == name:
            if info.error:
                raise StreamError(info.error)
            return info
    open_stream(name).close()  # raises the not-found error with its advice
    raise StreamError(f"stream {name!r} vanished while being read")


def cmd_show(args: argparse.Namespace) -> int:
    """Every header field of NAME, its readers, and min/max/mean/rms of its latest frame."""
    if (isio_name := isio_admin.resolve(args.name)) is not None:
        return isio_admin.show(isio_name)
    i = _find(args.name)
    now = time.monotonic_ns()
    age = f"{(now - i.write_time_ns) / 1e6:.3f} ms ago" if i.write_time_ns else "never written"
    print(f"name            {i.name}\npath            {i.path} ({i.size_bytes} bytes)")
    print(f"shape, dtype    {i.shape} {i.dtype}")
    print(f"frames_written  {i.frames_written}\nwrite_time_ns   {i.write_time_ns} ({age})")
    print(f"source          cnt {i.source_cnt}, time_ns {i.source_time_ns}"
          + (f" (went backwards {i.stamp_backsteps} times)" if i.stamp_backsteps else ""))
    print(f"tag             {i.tag}")
    print(f"writer          {_writer(i)}")
    print(f"access          mode {i.mode:04o}, uid {i.uid}, gid {i.gid}")
    if i.history:
        kept = min(i.history, i.frames_written)
        span = f": cnt {i.frames_written - kept + 1}..{i.frames_written}" if kept else ""
        print(f"history         {i.history} frames ({kept} kept{span})")
    else:
        print("history         none (latest frame only)")
    print(f"readers         {len(i.readers)}")
    for r in i.readers:
        state = "alive" if r.alive else "dead"
        print(f"  slot {r.slot:2d}  pid {r.pid} ({state})  sem {r.sem_name}  last_cnt {r.last_cnt}")
    s = admin.payload_summary(args.name)
    print(f"data            min {s['min']:.6g}  max {s['max']:.6g}  mean {s['mean']:.6g}  "
          f"rms {s['rms']:.6g}  non-finite {s['nonfinite']}")
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """Each second: frames received, missed, rate, and latency from write and from source."""
    if (isio_name := isio_admin.resolve(args.name)) is not None:
        return isio_admin.watch(isio_name, args.seconds, _watch_line)
    end = None if args.seconds is None else time.monotonic() + args.seconds
    with open_stream(args.name) as s, Reader(s) as rd:
        out = np.empty(s.shape, s.dtype)
        print(f"watching {s.name} {s.shape} {s.dtype} (Ctrl-C to stop)")
        got, missed, lat, src = 0, 0, [], []
        said_dead = False
        t_line = time.monotonic()
        try:
            while end is None or time.monotonic() < end:
                res = rd.wait(0.5)
                if res.status is OK:
                    stamp = s.read_into(out)
                    now = time.monotonic_ns()
                    got, missed = got + 1, missed + res.missed
                    lat.append(now - stamp.write_time_ns)
                    src.append(now - stamp.source_time_ns)
                elif res.status is RECREATED:
                    print(f"{s.name} was re-created or removed; re-attaching")
                    rd.reattach()
                    out = np.empty(s.shape, s.dtype)
                elif res.status is WRITER_DEAD and not said_dead:
                    print(f"{s.name}: writer pid {s.writer_pid} is dead (still watching)")
                said_dead = res.status is WRITER_DEAD or (said_dead and res.status is TIMEOUT)
                t = time.monotonic()
                if t - t_line >= 1.0:
                    _watch_line(got, missed, t - t_line, lat, src)
                    got, missed, lat, src, t_line = 0, 0, [], [], t
                if res.status is TIMEOUT and end is not None and t >= end:
                    break
        except KeyboardInterrupt:
            pass
    return 0


def _watch_line(got: int, missed: int, dt: float, lat: list, src: list) -> None:
    if not lat:
        print(f"no frame in {dt:.1f} s")
        return
    lat_us, src_us = np.array(lat) / 1e3, np.array(src) / 1e3
    print(f"{got / dt:9.1f} Hz  missed {missed:5d}  latency from write: median "
          f"{np.median(lat_us):7.1f} us max {lat_us.max():8.1f} us  from source: median "
          f"{np.median(src_us):8.1f} us", flush=True)


def cmd_rm(args: argparse.Namespace) -> int:
    """Remove the named streams, or with --stale every stream whose writer is dead."""
    if args.stale == bool(args.names):
        print("error: give stream names or --stale (not both)", file=sys.stderr)
        return 2
    if args.stale:
        for entry in admin.remove_stale(args.prefix):
            print(f"removed {entry}")
        return 0
    for name in args.names:
        admin.remove(name)
        print(f"removed {name}")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m streams", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("list", help="list the streams in /dev/shm")
    q.add_argument("--no-rate", action="store_true", help="do not wait to measure rates")
    q.set_defaults(func=cmd_list)
    q = sub.add_parser("show", help="header and data summary of one stream")
    q.add_argument("name")
    q.set_defaults(func=cmd_show)
    q = sub.add_parser("watch", help="live rate and latency of one stream")
    q.add_argument("name")
    q.add_argument("-n", "--seconds", type=float, default=None, help="stop after this many seconds")
    q.set_defaults(func=cmd_watch)
    q = sub.add_parser("rm", help="remove streams (segment and semaphores)")
    q.add_argument("names", nargs="*")
    q.add_argument("--stale", action="store_true", help="remove every stream whose writer is dead")
    q.add_argument("--prefix", default="", help="with --stale: only streams whose name starts so")
    q.set_defaults(func=cmd_rm)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit status (errors are one line on stderr, no traceback)."""
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except StreamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
