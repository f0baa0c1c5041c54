"""The telemetry database: every process's telemetry, parameter changes, calibrations, starts,
deaths, alarms and marks, kept for ``telemetry.keep_days``; SQLite by default, PostgreSQL by URL.

``telemetry.database``: empty for the SQLite file ``{run_dir}/telemetry.sqlite`` (no server),
``sqlite:///PATH``, or ``postgresql://user@host/db`` (psycopg 3). The same three tables either way::

    keys(id, name)                      a telemetry field or parameter: "ctrl.residual_rms", "ctrl.gain"
    samples(key_id, t, value)           its values, t Unix s; primary key (key_id, t): a range of one key
                                        is one index scan
    events(id, t, kind, proc, text, login, data)    the event journal (rtc.telemetry.journal), data JSON;
                                        indexes (t) and (kind, t)

`Store` is the gateway's writer: `Store.telemetry` and `Store.event` only queue (never block the
publishing thread); a thread connects (again and again while the server is down, saying why in
`Store.error`), writes the queue every ``telemetry.batch_s`` in one transaction, and removes rows
older than ``telemetry.keep_days`` once an hour. `Database` is the reader of
``rtc history``, ``rtc audit`` and ``rtc events``.
"""

from __future__ import annotations

import json
import math
import queue
import sqlite3
import threading
import time
from pathlib import Path

from rtc.errors import RTCError

__all__ = ["Database", "Store", "database_url", "numeric_fields", "QUEUE_MAX"]

QUEUE_MAX = 100_000       # items waiting for the writer; beyond, telemetry is dropped (counted), events never
RETENTION_EVERY_S = 3600.0
_FIELDS = ("loop_count", "missed_frames", "heartbeat_age_s", "rate_hz", "iter_us_median", "iter_us_p99",
           "iter_us_max", "latency_ms")

_SCHEMA = {
    "sqlite": (
        "CREATE TABLE IF NOT EXISTS keys (id INTEGER PRIMARY KEY, name TEXT UNIQUE NOT NULL)",
        "CREATE TABLE IF NOT EXISTS samples (key_id INTEGER NOT NULL, t REAL NOT NULL, value REAL, "
        "PRIMARY KEY (key_id, t)) WITHOUT ROWID",
        "CREATE TABLE IF NOT EXISTS events (id INTEGER PRIMARY KEY, t REAL NOT NULL, kind TEXT NOT NULL, "
        "proc TEXT, text TEXT, login TEXT, data TEXT)",
    ),
    "postgresql": (
        "CREATE TABLE IF NOT EXISTS keys (id SERIAL PRIMARY KEY, name TEXT UNIQUE NOT NULL)",
        "CREATE TABLE IF NOT EXISTS samples (key_id INTEGER NOT NULL, t DOUBLE PRECISION NOT NULL, "
        "value DOUBLE PRECISION, PRIMARY KEY (key_id, t))",
        "CREATE TABLE IF NOT EXISTS events (id BIGSERIAL PRIMARY KEY, t DOUBLE PRECISION NOT NULL, "
        "kind TEXT NOT NULL, proc TEXT, text TEXT, login TEXT, data TEXT)",
    ),
}
_INDEXES = ("CREATE INDEX IF NOT EXISTS events_t ON events (t)",
            "CREATE INDEX IF NOT EXISTS events_kind_t ON events (kind, t)",
            "CREATE INDEX IF NOT EXISTS samples_t ON samples (t)")  # retention deletes by t


def database_url(conf) -> str:
    """The conf's database: ``telemetry.database`` or the run dir's SQLite file."""
    return conf.telemetry.database or f"sqlite:///{Path(conf.loop.run_dir) / 'telemetry.sqlite'}"


def numeric_fields(msg: dict) -> dict[str, float]:
    """``{"PROC.FIELD": value}`` of a telemetry record (`rtc.gateway.telemetry`): its status
    numbers and its extras, finite values only."""
    proc = msg.get("proc", "?")
    out = {}
    for k, v in [*((f, msg.get(f)) for f in _FIELDS), *(msg.get("extra") or {}).items()]:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[f"{proc}.{k}"] = float(v)
    return out


