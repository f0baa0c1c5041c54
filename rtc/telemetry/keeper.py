"""The gateway's hook into what is kept: telemetry and events into the database, lifecycle events
and parameter changes into the journal, alarms evaluated on each telemetry tick.

Everything here runs between the gateway's publications and only queues: the database is
written by `rtc.telemetry.db.Store`'s own thread.
"""

from __future__ import annotations

import sys
import time

from rtc.telemetry import journal
from rtc.telemetry.alarms import AlarmEngine
from rtc.telemetry.db import Store
from rtc.telemetry.lifecycle import Lifecycle
from rtc.telemetry.provenance import provenance

__all__ = ["Keeper", "EXTRA"]

EXTRA = ("db_rows", "db_dropped", "alarms_active", "alarms_raised", "alarms_unacked")


class _Calibrations:
    """The loop's calibration generation (``{loop}_calgen``): a new one is a ``calib`` event."""

    def __init__(self, conf):
        self.conf, self.stream, self.seen = conf, None, -1

    def check(self) -> dict | None:
        import streams
        from rtc.calib.products import calgen_name, read_generation

        try:
            if self.stream is not None and self.stream.obsolete:  # the loop re-created it
                self.stream.close()
                self.stream = None
            if self.stream is None:
                self.stream = streams.open(calgen_name(self.conf))
            if self.stream.cnt == self.seen:
                return None
            self.seen = self.stream.cnt
            g = read_generation(self.stream.read().data)
        except streams.StreamError:
            self.stream = None
            return None
        if g.gen == 0:
            return None
        return {"generation": g.gen, "calibration": g.kind, "nmodes": g.nmodes, "streams": g.ids}

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()


class Keeper:
    """One per gateway (`rtc.gateway.server.Gateway`)."""

    def __init__(self, conf):
        self.conf = conf
        self.store = Store(conf)
        self.lifecycle = Lifecycle()
        self.alarms = AlarmEngine(conf)
        self.calibrations = _Calibrations(conf)
        self._said = ""
        self.tail = journal.Tail(journal.journal_path(conf), from_start=True)  # the store skips what it has
        journal.append(conf, "start", "gateway", proc="gateway", **provenance(conf))

    def tick(self, snaps: list[tuple[str, dict]], messages: list[dict], publish) -> None:
        """After a scan: `messages` are the telemetry records just published; `publish(key_suffix, obj)`
        puts an alarm message on zenoh."""
        for msg in messages:
            self.store.telemetry(msg)
        cal = self.calibrations.check()
        if cal is not None:
            journal.append(self.conf, "calib", f"calibration generation {cal['generation']} ({cal['calibration']}, "
                                               f"{cal['nmodes']} modes) loaded", proc="calib", **cal)
        for ev in self.lifecycle.update(snaps):
            journal.append(self.conf, ev.pop("kind"), ev.pop("text"), proc=ev.pop("proc"), **ev)
        for a in self.alarms.update(messages, time.time()):
            publish(journal.append(self.conf, "alarm", a["text"], proc=a["proc"],
                                   **{k: v for k, v in a.items() if k not in ("text", "proc")}))
        if self.store.error != self._said:  # the database's trouble, once each time it changes
            self._said = self.store.error
            if self._said:
                print(f"gateway: telemetry database {self.store.url}: {self._said}", file=sys.stderr)
        for ev in self.tail.read():
            if ev.get("kind") == "ack" and self.alarms.ack(ev.get("alarm", ""), ev.get("login", "local")):
                publish(ev)
            self.store.event(ev)

    def param_set(self, proc: str, name: str, value, login: str) -> None:
        """A parameter was set through the gateway by `login`."""
        journal.append(self.conf, "param", f"{proc}.{name} = {value!r}", proc=proc, login=login, name=name, value=value)
        if isinstance(value, (int, float)):
            self.store.sample(f"{proc}.{name}", time.time(), float(value))

    def figures(self) -> dict[str, float]:
        a = self.alarms
        return {"db_rows": self.store.rows, "db_dropped": self.store.dropped, "alarms_active": len(a.active),
                "alarms_raised": a.raised, "alarms_unacked": sum(1 for x in a.active.values() if not x.get("acked"))}

    def close(self) -> None:
        try:
            journal.append(self.conf, "stop", "gateway", proc="gateway")
            for ev in self.tail.read():
                self.store.event(ev)
        finally:
            self.calibrations.close()
            self.store.close()
        if self.store.error:
            print(f"gateway: telemetry database: {self.store.error}", file=sys.stderr)
