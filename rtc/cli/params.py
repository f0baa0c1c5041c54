"""``rtc get PROC.PARAM``, ``rtc set PROC.PARAM VALUE``, ``rtc params PROC``."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from rtc.cli.common import add_common, open_client, print_json, split_target
from rtc.cli.table import console

__all__ = ["register_get", "register_set", "register_params", "parse_value", "format_value"]


def parse_value(text: str) -> Any:
    """VALUE of ``rtc set`` as JSON (``0.05``, ``true``, ``[1, 2]``); anything else is a string.

    A string is sent as is and refused by the gateway's validation, which names what the
    parameter takes. ``nan``, ``inf`` and ``NaN``-like JSON are refused here.
    """
    try:
        value = json.loads(text, parse_constant=lambda c: float(c))
    except json.JSONDecodeError:
        return text
    except ValueError as exc:  # an integer of more than 4300 digits
        from rtc.gateway.errors import RefusedError

        raise RefusedError(f"VALUE of {len(text)} characters refused: {exc}") from None
    flat = value if isinstance(value, list) else [value]
    if any(isinstance(v, float) and not math.isfinite(v) for v in flat):
        from rtc.gateway.errors import RefusedError

        raise RefusedError(f"VALUE {text!r} is not finite; parameters take finite numbers only")
    return value


def format_value(value: Any) -> str:
    """A value as the tables print it (6 significant digits, vectors shortened)."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        items = [format_value(v) for v in value[:8]]
        return "[" + ", ".join(items) + (", ...]" if len(value) > 8 else "]")
    return str(value)


def _range(rec: dict) -> str:
    if rec.get("type") == "bool":
        return "true|false"
    return f"[{format_value(rec.get('min'))}, {format_value(rec.get('max'))}]"


def _line(proc: str, rec: dict) -> str:
    unit = f" {rec['unit']}" if rec.get("unit") else ""
    ro = "  (read-only)" if rec.get("readonly") else ""
    return f"{proc}.{rec['name']} = {format_value(rec['value'])}{unit}  {_range(rec)}  {rec.get('doc', '')}{ro}"


def _get(args: argparse.Namespace) -> int:
    proc, name = split_target(args.target)
    with open_client(args) as client:
        rec = client.get(proc, name)
    print_json(rec) if args.json else print(_line(proc, rec))
    return 0


def _set(args: argparse.Namespace) -> int:
    proc, name = split_target(args.target)
    value = parse_value(args.value)
    with open_client(args) as client:
        before = client.get(proc, name)["value"]
        rec = client.set(proc, name, value)
    if args.json:
        print_json(dict(rec, previous=before))
    else:
        print(f"{proc}.{name} = {format_value(rec['value'])} (was {format_value(before)})")
    return 0


def _params(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        recs = client.params(args.proc)
    if args.json:
        print_json(recs)
        return 0
    from rich.table import Table

    table = Table(title=f"{client.loop}.{args.proc} parameters", title_justify="left")
    for col in ("name", "value", "unit", "range", "doc"):
        table.add_column(col)
    for r in recs:
        doc = r.get("doc", "") + (" (read-only)" if r.get("readonly") else "")
        table.add_row(r["name"], format_value(r["value"]), r.get("unit") or "", _range(r), doc)
    console().print(table)
    return 0


def register_get(sub: argparse._SubParsersAction) -> None:
    """``rtc get PROC.PARAM``."""
    p = sub.add_parser("get", help="read one parameter", description="Read one parameter of a running process.")
    p.add_argument("target", metavar="PROC.PARAM", help="e.g. ctrl.gain")
    add_common(p).set_defaults(func=_get)


def register_set(sub: argparse._SubParsersAction) -> None:
    """``rtc set PROC.PARAM VALUE``."""
    p = sub.add_parser("set", help="set one parameter (validated, takes effect next frame)",
                       description="Set one parameter; VALUE is JSON: 0.05, true, [1, 2].")
    p.add_argument("target", metavar="PROC.PARAM", help="e.g. ctrl.gain")
    p.add_argument("value", metavar="VALUE", help="JSON value: 0.05, true, [1, 2]")
    add_common(p).set_defaults(func=_set)


def register_params(sub: argparse._SubParsersAction) -> None:
    """``rtc params PROC``."""
    p = sub.add_parser("params", help="list a process's parameters", description="List a process's parameters.")
    p.add_argument("proc", metavar="PROC", help="e.g. ctrl")
    add_common(p).set_defaults(func=_params)
