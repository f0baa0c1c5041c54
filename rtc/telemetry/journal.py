"""The loop's event journal: one JSON line per event in ``{run_dir}/events.jsonl``, appended by anyone.

An event is ``{"time_unix", "kind", "proc", "text", "login", ...}`` with ``kind`` one of `KINDS`.
Each is written with one ``write`` on a file opened ``O_APPEND`` (a line under 4 KiB), so
writers in several processes never interleave. Readers follow it with `Tail`: the gateway copies
every event into the telemetry database, the logger keeps the flight recorder's frames around
the ones in `TRIGGERS`.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from rtc.errors import RTCError

__all__ = ["KINDS", "TRIGGERS", "journal_path", "append", "Tail"]

KINDS = ("mark", "alarm", "ack", "start", "stop", "restart", "death", "watchdog", "param", "calib", "disk")
TRIGGERS = ("mark", "alarm", "death", "watchdog")  # events the flight recorder keeps frames around
MAX_LINE = 4000  # bytes: one write of less than this on O_APPEND is atomic in practice on a local disk


def journal_path(conf) -> Path:
    return Path(conf.loop.run_dir) / "events.jsonl"


def append(conf, kind: str, text: str = "", proc: str = "", login: str = "local", **fields) -> dict:
    """Add one event to the loop's journal; return it."""
    if kind not in KINDS:
        raise RTCError(f"event kind {kind!r} unknown; one of {', '.join(KINDS)}")
    ev = {"time_unix": time.time(), "kind": kind, "proc": proc, "text": str(text), "login": login, **fields}
    line = (json.dumps(ev, separators=(",", ":"), default=str) + "\n").encode()
    if len(line) > MAX_LINE:
        raise RTCError(f"event text of {len(line)} bytes; at most {MAX_LINE - 200} (say it shorter)")
    path = journal_path(conf)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)
    return ev


class Tail:
    """New events of a journal since the last call (from its end at creation, or from the start)."""

    def __init__(self, path: Path, from_start: bool = False):
        self.path = Path(path)
        self.pos = 0 if from_start or not self.path.exists() else self.path.stat().st_size
        self._rest = b""

    def read(self) -> list[dict]:
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return []
        if size < self.pos:  # the journal was replaced: read the new one from its start
            self.pos, self._rest = 0, b""
        if size == self.pos:
            return []
        with open(self.path, "rb") as f:
            f.seek(self.pos)
            blob = f.read(size - self.pos)
        self.pos += len(blob)
        lines = (self._rest + blob).split(b"\n")
        self._rest = lines.pop()  # a line still being written
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a torn line of a writer that died: skipped
        return out
