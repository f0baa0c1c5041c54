"""The gateway: one zenoh peer session serving a loop's telemetry, parameters, liveliness, streams.

Runs in the calling thread at the telemetry rate (10 Hz): scan the processes, publish each
one's telemetry, keep the liveliness tokens, and sleep until the next tick. Parameter queries
are answered on zenoh's threads; each republished stream has its own thread. Nothing here
spins or holds a lock that an RT process waits on: parameters are written through
``ParamBlock.set`` (the RT reader side of it is lock-free).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable

import zenoh

import streams
from rtc.gateway import actions, telemetry, views
from rtc.gateway.keys import param_key, set_key, telemetry_key
from rtc.gateway.paramquery import handle_query
from rtc.gateway.registry import Registry
from rtc.gateway.session import open_session, peer_config
from rtc.gateway.settings import GatewaySettings
from rtc.gateway.streampub import StreamPublisher
from rtc.params import StatusBlock
from rtc.telemetry import keeper

__all__ = ["Gateway", "GATEWAY_PROC"]

GATEWAY_PROC = "gateway"  # the gateway's own status block and liveliness token: rtc/{loop}/gateway
_EXTRA = ("cpu_pct", "stream_messages", "stream_frames", "stream_gaps", "streams_watched", "processes", *keeper.EXTRA)


class _DmLatency:
    """End-to-end latency of the last DM frame, off the ``dm{NN}disp`` source stamp (ms)."""

    def __init__(self, name: str):
        self.name = name
        self._s = None
        self._lock = threading.Lock()  # read from the tick thread and from zenoh's query threads

    def read_ms(self) -> float | None:
        with self._lock:
            return self._read_ms()

    def _read_ms(self) -> float | None:
        try:
            if self._s is None:
                self._s = streams.open(self.name)
            if self._s.source_cnt <= 0 or not self._s.writer_alive():
                return None
            return (self._s.write_time_ns - self._s.source_time_ns) / 1e6
        except streams.StreamError:
            self._close()
            return None

    def close(self) -> None:
        with self._lock:
            self._close()

    def _close(self) -> None:
        if self._s is not None:
            self._s.close()
            self._s = None


class _Cpu:
    """This process's CPU use, percent of one core, over the last ~1 s."""

    def __init__(self):
        self._t, self._c = time.monotonic(), sum(os.times()[:2])
        self.pct = 0.0

    def update(self) -> float:
        t, c = time.monotonic(), sum(os.times()[:2])
        if t - self._t >= 1.0:
            self.pct = 100.0 * (c - self._c) / (t - self._t)
            self._t, self._c = t, c
        return self.pct


