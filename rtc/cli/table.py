"""The process table of ``rtc status`` and ``rtc watch``, built from telemetry records."""

from __future__ import annotations

from typing import Any

__all__ = ["COLUMNS", "rows", "status_table", "console"]

COLUMNS = ("proc", "alive", "state", "Hz", "iter us med/p99/max", "lat ms", "missed", "frames", "extra")
_RIGHT = ("Hz", "lat ms", "missed", "frames")


def _num(v: Any, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _extra(rec: dict) -> str:
    skip = {"latency_ms"} if rec.get("latency_ms") is not None else set()
    return "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in sorted((rec.get("extra") or {}).items()) if k not in skip)


def _latency(rec: dict) -> Any:
    if rec.get("latency_ms") is not None:
        return rec["latency_ms"]
    return (rec.get("extra") or {}).get("latency_ms")


def rows(records: dict[str, dict], live: list[str] | None = None) -> list[list[str]]:
    """One row of strings per process, sorted by name.

    Parameters
    ----------
    records : dict
        {proc: telemetry record}.
    live : list of str, optional
        Processes holding a liveliness token; when given, alive means pid alive and token held.
    """
    out = []
    for proc in sorted(set(records) | set(live or ())):
        rec = records.get(proc, {})
        alive = bool(rec.get("alive")) and (live is None or proc in live)
        state = rec.get("state", "?") + (f" ({rec['reason']})" if rec.get("reason") else "")
        iters = "/".join(_num(rec.get(k)) for k in ("iter_us_median", "iter_us_p99", "iter_us_max"))
        out.append([proc, "yes" if alive else "NO", state, _num(rec.get("rate_hz")), iters,
                    _num(_latency(rec), ".2f"), str(rec.get("missed_frames", "-")),
                    str(rec.get("loop_count", "-")), _extra(rec)])
    return out


def status_table(records: dict[str, dict], live: list[str] | None = None, title: str = "") -> Any:
    """A rich Table of `rows`."""
    from rich.table import Table

    table = Table(title=title or None, title_justify="left")
    for col in COLUMNS:
        table.add_column(col, justify="right" if col in _RIGHT else "left", no_wrap=col != "extra")
    for row in rows(records, live):
        style = None if row[1] == "yes" else "red"
        table.add_row(*row, style=style)
    return table


def console() -> Any:
    """A rich Console: the terminal's width, or 160 columns when writing to a pipe or a file."""
    import sys

    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=160)
