"""``rtc conf``: a conf as the loop loads it, every key with its value and the file and line that
set it (a conf on a base: the base's or its own), or ``default`` for a key no file sets."""

from __future__ import annotations

import argparse
import difflib
import json

__all__ = ["register"]


def _leaves(node, prefix: str = ""):
    """(dotted key, value) of every leaf of a conf tree (lists are leaves)."""
    from rtc.config import Section

    for k in node.keys():
        v = node[k]
        if isinstance(v, Section):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _shown(value) -> str:
    return json.dumps(value, default=str)


def _conf(args: argparse.Namespace) -> int:
    from rtc.config import _plain, load_with_origins
    from rtc.errors import ConfigError

    conf, origins = load_with_origins(args.conf)
    rows = [(k, _plain(v), origins.get(k, "default")) for k, v in _leaves(conf)]  # values as JSON has them
    names = {k.rsplit(".", i)[0] for k, _, _ in rows for i in range(k.count(".") + 1)}  # keys and sections
    for want in args.keys:
        if want not in names:
            close = difflib.get_close_matches(want, sorted(names), n=1)
            raise ConfigError(f"{conf.path}: no key {want!r} in the conf" + (f" (did you mean {close[0]!r}?)" if close else ""))
    if args.keys:
        rows = [r for r in rows if any(r[0] == w or r[0].startswith(w + ".") for w in args.keys)]
    if args.json:
        print(json.dumps({k: {"value": v, "from": o} for k, v, o in rows}, indent=1, default=str))
        return 0
    width = min(max(len(k) + len(_shown(v)) for k, v, _ in rows) + 3, 72)  # a long list runs past the column
    for k, v, o in rows:
        print(f"{k} = {_shown(v)}".ljust(width) + f"  {o}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """``rtc conf [KEY ...] [--conf FILE] [--json]``."""
    p = sub.add_parser("conf", help="show a conf as loaded: every key, its value, and the file and line that set it")
    p.add_argument("keys", nargs="*", metavar="KEY", help="only these keys or sections (e.g. control, loop.name)")
    p.add_argument("--conf", default=None, help="loop conf (default conf/plwfs.yaml)")
    p.add_argument("--json", action="store_true", help="print JSON: {key: {value, from}}")
    p.set_defaults(func=_conf)
