"""Answering parameter queries: reads on ``rtc/{loop}/{proc}/param/{name}``, sets on ``.../set/{name}``.

- a get on a param key answers each matching parameter's record (``name``, ``value``, ``min``,
  ``max``, ``doc``, plus ``unit``, ``type``, ``readonly``, ``size``, ``remote_min``,
  ``remote_max``), one reply per parameter, on the parameter's own key:
  ``rtc/pl0/ctrl/param/*`` lists them all; a payload there is refused;
- a get whose payload is JSON ``{"value": V}`` on one concrete set key validates V (rtc.params
  ``ParamBlock.set``: type, range, finite, length; and the parameter's remote limits), writes
  it, and answers the applied record (on the set key: zenoh replies on the query's key). Sets have their own key so that zenoh's
  access control, which filters by key and cannot see a payload, can allow them to operators only;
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
from rtc.gateway.keys import param_key, set_key, split_param_key
from rtc.gateway.registry import Registry
from rtc.gateway.telemetry import to_json_ready
from rtc.params import ParamError

__all__ = ["answer", "answer_read", "answer_set", "handle_query", "parse_set_payload"]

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
    except ValueError as exc:  # an integer of more than 4300 digits (Python's int parsing limit)
        raise GatewayError(f"set payload of {len(text)} characters refused: {exc}") from None
    if not isinstance(obj, dict) or set(obj) != {"value"}:
        raise GatewayError(f"set payload {text[:60]!r} must be a JSON object {{\"value\": V}}")
    value = obj["value"]
    if isinstance(value, float) and not math.isfinite(value):  # 1e999 parses to inf
        raise GatewayError(f"value {text[:60]} is not finite; parameters take finite numbers only")
    return value


def _is_wild(chunk: str) -> bool:
    return any(c in chunk for c in "*$")


def _record(pb: Any, name: str) -> dict:
    """The block's record of `name`, with the remote limits a set from here is held to."""
    rec = to_json_ready(pb.record(name))
    decl = next(p for p in pb.params if p.name == name)
    rec["remote_min"], rec["remote_max"] = decl.remote_min, decl.remote_max
    return rec


def answer(registry: Registry, key: str, payload: bytes | None) -> list[tuple[str, dict]]:
    """The replies to a parameter query, read or set by the key's kind: [(reply key, record)].

    Parameters
    ----------
    registry : Registry
        The loop's processes.
    key : str
        ``rtc/{loop}/{proc}/param/{name}`` (a read; wildcards allowed, and any key expression
        that intersects parameter keys, e.g. ``rtc/pl0/**``), or ``rtc/{loop}/{proc}/set/{name}``
        (a set: one concrete key).
    payload : bytes or None
        A read takes none; a set takes ``{"value": V}``.

    Raises
    ------
    GatewayError
        What was refused, in one sentence; nothing has changed.
    """
    parts = str(key).split("/")
    if len(parts) == 5 and parts[3] == "set":
        return answer_set(registry, key, payload)
    return answer_read(registry, key, payload)


def _entries_for(entries: dict, loop: str, proc: str, name: str, key: str) -> list[tuple[str, Any]]:
    known = sorted(p for p, e in entries.items() if e.params is not None)
    if not _is_wild(proc) and proc not in known:
        raise GatewayError(f"no process {proc!r} with parameters in loop {loop!r} "
                           f"(running: {', '.join(known) or 'none'})")
    out = []
    for p in known if _is_wild(proc) else [proc]:
        pb = entries[p].params
        if not _is_wild(name) and not _is_wild(proc) and name not in pb.names:
            raise GatewayError(f"{loop}.{p} has no parameter {name!r} (known: {', '.join(pb.names)})")
        out.append((p, pb))
    return out


def answer_read(registry: Registry, key: str, payload: bytes | None = None) -> list[tuple[str, dict]]:
    """The records of the parameters a read key matches (see `answer`).

    A payload is refused: sets have their own key (``rtc/{loop}/{proc}/set/{name}``), so that
    zenoh's access control can allow reads to viewers and sets to operators only.
    """
    try:
        loop, proc, name = split_param_key(key)
    except GatewayError:
        loop, proc, name = registry.loop, "*", "*"  # another shape (rtc/pl0/**): list what intersects
    if payload:
        raise GatewayError(f"{key} is a read key and takes no payload; a set goes to "
                           f"{set_key(registry.loop, proc, name)} (Client.set, `rtc set`)")
    query_ke = zenoh.KeyExpr(key)
    replies = []
    with registry.locked() as entries:
        for p, pb in _entries_for(entries, loop, proc, name, key):
            for n in pb.names:
                reply_key = param_key(registry.loop, p, n)
                if zenoh.KeyExpr(reply_key).intersects(query_ke):
                    replies.append((reply_key, _record(pb, n)))
    return replies


def answer_set(registry: Registry, key: str, payload: bytes | None) -> list[tuple[str, dict]]:
    """Validate and write one parameter from a set key; [(set key, applied record)] (see `answer`).

    The value is held to the parameter's remote limits (`Param.validate_remote`) as well as to
    its local ones: the gateway is the path of every remote client.
    """
    loop, proc, name = split_param_key(key, "set")
    if not payload:
        raise GatewayError(f"a set on {key} needs the payload {{\"value\": V}}")
    value = parse_set_payload(payload)
    if _is_wild(key) or loop != registry.loop:
        raise GatewayError(f"cannot set {key}: a set needs one process and one parameter, no wildcard")
    with registry.locked() as entries:
        [(p, pb)] = _entries_for(entries, loop, proc, name, key)
        decl = next(d for d in pb.params if d.name == name)
        where = f"{loop}.{p}.{name}"
        try:
            if not decl.readonly:  # a read-only one is refused by the block, naming why
                decl.validate_remote(value, where)
            pb.set(name, value)
        except ParamError as exc:
            raise GatewayError(str(exc)) from None
        return [(set_key(registry.loop, p, name), _record(pb, name))]  # zenoh replies on the query's key


def handle_query(registry: Registry, query: zenoh.Query, on_set=None) -> None:
    """Zenoh queryable callback (read and set keys): answer `query` with records or one error reply.

    A wildcard query with no payload that reaches the set queryable (e.g. ``rtc/pl0/**``) gets
    no reply from it: it is a read, answered by the read queryable.

    ``on_set(proc, name, value, login)`` is told of each parameter set, with the login the client
    attached (`rtc.gateway.client.Client.login`; zenoh's access control decided it may set), or
    ``"local"``.
    """
    key = str(query.key_expr)
    payload = query.payload.to_bytes() if query.payload is not None else None
    parts = key.split("/")
    if len(parts) != 5 or parts[3] != "param":  # reaches the set queryable
        if not payload and _is_wild(key):
            return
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
        if on_set is not None and reply_key.split("/")[3] == "set":
            login = query.attachment.to_string() if query.attachment is not None else "local"
            _, proc, name = split_param_key(reply_key, "set")
            on_set(proc, name, record.get("value"), login[:64] or "local")