class Gateway:
    """Serve one loop on zenoh until stopped.

    Parameters
    ----------
    settings : GatewaySettings
        Loop name, endpoints, telemetry rate, streams to republish.
    """

    def __init__(self, settings: GatewaySettings):
        self.settings = settings
        self.ticks = 0
        self.kept: keeper.Keeper | None = None

    def serve(self, stop: threading.Event, on_ready: Callable[[zenoh.Session], None] | None = None) -> None:
        """Run until `stop` is set; the session is closed and every token withdrawn on return.

        Raises
        ------
        UnreachableError
            If the session cannot be opened (listen port taken, connect endpoint refused).
        """
        s = self.settings
        with open_session(peer_config(s.listen, s.connect, loop=s.loop, security=s.security), "gateway") as session:
            status = StatusBlock.create(s.loop, GATEWAY_PROC, extra=_EXTRA)
            registry = Registry(s.loop, session)
            declared = []
            pubs: list[StreamPublisher] = []
            dm = _DmLatency(f"dm{s.dm_index:02d}disp")
            kept = None
            try:
                status.set_state("starting")
                kept = keeper.Keeper(s.conf) if s.conf is not None else None  # the database, the alarms
                on_set = kept.param_set if kept is not None else None
                for key in (param_key(s.loop, "*", "**"), set_key(s.loop, "*", "**")):
                    declared.append(session.declare_queryable(key, lambda q: handle_query(registry, q, on_set)))
                declared.append(session.declare_queryable(
                    telemetry_key(s.loop, "*"), lambda q: self._answer_telemetry(registry, dm, q)))
                pubs = [StreamPublisher(session, s.loop, spec, stop) for spec in s.streams]
                for p in pubs:
                    p.start()
                declared += views.register(session, s, stop) + actions.register(session, s)  # dashboard
                status.set_state("running")
                self.kept = kept
                self._run(session, registry, status, pubs, dm, stop, lambda: on_ready and on_ready(session))
            finally:  # every step, even if one fails: the session must close (zenoh hangs otherwise)
                stop.set()
                steps = [*(lambda p=p: p.join(timeout=0.5) for p in pubs), *(d.undeclare for d in declared),
                         registry.close, dm.close, *([kept.close] if kept is not None else []),
                         lambda: status.set_state("stopped"), status.unlink, status.close]
                for step in steps:
                    try:
                        step()
                    except Exception as exc:
                        print(f"gateway: clean-up step failed: {type(exc).__name__}: {exc}", file=sys.stderr)

    def _run(self, session, registry, status, pubs, dm, stop: threading.Event, ready: Callable) -> None:
        period = 1.0 / self.settings.telemetry_hz
        cpu = _Cpu()
        next_tick = time.monotonic()
        while not stop.is_set():
            t0 = time.monotonic_ns()
            snaps = registry.scan()
            msgs = []
            for proc, snap in snaps:
                msg = self._message(registry, dm, proc, snap)
                session.put(telemetry_key(self.settings.loop, proc), telemetry.encode(msg))
                msgs.append(msg)
            if self.kept is not None:  # after the publications: it only queues for the database
                self.kept.tick(snaps, msgs, lambda ev: session.put(
                    f"rtc/{self.settings.loop}/alarm/{ev.get('alarm', '')}", telemetry.encode(ev)))
                for k, v in self.kept.figures().items():
                    status.set_extra(k, v)
            status.set_extra("cpu_pct", cpu.update())
            status.set_extra("stream_messages", sum(p.messages for p in pubs))
            status.set_extra("stream_frames", sum(p.frames_sent for p in pubs))
            status.set_extra("stream_gaps", sum(p.gaps for p in pubs))
            status.set_extra("streams_watched", sum(p.watching for p in pubs))
            status.set_extra("processes", len(snaps))
            errors = [f"{p.spec.name}: {p.error}" for p in pubs if p.error]
            if errors:
                status.set_state("error", "; ".join(errors)[:200])
            status.tick(time.monotonic_ns() - t0)
            if self.ticks == 0:
                ready()  # after the first scan: tokens and telemetry of running processes exist
            self.ticks += 1
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:  # fell behind (machine busy): skip the lost ticks rather than burst
                next_tick, delay = time.monotonic(), 0.0
            stop.wait(delay)

    def _message(self, registry: Registry, dm: _DmLatency, proc: str, snap: dict, bump: bool = True) -> dict:
        with registry.locked() as entries:
            entry = entries.get(proc)
            seq = entry.seq if entry is not None else 0
            if entry is not None and bump:
                entry.seq += 1
        latency = dm.read_ms() if proc == "dmcomb" else None
        return telemetry.telemetry_message(self.settings.loop, proc, snap, seq, latency)

    def _answer_telemetry(self, registry: Registry, dm: _DmLatency, query: zenoh.Query) -> None:
        """A get on ``rtc/{loop}/{proc}/telemetry`` answers a fresh snapshot per matching process."""
        try:
            with registry.locked() as entries:
                snaps = [(p, e.status.snapshot()) for p, e in sorted(entries.items()) if e.status is not None]
            for proc, snap in snaps:
                key = telemetry_key(self.settings.loop, proc)
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    query.reply(key, telemetry.encode(self._message(registry, dm, proc, snap, bump=False)))
        except Exception as exc:  # report, never kill zenoh's thread
            query.reply_err(json.dumps({"error": f"gateway error: {type(exc).__name__}: {exc}"}))
