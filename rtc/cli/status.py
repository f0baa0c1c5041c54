"""``rtc status``: the loop's status table (`rtc.ops.statusview`), from the gateway's telemetry."""

from __future__ import annotations

import argparse

from rtc.cli.common import add_common, open_client, print_json
from rtc.ops.statusview import print_status

__all__ = ["register"]


def _status(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        records = client.status()
        live = client.live()
    for proc, rec in records.items():
        rec["token"] = proc in live
    for proc in live:  # a liveliness token but no telemetry yet
        records.setdefault(proc, {"alive": True, "token": True, "state": "no telemetry"})
    if args.json:
        print_json(records)
        return 0
    print_status(records, title=f"loop {client.loop} (telemetry)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc status``."""
    p = sub.add_parser("status", help="table of the loop's processes",
                       description="One row per process: state, rate, iteration time, missed frames "
                                   "(last 10 s / since running / total), latency, notes.")
    add_common(p).set_defaults(func=_status)
