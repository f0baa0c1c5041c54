"""``rtc watch [PROC]``: the loop's status table (`rtc.ops.statusview`), live, from the 10 Hz telemetry."""

from __future__ import annotations

import argparse
import json
import sys
import time

from rtc.cli.common import add_common, open_client
from rtc.ops.statusview import renderable, terminal_width

__all__ = ["register"]


def _watch(args: argparse.Namespace) -> int:
    deadline = time.monotonic() + args.seconds if args.seconds else float("inf")
    with open_client(args) as client:
        records = client.status() if args.proc is None else {
            k: v for k, v in client.status().items() if k == args.proc}
        sub = client.subscribe_telemetry(args.proc or "*")
        if args.json:
            return _watch_json(client, sub, deadline, args.count)
        from rich.console import Console
        from rich.live import Live

        width = terminal_width()
        title = f"loop {client.loop} (telemetry; Ctrl-C to stop)"
        # piped: no width limit (the table is not cut), and rich prints the last table at the end
        con = Console(highlight=False, width=width or 10_000)
        with Live(renderable(records, width, title), console=con, refresh_per_second=4) as live:
            while time.monotonic() < deadline:
                rec = client.recv_telemetry(sub, timeout=min(0.5, max(deadline - time.monotonic(), 0)))
                if rec is not None:
                    records[rec["proc"]] = rec
                    live.update(renderable(records, width, title))
    return 0


def _watch_json(client, sub, deadline: float, count: int) -> int:
    """One telemetry record per line (JSON lines), until the deadline or `count` records."""
    n = 0
    while time.monotonic() < deadline and (not count or n < count):
        rec = client.recv_telemetry(sub, timeout=min(0.5, max(deadline - time.monotonic(), 0)))
        if rec is not None:
            sys.stdout.write(json.dumps(rec) + "\n")
            sys.stdout.flush()
            n += 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc watch [PROC]``."""
    p = sub.add_parser("watch", help="live process table (telemetry)",
                       description="Live status table of the loop's processes; --json prints one record per line.")
    p.add_argument("proc", nargs="?", default=None, metavar="PROC", help="only this process")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this many s (default: until Ctrl-C)")
    p.add_argument("--count", type=int, default=0, help="--json: stop after this many records")
    add_common(p).set_defaults(func=_watch)
