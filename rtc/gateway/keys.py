"""The zenoh key expressions of a loop (DESIGN.md, "Parameters, state and the zenoh gateway").

Every key the gateway and its clients use is built here, so the naming lives in one file:

===============================  ==========================================================
``rtc/{loop}/{proc}/telemetry``  status JSON, published at conf.zenoh.telemetry_hz
``rtc/{loop}/{proc}/param/{n}``  queryable: get = read (a payload is refused)
``rtc/{loop}/{proc}/set/{n}``    queryable: get with ``{"value": V}`` = set (operators only)
``rtc/{loop}/action/{name}``     queryable: run an action (calibrate, record, ...; operators only)
``rtc/{loop}/{proc}``            liveliness token while the process lives
``rtc/{loop}/stream/{name}``     a republished stream (decimated or full-rate batches)
``rtc/{loop}/view/{name}``       queryable: the latest frame of one loop stream (rtc/gateway/views.py)
``rtc/{loop}/action/{name}``     queryable: an action run on the RTC machine (rtc/gateway/actions.py)
===============================  ==========================================================

Reads and sets have their own keys because zenoh's access control filters by key expression
and message kind, and cannot tell a query with a payload from one without (`read_keys`,
`set_keys` and `action_keys` are the patterns the access-control rules are built from).
``stream``, ``view`` and ``action`` are therefore not valid process names.
"""

from __future__ import annotations

import re

from rtc.gateway.errors import GatewayError

__all__ = [
    "telemetry_key",
    "param_key",
    "liveliness_key",
    "stream_key",
    "set_key",
    "action_key",
    "view_key",
    "read_keys",
    "set_keys",
    "action_keys",
    "liveliness_keys",
    "RESERVED_PROCS",
    "split_param_key",
    "split_proc_key",
    "check_chunk",
]

ROOT = "rtc"
RESERVED_PROCS = ("stream", "action", "view")  # chunks that would make a process key collide with another kind
# A chunk is one '/'-separated piece of a key; zenoh reserves * $ # ? and '/' splits chunks.
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")


def check_chunk(what: str, value: str, *, wildcard: bool = False) -> str:
    """Return `value` if it is a valid key chunk, else raise GatewayError naming `what`.

    Parameters
    ----------
    what : str
        What the chunk is ("loop", "process", "parameter"), for the error message.
    value : str
        The chunk.
    wildcard : bool
        Accept ``*`` and ``**`` as well.
    """
    if wildcard and value in ("*", "**"):
        return value
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise GatewayError(f"{what} {value!r} is not a valid key chunk (letters, digits, _ . - only)")
    return value


def telemetry_key(loop: str, proc: str = "*") -> str:
    """``rtc/{loop}/{proc}/telemetry``; ``proc='*'`` subscribes to every process."""
    return f"{ROOT}/{check_chunk('loop', loop)}/{check_chunk('process', proc, wildcard=True)}/telemetry"


def param_key(loop: str, proc: str, name: str = "*") -> str:
    """``rtc/{loop}/{proc}/param/{name}``; ``name='*'`` lists a process's parameters."""
    return (
        f"{ROOT}/{check_chunk('loop', loop)}/{check_chunk('process', proc, wildcard=True)}"
        f"/param/{check_chunk('parameter', name, wildcard=True)}"
    )


def liveliness_key(loop: str, proc: str = "*") -> str:
    """``rtc/{loop}/{proc}``: the liveliness token of a live process."""
    return f"{ROOT}/{check_chunk('loop', loop)}/{check_chunk('process', proc, wildcard=True)}"


def set_key(loop: str, proc: str, name: str) -> str:
    """``rtc/{loop}/{proc}/set/{name}``: the set queryable of one parameter (no wildcard is served)."""
    return (f"{ROOT}/{check_chunk('loop', loop)}/{check_chunk('process', proc, wildcard=True)}"
            f"/set/{check_chunk('parameter', name, wildcard=True)}")


def action_key(loop: str, name: str = "*") -> str:
    """``rtc/{loop}/action/{name}``: an action of the loop (calibrate, record, disturbance)."""
    return f"{ROOT}/{check_chunk('loop', loop)}/action/{check_chunk('action', name, wildcard=True)}"


def read_keys(loop: str) -> list[str]:
    """What a viewer may query or subscribe to: parameters, telemetry, streams, the dashboard's views."""
    return [param_key(loop, "*", "**"), telemetry_key(loop, "*"), stream_key(loop, "**"), view_key(loop, "**")]


def liveliness_keys(loop: str) -> list[str]:
    """The liveliness tokens of a loop's processes."""
    return [liveliness_key(loop, "*")]


def set_keys(loop: str) -> list[str]:
    """What only an operator may query: the parameter sets."""
    return [set_key(loop, "*", "**")]


def action_keys(loop: str) -> list[str]:
    """What only an operator may query: the loop's actions."""
    return [action_key(loop, "**")]


def stream_key(loop: str, name: str = "*") -> str:
    """``rtc/{loop}/stream/{name}``: a republished stream."""
    return f"{ROOT}/{check_chunk('loop', loop)}/stream/{check_chunk('stream', name, wildcard=True)}"


def view_key(loop: str, name: str = "*") -> str:
    """``rtc/{loop}/view/{name}``: a get answers the latest frame of a loop stream."""
    return f"{ROOT}/{check_chunk('loop', loop)}/view/{check_chunk('view', name, wildcard=True)}"


def split_param_key(key: str, kind: str = "param") -> tuple[str, str, str]:
    """Split ``rtc/{loop}/{proc}/{kind}/{name}`` (kind ``param`` or ``set``) into (loop, proc, name).

    Chunks may be wildcards.

    Raises
    ------
    GatewayError
        If `key` is not a key of that kind.
    """
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[3] == kind:
        return parts[1], parts[2], parts[4]
    what = {"param": "parameter", "set": "set"}.get(kind, kind)
    raise GatewayError(f"{key!r} is not a {what} key; expected {ROOT}/LOOP/PROC/{kind}/NAME")


def split_proc_key(key: str) -> tuple[str, str]:
    """Split ``rtc/{loop}/{proc}`` or ``rtc/{loop}/{proc}/...`` into (loop, proc)."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise GatewayError(f"{key!r} is not a key of a loop process; expected {ROOT}/LOOP/PROC[/...]")
    return parts[1], parts[2]
