"""The flight recorder's life inside the logger: started, restarted when the loop's streams come
back, its housekeeping and triggers run between the logger's ticks, its figures in the status."""

from __future__ import annotations

import time

from rtc.errors import RTCError
from rtc.flight.keep import Keeper
from rtc.flight.recorder import FlightRecorder, flight_dir
from rtc.telemetry import journal
from rtc.telemetry.provenance import provenance

__all__ = ["Flight"]

RETRY_S = 2.0       # s between attempts to start the recorder while its streams are missing
HOUSEKEEP_S = 1.0   # s between retention and disk checks


class Flight:
    """Keep a `FlightRecorder` running; `tick` (about 10 Hz) does the rest."""

    EXTRA = ("flight_frames", "flight_mb", "flight_ratio", "flight_lost", "flight_paused", "flight_kept")

    def __init__(self, conf, log, status):
        self.conf, self.log, self.status = conf, log, status
        self.root = flight_dir(conf)
        self.rec: FlightRecorder | None = None
        self.keeper = Keeper(conf, self.root)
        self.tail = journal.Tail(journal.journal_path(conf))
        self.t_try = self.t_house = 0.0
        self.done = {"frames": 0, "bytes": 0, "raw_bytes": 0, "lost": 0}  # of recorders that ended
        self.last_error = ""

    def _start(self) -> None:
        try:
            rec = FlightRecorder(self.conf, provenance=provenance(self.conf))
            rec.start()
        except RTCError as exc:
            if str(exc) != self.last_error:
                self.log.warning("flight recorder waits: %s", exc)
                self.last_error = str(exc)
            return
        self.rec, self.last_error = rec, ""
        self.log.info("flight recorder: %s into %s (%s level %d)", ", ".join(rec.names), self.root,
                      rec.codec, rec.level)

    def _end(self) -> None:
        rec, self.rec = self.rec, None
        rec.stop()
        st = rec.stats()
        for k in self.done:
            self.done[k] += st[k]
        if rec.recorder_error is not None:
            self.log.warning("flight recorder ended: %s; starts again when the streams are back", rec.recorder_error)

    def tick(self) -> None:
        now = time.monotonic()
        if self.rec is not None and not self.rec.alive:
            self._end()
        if self.rec is None and now - self.t_try >= RETRY_S:
            self.t_try = now
            self._start()
        self.keeper.offer(self.tail.read())
        if now - self.t_house < HOUSEKEEP_S:
            return
        self.t_house = now
        if self.rec is not None:
            said = self.rec.housekeeping()
            if said:
                self.log.warning("flight recorder: %s", said)
                journal.append(self.conf, "disk", said, proc="logger", paused=self.rec.paused)
            if self.rec.error is not None:
                self.log.error("flight recorder cannot write: %s", self.rec.error)
        try:  # an event that fails is dropped (`Keeper.due` takes it off first), the others stay
            for folder in self.keeper.due():
                self.log.info("flight recorder kept %s", folder)
        except RTCError as exc:
            self.log.warning("flight recorder could not keep an event's frames: %s", exc)
        self._publish()

    def _publish(self) -> None:
        st = self.rec.stats() if self.rec is not None else {k: 0 for k in (*self.done, "paused")}
        total = {k: self.done[k] + st[k] for k in self.done}
        s = self.status
        s.set_extra("flight_frames", total["frames"])
        s.set_extra("flight_mb", total["bytes"] / 1e6)
        s.set_extra("flight_ratio", total["raw_bytes"] / total["bytes"] if total["bytes"] else 0.0)
        s.set_extra("flight_lost", total["lost"])
        s.set_extra("flight_paused", st["paused"])
        s.set_extra("flight_kept", len(self.keeper.kept))

    def stats(self) -> dict:
        return self.rec.stats() if self.rec is not None else {}

    def close(self) -> None:
        if self.rec is not None:
            self._end()
        self._publish()
