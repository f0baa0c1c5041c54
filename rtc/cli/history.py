"""``rtc history``, ``rtc audit``, ``rtc events``, ``rtc alarms``: what the telemetry database kept;
``rtc mark`` and ``rtc ack``: an operator's mark and acknowledgement, into the event journal.

They read the conf's database (``telemetry.database``, default the run dir's SQLite file) and
write the loop's journal (`rtc.telemetry.journal`) on this machine; no gateway is needed.
"""

from __future__ import annotations

import argparse
import difflib
import getpass
import re
import sys
import time
from datetime import datetime

from rtc.cli.common import UsageError, print_json

__all__ = ["register_history", "register_audit", "register_events", "register_mark", "register_ack",
           "register_alarms", "parse_time"]

_REL = re.compile(r"-?(\d+(?:\.\d+)?)([smhd])")  # 15m, -15m: 15 minutes ago
_UNIT = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_time(text: str, now: float | None = None) -> float:
    """``now``, ``90s``/``15m``/``2h``/``7d`` ago (``-2h`` too, as ``--since=-2h``), a Unix time, or an
    ISO date (local time unless it says)."""
    now = time.time() if now is None else now
    if text == "now":
        return now
    m = _REL.fullmatch(text)
    if m:
        return now - float(m[1]) * _UNIT[m[2]]
    try:
        return float(text)
    except ValueError:
        pass
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise UsageError(f"time {text!r}: expected now, 15m / 2h / 7d (ago), a Unix time or an ISO date "
                         "(2026-12-25T03:12)") from None


def _common(p: argparse.ArgumentParser, since: str = "1h") -> None:
    p.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    p.add_argument("--since", default=since, help=f"from (default {since} ago): 15m, 2h, 7d ago, Unix s, or an ISO date")
    p.add_argument("--until", default="now", help="to (default now)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _db(args):
    from rtc.config import load
    from rtc.telemetry.db import Database, database_url

    conf = load(args.conf)
    return conf, Database(database_url(conf))


def _window(args) -> tuple[float, float]:
    since, until = parse_time(args.since), parse_time(args.until)
    if until < since:
        raise UsageError(f"--until {args.until} is before --since {args.since}")
    return since, until


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t).isoformat(sep=" ", timespec="milliseconds")


def _history(args) -> int:
    from rtc.errors import RTCError

    conf, db = _db(args)
    try:
        since, until = _window(args)
        rows = db.history(args.key, since, until)
        if not rows and args.key not in db.keys():
            close = difflib.get_close_matches(args.key, db.keys(), n=3)
            raise RTCError(f"no key {args.key!r} in {db.url}" + (f"; did you mean {', '.join(close)}?" if close else
                                                                 " (keys are PROC.FIELD, e.g. mvm.residual_rms)"))
        events = db.events(("mark", "alarm", "restart", "death", "start", "param"), since, until) if args.plot else []
    finally:
        db.close()
    if args.json:
        print_json({"key": args.key, "since": since, "until": until, "t": [t for t, _ in rows], "value": [v for _, v in rows]})
    elif args.plot:
        _plot(args, rows, events)
    else:
        for t, v in rows:
            print(f"{_iso(t)}  {v:.6g}")
        print(f"# {len(rows)} values of {args.key}, {_iso(since)} .. {_iso(until)}", file=sys.stderr)
    return 0


def _plot(args, rows, events) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot([datetime.fromtimestamp(t) for t, _ in rows], [v for _, v in rows], lw=0.8)
    for ev in events:
        ax.axvline(datetime.fromtimestamp(ev["time_unix"]), color={"alarm": "r", "mark": "g"}.get(ev["kind"], "0.6"),
                   lw=0.6, ls="--")
    ax.set_ylabel(args.key)
    ax.set_title(f"{args.key}, with marks (green), alarms (red) and other events")
    fig.autofmt_xdate()
    out = args.plot
    fig.savefig(out, dpi=100, bbox_inches="tight")
    print(f"wrote {out}")


def _events_table(args, kinds: tuple[str, ...]) -> int:
    _, db = _db(args)
    try:
        since, until = _window(args)
        rows = db.events(kinds, since, until)
    finally:
        db.close()
    if args.json:
        print_json(rows)
        return 0
    for e in rows:
        print(f"{_iso(e['time_unix'])}  {e['kind']:8s} {e.get('proc') or '-':10s} {e.get('login') or '-':10s} {e['text']}")
    print(f"# {len(rows)} events", file=sys.stderr)
    return 0


def _mark(args) -> int:
    from rtc.config import load
    from rtc.telemetry import journal

    ev = journal.append(load(args.conf), args.kind, args.text, proc="operator", login=getpass.getuser())
    print_json(ev) if args.json else print(f"marked {_iso(ev['time_unix'])}: {args.text}")
    return 0


def _ack(args) -> int:
    from rtc.config import load
    from rtc.errors import RTCError
    from rtc.telemetry import journal

    conf = load(args.conf)
    names = [r.name for r in conf.alarms]
    if args.name not in names:
        raise RTCError(f"no alarm rule {args.name!r} in {conf.path}; its rules: {', '.join(names) or 'none'}")
    journal.append(conf, "ack", f"{args.name} acknowledged", proc="operator", login=getpass.getuser(), alarm=args.name)
    print(f"acknowledged {args.name}")
    return 0


def register_history(sub) -> None:
    p = sub.add_parser("history", help="a telemetry field or parameter over a time range, from the database")
    p.add_argument("key", help="PROC.FIELD or PROC.PARAM, e.g. mvm.residual_rms, ctrl.gain")
    _common(p)
    p.add_argument("--plot", default=None, metavar="PNG", help="draw it, with the events, into this PNG")
    p.set_defaults(func=_history)


def register_audit(sub) -> None:
    p = sub.add_parser("audit", help="who changed which parameter, and when (and calibration loads)")
    _common(p, "1d")
    p.set_defaults(func=lambda a: _events_table(a, ("param", "calib")))


def register_events(sub) -> None:
    p = sub.add_parser("events", help="starts, stops, restarts, deaths, alarms, acknowledgements and marks")
    _common(p, "1d")
    p.set_defaults(func=lambda a: _events_table(a, ("start", "stop", "restart", "death", "watchdog", "alarm", "ack",
                                                    "mark", "disk", "calib")))


def register_alarms(sub) -> None:
    p = sub.add_parser("alarms", help="alarms raised and acknowledged (from the database)")
    _common(p, "1d")
    p.set_defaults(func=lambda a: _events_table(a, ("alarm", "ack")))


def register_mark(sub) -> None:
    p = sub.add_parser("mark", help="mark this moment: the flight recorder keeps the frames around it")
    p.add_argument("text", help="what happened")
    p.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_mark, kind="mark")


def register_ack(sub) -> None:
    p = sub.add_parser("ack", help="acknowledge an alarm (by its rule's name)")
    p.add_argument("name")
    p.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    p.set_defaults(func=_ack)