class Database:
    """One connection to the telemetry database (not shared between threads)."""

    def __init__(self, url: str):
        self.url = url
        if url.startswith("sqlite:///"):
            self.kind, path = "sqlite", Path(url[len("sqlite:///"):])
            path.parent.mkdir(parents=True, exist_ok=True)
            self.conn = sqlite3.connect(path, timeout=30.0, check_same_thread=False)  # made here, used by one thread
            self.conn.execute("PRAGMA journal_mode=WAL")  # readers (rtc history) never block the writer
            self.conn.execute("PRAGMA synchronous=NORMAL")
            self.ph = "?"
        elif url.startswith(("postgresql://", "postgres://")):
            try:
                import psycopg
            except ImportError:
                raise RTCError("telemetry.database is PostgreSQL: install psycopg (pip install 'psycopg[binary]')") from None
            try:
                self.conn = psycopg.connect(url, autocommit=False, connect_timeout=5)
            except psycopg.Error as exc:
                raise RTCError(f"telemetry.database {url}: cannot connect ({str(exc).strip()})") from None
            self.kind, self.ph = "postgresql", "%s"
        else:
            raise RTCError(f"telemetry.database = {url!r}: expected '', sqlite:///PATH or postgresql://...")
        self._ids: dict[str, int] = {}
        with self._tx() as cur:
            for sql in (*_SCHEMA[self.kind], *_INDEXES):
                cur.execute(sql)

    def _tx(self):
        db = self

        class _T:
            def __enter__(self):
                self.cur = db.conn.cursor()
                return self.cur

            def __exit__(self, et, ev, tb):
                (db.conn.commit if et is None else db.conn.rollback)()
                self.cur.close()
        return _T()

    def _sql(self, text: str) -> str:
        return text.replace("?", self.ph)

    def _key_ids(self, cur, names) -> dict[str, int]:
        new = [n for n in set(names) if n not in self._ids]
        if new:
            cur.executemany(self._sql("INSERT INTO keys (name) VALUES (?) ON CONFLICT DO NOTHING"), [(n,) for n in new])
            for n in new:
                cur.execute(self._sql("SELECT id FROM keys WHERE name = ?"), (n,))
                self._ids[n] = cur.fetchone()[0]
        return self._ids

    # ------------------------------------------------------------------------- writing
    def write(self, samples: list[tuple[str, float, float]], events: list[dict]) -> None:
        """One transaction: samples (key, t, value) and events (journal records)."""
        with self._tx() as cur:
            if samples:
                ids = self._key_ids(cur, (k for k, _, _ in samples))
                cur.executemany(self._sql("INSERT INTO samples (key_id, t, value) VALUES (?, ?, ?) "
                                          "ON CONFLICT DO NOTHING"), [(ids[k], t, v) for k, t, v in samples])
            if events:
                cur.executemany(self._sql("INSERT INTO events (t, kind, proc, text, login, data) VALUES (?, ?, ?, ?, ?, ?)"),
                                [(e["time_unix"], e["kind"], e.get("proc", ""), e.get("text", ""), e.get("login", ""),
                                  json.dumps({k: v for k, v in e.items() if k not in _EVENT_COLUMNS}, default=str))
                                 for e in events])

    def retain(self, before: float) -> int:
        """Remove samples and events older than Unix time `before`; return the rows removed."""
        with self._tx() as cur:
            cur.execute(self._sql("DELETE FROM samples WHERE t < ?"), (before,))
            n = cur.rowcount
            cur.execute(self._sql("DELETE FROM events WHERE t < ?"), (before,))
            return n + cur.rowcount

    # ------------------------------------------------------------------------- reading
    def keys(self) -> list[str]:
        with self._tx() as cur:
            cur.execute("SELECT name FROM keys ORDER BY name")
            return [r[0] for r in cur.fetchall()]

    def history(self, key: str, since: float, until: float) -> list[tuple[float, float]]:
        """(t, value) of one key between two Unix times, oldest first."""
        with self._tx() as cur:
            cur.execute(self._sql("SELECT id FROM keys WHERE name = ?"), (key,))
            row = cur.fetchone()
            if row is None:
                return []
            cur.execute(self._sql("SELECT t, value FROM samples WHERE key_id = ? AND t >= ? AND t <= ? ORDER BY t"),
                        (row[0], since, until))  # the primary key's range: (key_id, t)
            return [(float(t), float(v)) for t, v in cur.fetchall()]

    def events(self, kinds: tuple[str, ...], since: float, until: float, limit: int = 10_000) -> list[dict]:
        """Events of the given kinds between two Unix times, oldest first."""
        marks = ", ".join("?" * len(kinds))
        with self._tx() as cur:
            cur.execute(self._sql(f"SELECT t, kind, proc, text, login, data FROM events WHERE kind IN ({marks}) "
                                  "AND t >= ? AND t <= ? ORDER BY t LIMIT ?"), (*kinds, since, until, limit))
            rows = cur.fetchall()
        return [{"time_unix": float(t), "kind": k, "proc": p, "text": x, "login": lg, **json.loads(d or "{}")}
                for t, k, p, x, lg, d in rows]

    def last_event_time(self) -> float:
        """Unix time of the newest event (0 if none)."""
        with self._tx() as cur:
            cur.execute("SELECT MAX(t) FROM events")
            t = cur.fetchone()[0]
        return float(t) if t is not None else 0.0

    def close(self) -> None:
        self.conn.close()


