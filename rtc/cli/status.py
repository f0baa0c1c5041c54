"""``rtc status``: a table of the loop's processes (alive, state, rate, latency, missed frames)."""

from __future__ import annotations

import argparse

from rtc.cli.common import add_common, open_client, print_json
from rtc.cli.table import console, status_table

__all__ = ["register"]


def _status(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        records = client.status()
        live = client.live()
    for proc, rec in records.items():
        rec["token"] = proc in live
    if args.json:
        print_json(records)
        return 0
    console().print(status_table(records, live, title=f"loop {client.loop}"))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc status``."""
    p = sub.add_parser("status", help="table of the loop's processes",
                       description="One row per process: alive, state, rate, iteration time, latency, missed frames.")
    add_common(p).set_defaults(func=_status)
