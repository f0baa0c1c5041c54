"""Triggers: the flight recorder's frames around an event, kept beyond retention.

An event of a kind in `rtc.telemetry.journal.TRIGGERS` (an operator's ``rtc mark``, an alarm,
the watchdog, a process death) at time T keeps every frame of ``[T - logger.trigger_s,
T + logger.trigger_s]``: once the recorder has written past the window's end, the frames are read
back from the segments and written as an ordinary recording (`rtc.ops.record.save`) into
``{flight}/kept/UTC-KIND/``, with the event in ``event.json``. Retention never touches ``kept``.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

from rtc.durable import fsync_dir, write_atomic
from rtc.errors import RTCError
from rtc.flight import reader
from rtc.flight.recorder import CHUNK_S
from rtc.ops import record as rec
from rtc.telemetry.journal import TRIGGERS

__all__ = ["Keeper", "SETTLE_S"]

SETTLE_S = CHUNK_S + 1.5  # s after a window's end until its last chunk is surely on disk


class Keeper:
    """Follow events; write the window around each trigger once the recorder has passed it."""

    def __init__(self, conf, root: Path):
        self.conf, self.root, self.span = conf, Path(root), conf.logger.trigger_s
        self.pending: list[dict] = []
        self.kept: list[Path] = []

    def offer(self, events: list[dict]) -> None:
        self.pending += [e for e in events if e.get("kind") in TRIGGERS]

    def due(self, now: float | None = None) -> list[Path]:
        """Write every window that has ended; return the folders written."""
        now = time.time() if now is None else now
        out = []
        for ev in [e for e in self.pending if now >= e["time_unix"] + self.span + SETTLE_S]:
            self.pending.remove(ev)
            out.append(self.keep(ev))
        return out

    def keep(self, ev: dict) -> Path:
        t = float(ev["time_unix"])
        recs = reader.load(self.root, t - self.span, t + self.span)
        if not any(len(r) for r in recs.values()):
            raise RTCError(f"no frame recorded around the {ev['kind']} event at {t:.3f} (is the recorder running?)")
        slug = re.sub(r"[^a-z0-9]+", "-", f"{ev['kind']} {ev.get('text', '')}".lower()).strip("-")[:40]
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(t)) + f".{int((t % 1) * 1000):03d}Z"
        folder = self.root / "kept" / f"{stamp}-{slug}"
        part = folder.with_name("." + folder.name)  # whole or not there: written aside, then renamed
        rec.save(self.conf, recs, part)
        write_atomic(part / "event.json", json.dumps({**ev, "window_s": [t - self.span, t + self.span]}, indent=1))
        os.rename(part, folder)
        fsync_dir(folder.parent)
        self.kept.append(folder)
        return folder
