"""Answering parameter queries on ``rtc/{loop}/{proc}/param/{name}``.

- a get with no payload answers each matching parameter's record (``name``, ``value``, ``min``,
  ``max``, ``doc``, plus ``unit``, ``type``, ``readonly``, ``size``), one reply per parameter,
  on the parameter's own key: ``rtc/pl0/ctrl/param/*`` lists them all;
- a get whose payload is JSON ``{"value": V}`` on one concrete key validates V (rtc.params
  ``ParamBlock.set``: type, range, finite, length), writes it, and answers the applied record;
- anything refused (unknown process or parameter, bad JSON, wrong type, NaN, inf, out of
  range, read-only, a set on a wildcard) answers one error reply ``{"error": message, "key": key}``
  and changes nothing.

`answer` is zenoh-free: it maps (key, payload) to replies, so it is tested on real blocks
without a session; `handle_query` wires it to a zenoh query.
"""

from __future__ import annotations

import json
import math
from typing import Any

import zenoh

from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import param_key, split_param_key
from rtc.gateway.registry import Registry
from rtc.gateway.telemetry import to_json_ready
from rtc.params import ParamError

__all__ = ["answer", "handle_query", "parse_set_payload"]

def _reject_constant(name: str) -> float:
    raise GatewayError(f"value {name} is not finite; parameters take finite numbers only")


def parse_set_payload(payload: bytes) -> Any:
    """The V of a ``{"value": V}`` payload.

    Raises
    ------
    GatewayError
        Not JSON, not an object with exactly the key ``value``, or a NaN/Infinity literal.
    """
    try:
        text = payload.decode()
        obj = json.loads(text, parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise GatewayError("set payload is not UTF-8 text; send JSON {\"value\": V}") from None
    except json.JSONDecodeError as exc:
        raise GatewayError(f"set payload {text[:60]!r} is not JSON ({exc.msg}); send {{\"value\": V}}") from None
    if not isinstance(obj, dict) or set(obj) != {"value"}:
        raise GatewayError(f"set payload {text[:60]!r} must be a JSON object {{\"value\": V}}")
    value = obj["value"]
    if isinstance(value, float) and not math.isfinite(value):  # 1e999 parses to inf
        raise GatewayError(f"value {text[:60]} is not finite; parameters take finite numbers only")
    return value


def _is_wild(chunk: str) -> bool:
    return any(c in chunk for c in "*$")


def answer(registry: Registry, key: str, payload: bytes | None) -> list[tuple[str, dict]]:
    """The replies to a parameter query: [(reply key, record)].

    Parameters
    ----------
    registry : Registry
        The loop's processes.
    key : str
        The query's key expression, e.g. ``rtc/pl0/ctrl/param/gain`` or ``rtc/pl0/ctrl/param/*``
        (any zenoh key expression that intersects parameter keys, e.g. ``rtc/pl0/**``).
    payload : bytes or None
        None or empty for a read; ``{"value": V}`` for a set.

    Raises
    ------
    GatewayError
        What was refused, in one sentence; nothing has changed.
    """
    try:
        loop, proc, name = split_param_key(key)
    except GatewayError:
        loop, proc, name = registry.loop, "*", "*"  # another shape (rtc/pl0/**): list what intersects
    setting = bool(payload)
    value = parse_set_payload(payload) if setting else None
    if setting and (_is_wild(key) or loop != registry.loop):
        raise GatewayError(f"cannot set {key}: a set needs one process and one parameter, no wildcard")
    query_ke = zenoh.KeyExpr(key)
    replies = []
    with registry.locked() as entries:
        known = sorted(p for p, e in entries.items() if e.params is not None)
        if not _is_wild(proc) and proc not in known:
            raise GatewayError(f"no process {proc!r} with parameters in loop {loop!r} "
                               f"(running: {', '.join(known) or 'none'})")
        for p in known if _is_wild(proc) else [proc]:
            pb = entries[p].params
            if not _is_wild(name) and not _is_wild(proc) and name not in pb.names:
                raise GatewayError(f"{loop}.{p} has no parameter {name!r} (known: {', '.join(pb.names)})")
            for n in pb.names:
                reply_key = param_key(registry.loop, p, n)
                if not zenoh.KeyExpr(reply_key).intersects(query_ke):
                    continue
                try:
                    if setting:
                        pb.set(n, value)
                    replies.append((reply_key, to_json_ready(pb.record(n))))
                except ParamError as exc:
                    raise GatewayError(str(exc)) from None
    return replies


def handle_query(registry: Registry, query: zenoh.Query) -> None:
    """Zenoh queryable callback: answer `query` with records or one error reply."""
    key = str(query.key_expr)
    payload = query.payload.to_bytes() if query.payload is not None else None
    try:
        replies = answer(registry, key, payload)
    except GatewayError as exc:
        query.reply_err(json.dumps({"error": str(exc), "key": key}))
        return
    except Exception as exc:  # a bug must not kill zenoh's thread silently, and must reach the client
        query.reply_err(json.dumps({"error": f"gateway error: {type(exc).__name__}: {exc}", "key": key}))
        return
    for reply_key, record in replies:
        query.reply(reply_key, json.dumps(record, allow_nan=False))
