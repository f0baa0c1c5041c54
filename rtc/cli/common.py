"""What every ``rtc`` subcommand shares: common options, one-line errors, opening a client."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, NoReturn

__all__ = [
    "EXIT_REFUSED", "EXIT_USAGE", "EXIT_UNREACHABLE", "UsageError", "OneLineParser",
    "add_common", "open_client", "print_json", "split_target",
]

EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3


class UsageError(Exception):
    """Bad command line; printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (raised, not printed with the usage)."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see `{self.prog} --help`)")


def add_common(parser: argparse.ArgumentParser, *, timeout: float = 2.0) -> argparse.ArgumentParser:
    """Add ``--conf``, ``--json``, ``--timeout`` and ``--connect`` to a subcommand's parser."""
    parser.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--timeout", type=float, default=timeout, help=f"s to wait for answers (default {timeout:g})")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="zenoh endpoint of the gateway or of a router, e.g. tcp/192.168.1.5:7447 "
                             "(default: the conf's zenoh.listen); repeatable")
    return parser


def open_client(args: argparse.Namespace) -> Any:
    """A `rtc.gateway.Client` for the loop of ``--conf``, connected per ``--connect`` or the conf.

    Credentials come from the file named by ``$RTC_ZENOH_CREDENTIALS`` or by the conf's
    ``zenoh.access.credentials``; the command line takes none, by design (it is visible to every
    user of the machine in ``ps``).
    """
    from rtc.config import load, parse_endpoint
    from rtc.gateway import Client

    conf = load(args.conf)
    for endpoint in args.connect or ():
        try:
            parse_endpoint(endpoint)
        except ValueError as exc:
            raise UsageError(f"--connect {exc}") from None
    if args.timeout <= 0:
        raise UsageError(f"--timeout {args.timeout:g}: must be > 0 s")
    return Client.from_conf(conf, args.connect, timeout=args.timeout)


def split_target(text: str) -> tuple[str, str]:
    """``"ctrl.gain"`` -> ``("ctrl", "gain")``."""
    proc, dot, name = text.partition(".")
    if not dot or not proc or not name:
        raise UsageError(f"{text!r}: expected PROC.PARAM, e.g. ctrl.gain")
    return proc, name


def print_json(obj: Any) -> None:
    """One JSON document on stdout."""
    json.dump(obj, sys.stdout, indent=1 if not isinstance(obj, list) or len(obj) < 50 else None)
    sys.stdout.write("\n")
