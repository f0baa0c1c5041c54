"""The ``rtc`` command line: one subcommand per module, dispatched from a table.

Adding a subcommand is one line in `COMMANDS`: ``"name": "package.module:function"``, where
``function(subparsers)`` adds its parser(s) with ``subparsers.add_parser(...)`` and sets
``func=`` (a callable ``args -> int``) on them. Only the module of the subcommand being run is
imported, so a heavy or broken module never slows or breaks the others; keep heavy imports
inside the ``func``.

Exit codes: 0 done, 1 refused (bad value, unknown process or parameter, any rtc error),
2 usage error, 3 gateway unreachable or not answering, 130 interrupted.
Every error is one line on stderr; ``RTC_DEBUG=1`` adds the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from rtc.cli.common import EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE, OneLineParser, UsageError

__all__ = ["main", "COMMANDS"]

COMMANDS: dict[str, str] = {
    "status": "rtc.cli.status:register",
    "get": "rtc.cli.params:register_get",
    "set": "rtc.cli.params:register_set",
    "params": "rtc.cli.params:register_params",
    "watch": "rtc.cli.watch:register",
    "model": "rtc.cli.model:register",
    "calib": "rtc.cli.calib:register",
    "exp": "rtc.cli.exp:register",
    "access": "rtc.cli.access:register",
    "conf": "rtc.cli.conf:register",
    "history": "rtc.cli.history:register_history",
    "audit": "rtc.cli.history:register_audit",
    "events": "rtc.cli.history:register_events",
    "alarms": "rtc.cli.history:register_alarms",
    "mark": "rtc.cli.history:register_mark",
    "ack": "rtc.cli.history:register_ack",
}


def _register(sub: argparse._SubParsersAction, name: str) -> None:
    module, _, func = COMMANDS[name].partition(":")
    getattr(importlib.import_module(module), func)(sub)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or only `only` (the one about to run)."""
    parser = OneLineParser(prog="rtc", description="Watch and tune a running plwfs-rtc loop.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name in [only] if only else COMMANDS:
        try:
            _register(sub, name)
        except Exception as exc:  # a broken subcommand module must not break `rtc --help`
            if only:
                raise
            sub.add_parser(name, help=f"(unavailable: {type(exc).__name__}: {exc})")
    return parser


def _run(argv: list[str]) -> int:
    from rtc.errors import RTCError
    from rtc.gateway.errors import NoAnswerError, UnreachableError

    only = argv[0] if argv and argv[0] in COMMANDS else None
    try:
        args = build_parser(only).parse_args(argv)
    except UsageError as exc:
        print(f"rtc: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if getattr(args, "func", None) is None:
        build_parser().print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except (UnreachableError, NoAnswerError) as exc:
        print(f"rtc {args.command}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except UsageError as exc:
        print(f"rtc {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RTCError as exc:
        print(f"rtc {args.command}: {exc}", file=sys.stderr)
        return EXIT_REFUSED


def main(argv: list[str] | None = None) -> int:
    """Run ``rtc ARGV``; return the exit code (the console script exits with it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _run(argv)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `rtc watch | head`
        return 0
    except Exception as exc:
        if os.environ.get("RTC_DEBUG"):
            traceback.print_exc()
        print(f"rtc: internal error: {type(exc).__name__}: {exc} (RTC_DEBUG=1 shows the traceback)",
              file=sys.stderr)
        return EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main())
