"""The console the CLI prints rich output to. The status table itself is `rtc.ops.statusview`."""

from __future__ import annotations

from typing import Any

__all__ = ["console"]


def console() -> Any:
    """A rich Console: the terminal's width, or 160 columns when writing to a pipe or a file."""
    import sys

    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=160)
