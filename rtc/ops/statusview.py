"""The status table of a loop, the one every tool prints: scripts/status.sh, run.sh, ``rtc status``, ``rtc watch``.

Records are status snapshots (``StatusBlock.snapshot()``, read from shared memory) or telemetry
records (the same fields, over zenoh), keyed by process name. The table is plain text:

- in a terminal it fits the terminal's width: the notes (state reason and the process's extras)
  go on wrapped lines under their row, then the least useful columns are dropped (pid first,
  then the frame count, then the latency);
- piped or written to a file, nothing is dropped or cut: one line per process, notes last.

Missed frames are shown as ``last 10 s / since running / total``: the total includes the
start-up (frames missed while the process was still loading), which says nothing about a
healthy loop; the first two are what to watch.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import textwrap
from collections.abc import Callable
from typing import Any

__all__ = ["COLUMNS", "HIDDEN_EXTRAS", "records_from_rows", "lines", "render", "terminal_width",
           "print_status", "renderable"]

# extras kept in the JSON but not worth a place in the table (ctrl's set-to-frame timing marks)
HIDDEN_EXTRAS = ("param_frame", "param_ns")


def _num(v: Any, fmt: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def _int(v: Any) -> str:
    return "-" if v is None else str(int(v))


def _iter(r: dict) -> str:
    return "/".join(_num(r.get(k), ".0f") for k in ("iter_us_median", "iter_us_p99"))


def _missed(r: dict) -> str:
    return "/".join(_int(r.get(k)) for k in ("missed_10s", "missed_running", "missed_frames"))


def _latency_ms(r: dict) -> Any:
    if r.get("latency_ms") is not None:  # dmcomb's, added by the gateway from the DM stream's stamp
        return r["latency_ms"]
    ex = r.get("extra") or {}
    if ex.get("latency_ms") is not None:
        return ex["latency_ms"]
    us = ex.get("latency_us_median")
    return us / 1e3 if isinstance(us, (int, float)) and us > 0 else None


def _state(r: dict) -> str:
    if not r.get("alive", False):
        return "DEAD"
    if r.get("token") is False:
        return f"{r.get('state', '?')}?"  # alive in /proc but no liveliness token: the gateway lost it
    return str(r.get("state", "?"))


def _notes(r: dict) -> str:
    parts = [str(r["reason"])] if r.get("reason") else []
    for k, v in sorted((r.get("extra") or {}).items()):
        if k in HIDDEN_EXTRAS:
            continue
        parts.append(f"{k}={_num(v, '.4g')}" if isinstance(v, float) or v is None else f"{k}={v}")
    return "  ".join(parts)


# (header, cell, right-aligned, drop rank: 0 never, higher dropped first)
COLUMNS: tuple[tuple[str, Callable[[dict], str], bool, int], ...] = (
    ("process", lambda r: str(r.get("proc", "?")), False, 0),
    ("pid", lambda r: _int(r.get("pid")), True, 4),
    ("state", _state, False, 0),
    ("Hz", lambda r: _num(r.get("rate_hz"), ".0f"), True, 0),
    ("iter us med/p99", _iter, True, 0),
    ("missed 10s/run/all", _missed, True, 0),
    ("e2e ms", lambda r: _num(_latency_ms(r), ".2f"), True, 2),
    ("frames", lambda r: _int(r.get("loop_count")), True, 3),
)
_SEP = "  "


def records_from_rows(rows: list[dict]) -> dict[str, dict]:
    """``runctl.status_rows`` (a list of snapshots with ``proc``) as {proc: record}."""
    return {r["proc"]: r for r in rows}


def _layout(cells: list[list[str]], keep: list[int]) -> tuple[list[int], int]:
    widths = [max(len(c[i]) for c in cells) for i in keep]
    return widths, sum(widths) + len(_SEP) * (len(widths) - 1)


def lines(records: dict[str, dict], width: int | None = None, title: str = "") -> list[tuple[str, str | None]]:
    """The table as (text, style) lines; style "red" for a dead process, else None.

    Parameters
    ----------
    records : dict
        {proc: snapshot or telemetry record}; ``token`` False marks a process alive without its
        zenoh liveliness token.
    width : int, optional
        Columns available (a terminal's); None: no limit (pipes, files): nothing dropped or cut.
    title : str
        First line, if any.
    """
    out: list[tuple[str, str | None]] = [(title, None)] if title else []
    if not records:
        return out + [("no process of this loop is running", None)]
    records = {p: dict(r, proc=p) for p, r in records.items()}
    from rtc.runtime.runctl import HELPER_PROCS, LOOP_PROCS

    order = {p: i for i, p in enumerate((*LOOP_PROCS, *HELPER_PROCS))}  # the chain's order, then the rest
    procs = sorted(records, key=lambda p: (order.get(p, len(order)), p))
    head = [c[0] for c in COLUMNS]
    cells = [head] + [[c[1](records[p]) for c in COLUMNS] for p in procs]
    notes = [_notes(records[p]) for p in procs]
    keep = list(range(len(COLUMNS)))
    widths, total = _layout(cells, keep)
    note_w = max([len("notes")] + [len(n) for n in notes])
    inline = width is None or total + len(_SEP) + note_w <= width
    if not inline:  # notes under their row; then drop columns until the table fits
        for rank in sorted({c[3] for c in COLUMNS if c[3]}, reverse=True):
            if total <= width:
                break
            keep = [i for i in keep if COLUMNS[i][3] != rank]
            widths, total = _layout(cells, keep)

    def fmt(row: list[str]) -> str:
        return _SEP.join(row[i].rjust(w) if COLUMNS[i][2] else row[i].ljust(w) for i, w in zip(keep, widths))

    out.append((fmt(head) + (_SEP + "notes" if inline else ""), None))
    for _p, row, note in zip(procs, cells[1:], notes):
        style = "red" if row[2] == "DEAD" else None
        if inline:
            out.append(((fmt(row) + _SEP + note).rstrip(), style))
            continue
        out.append((fmt(row).rstrip(), style))
        if note:
            for ln in textwrap.wrap(note, width=max(width - 4, 20), break_on_hyphens=False):
                out.append(("    " + ln, style))
    return out


def render(records: dict[str, dict], width: int | None = None, title: str = "") -> str:
    """The table as plain text (`lines` joined)."""
    return "\n".join(t for t, _ in lines(records, width, title))


def terminal_width(stream=None) -> int | None:
    """The terminal's width, or None when ``stream`` (default stdout) is not a terminal."""
    stream = stream or sys.stdout
    try:
        if not stream.isatty():
            return None
    except (AttributeError, ValueError):
        return None
    return shutil.get_terminal_size((80, 24)).columns


def renderable(records: dict[str, dict], width: int | None = None, title: str = "", footer: str = ""):
    """A rich renderable of the table (for rich.live.Live): the same text, dead processes in red."""
    from rich.text import Text

    text = Text(no_wrap=True, overflow="ignore")
    for i, (line, style) in enumerate(lines(records, width, title)):
        text.append(("\n" if i else "") + line, style=style)
    if footer:
        for ln in textwrap.wrap(footer, width=width) if width else [footer]:
            text.append("\n" + ln)
    return text


def print_status(records: dict[str, dict], as_json: bool = False, title: str = "", json_value: Any = None) -> None:
    """Print the table (terminal: fitted and coloured; pipe: plain, full) or ``json_value`` as JSON."""
    if as_json:
        print(json.dumps(records if json_value is None else json_value, default=float, indent=1))
        return
    width = terminal_width()
    if width is None:
        print(render(records, None, title))
        return
    from rich.console import Console

    Console(highlight=False, width=width).print(renderable(records, width, title))