_EVENT_COLUMNS = ("time_unix", "kind", "proc", "text", "login")


class Store:
    """The gateway's batched, non-blocking writer into the database (see the module doc).

    Parameters
    ----------
    conf : rtc.config.Section
        ``telemetry.*`` and the run dir.
    """

    def __init__(self, conf, url: str | None = None):
        self.url = url or database_url(conf)
        self.batch_s, self.keep_s, self.sample_s = conf.telemetry.batch_s, conf.telemetry.keep_days * 86400.0, \
            conf.telemetry.sample_s
        self.q: queue.Queue = queue.Queue()
        self.dropped = self.rows = self.batches = 0
        self.error = ""
        self._last: dict[str, float] = {}
        self._stop = threading.Event()
        self._db: Database | None = None  # connected by the writer thread: a server down never holds the gateway
        self._after = 0.0  # events up to this time are in the database already (a gateway restarted)
        self._thread = threading.Thread(target=self._run, name="telemetry db", daemon=True)
        self._thread.start()

    def telemetry(self, msg: dict) -> None:
        """Queue a telemetry record's numbers (at most one record per process every telemetry.sample_s)."""
        t, proc = float(msg.get("time_unix", time.time())), msg.get("proc", "?")
        if t - self._last.get(proc, -math.inf) < self.sample_s:
            return
        self._last[proc] = t
        if self.q.qsize() >= QUEUE_MAX:
            self.dropped += 1
            return
        self.q.put_nowait(("s", [(k, t, v) for k, v in numeric_fields(msg).items()]))

    def sample(self, key: str, t: float, value: float) -> None:
        """Queue one value (a parameter just set)."""
        self.q.put_nowait(("s", [(key, t, float(value))]))

    def event(self, ev: dict) -> None:
        self.q.put_nowait(("e", ev))  # events are never dropped

    def _connect(self) -> bool:
        if self._db is None:
            try:
                self._db = Database(self.url)
                self._after = self._db.last_event_time()
            except Exception as exc:  # said in the gateway's status and log; tried again at the next batch
                self.error = f"{type(exc).__name__}: {exc}"[:200]
                self._db = None
        return self._db is not None

    def _drain(self) -> None:
        if not self._connect():
            return  # the queue waits (bounded: telemetry beyond QUEUE_MAX is dropped, counted)
        samples, events = [], []
        while True:
            try:
                kind, item = self.q.get_nowait()
            except queue.Empty:
                break
            if kind == "s":
                samples.extend(item)
            elif item.get("time_unix", 0.0) > self._after:
                events.append(item)
        if samples or events:
            try:
                self._db.write(samples, events)
                self.rows += len(samples) + len(events)
                self.batches += 1
                self.error = ""
            except Exception as exc:  # a server gone: said in the gateway's status; rows of this batch lost
                self.error = f"{type(exc).__name__}: {exc}"[:200]
                self.dropped += len(samples) + len(events)

    def _run(self) -> None:
        t_retain = 0.0
        while not self._stop.wait(self.batch_s):
            self._drain()
            if self._db is not None and time.monotonic() - t_retain >= RETENTION_EVERY_S:
                t_retain = time.monotonic()
                try:
                    self._db.retain(time.time() - self.keep_s)
                except Exception as exc:
                    self.error = f"retention: {type(exc).__name__}: {exc}"[:200]
        self._drain()

    def close(self) -> None:
        """Write what is queued and close."""
        self._stop.set()
        self._thread.join()
        if self._db is not None:
            self._db.close()
