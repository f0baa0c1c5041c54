"""Zenoh session configuration and lifecycle for the gateway (peer) and its clients.

The gateway runs a peer session with multicast scouting off, listening where the conf says
(loopback by default) and connecting to the conf's endpoints (a router, for remote clients).
A client opens a client-mode session that connects to the gateway or to a router and listens
nowhere, so any number of clients and tests can run at once.
zenoh-python hangs at interpreter exit if a session with callback subscribers is left open, so
every session here is used as a context manager that closes it explicitly.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence

import zenoh

from rtc.gateway.errors import UnreachableError

__all__ = ["peer_config", "router_config", "client_config", "open_session", "zenoh_message"]


def _config(mode: str, listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def peer_config(listen: Sequence[str], connect: Sequence[str] = ()) -> zenoh.Config:
    """The gateway's zenoh config: peer mode, no multicast scouting.

    Parameters
    ----------
    listen : sequence of str
        Endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]`` (conf.zenoh.listen).
    connect : sequence of str
        Endpoints to connect to, e.g. a router (conf.zenoh.connect).
    """
    return _config("peer", listen, connect)


def router_config(listen: Sequence[str]) -> zenoh.Config:
    """A zenoh router's config (tests and docs: the bridge to another machine)."""
    return _config("router", listen, [])


def client_config(connect: Sequence[str]) -> zenoh.Config:
    """A client's zenoh config: client mode, connects to `connect`, listens nowhere."""
    if not connect:
        raise UnreachableError("no zenoh endpoint to connect to (conf.zenoh.listen or --connect)")
    return _config("client", [], connect)


def zenoh_message(exc: BaseException) -> str:
    """The first sentence of a zenoh error, without its Rust source location."""
    text = str(exc).strip()
    cut = text.find(" at /")
    return (text[:cut] if cut > 0 else text).rstrip(". ")


@contextlib.contextmanager
def open_session(conf: zenoh.Config, what: str = "zenoh") -> Iterator[zenoh.Session]:
    """Open a zenoh session and close it on exit, whatever happens.

    Raises
    ------
    UnreachableError
        If zenoh cannot open the session (nothing listening at the connect endpoints, or a
        listen port already in use); the message names `what` and zenoh's reason.
    """
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise UnreachableError(f"cannot open the {what} session: {zenoh_message(exc)}") from None
    try:
        yield session
    finally:
        session.close()
