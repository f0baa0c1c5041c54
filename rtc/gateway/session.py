"""Zenoh session configuration and lifecycle for the gateway (peer), a router and the clients.

The gateway runs a peer session with multicast scouting off, listening where the conf says
(loopback by default) and connecting to the conf's endpoints (a router, for remote clients).
A client opens a client-mode session that connects to the gateway or to a router and listens
nowhere, so any number of clients and tests can run at once.

Every session has zenoh's shared-memory transport off: with it on (zenoh's default since 1.x)
each session creates a ``/dev/shm/NNNNNNNNNN.zenoh`` segment that outlives a gateway stopped
by a signal (the leftover ``scripts/stop.sh`` used to leave), and the loop gains nothing from
it (its frames already travel in its own shared memory; zenoh carries telemetry and sets).

With access control on (`rtc.gateway.security.Security`), the gateway and a router hold the
users file and the ACL, and every session logs in with its `Credentials`.
zenoh-python hangs at interpreter exit if a session with callback subscribers is left open, so
every session here is used as a context manager that closes it explicitly.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence

import zenoh

from rtc.gateway.errors import UnreachableError
from rtc.gateway.security import Credentials, TlsFiles, access_control

__all__ = ["peer_config", "router_config", "client_config", "open_session", "zenoh_message", "ZENOH_SHM_OFF"]

ZENOH_SHM_OFF = ("transport/shared_memory/enabled", "false")  # no /dev/shm/*.zenoh segment (see above)


def _config(mode: str, listen: Sequence[str], connect: Sequence[str], *, login: Credentials | None = None,
            users_file: str = "", acl: dict | None = None, tls: TlsFiles | None = None, zid: str = "") -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5(*ZENOH_SHM_OFF)
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    usrpwd = {}
    if login is not None:
        usrpwd.update(user=login.user, password=login.password)
    if users_file:
        usrpwd["dictionary_file"] = users_file
    if usrpwd:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls.zenoh(listening=bool(listen))))
    if zid:
        conf.insert_json5("id", json.dumps(zid))
    return conf


def peer_config(listen: Sequence[str], connect: Sequence[str] = (), *, loop: str = "",
                security=None) -> zenoh.Config:
    """The gateway's zenoh config: peer mode, no multicast scouting, no shared-memory transport.

    Parameters
    ----------
    listen : sequence of str
        Endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]`` (conf.zenoh.listen).
    connect : sequence of str
        Endpoints to connect to, e.g. a router (conf.zenoh.connect).
    loop : str
        Loop name (the access-control rules are per loop).
    security : rtc.gateway.security.Security, optional
        With ``enabled``: the users file, the ACL of the loop's roles (the router of
        ``router_id`` trusted), and the gateway's own login for the router.
    """
    if security is None or not security.enabled:
        return _config("peer", listen, connect, tls=security.tls if security else None)
    trusted = (security.router_id,) if security.router_id else ()
    acl = access_control(loop, security.viewers, security.operators, trusted_zids=trusted)
    return _config("peer", listen, connect, login=security.own, users_file=security.users_file, acl=acl,
                   tls=security.tls)


def router_config(listen: Sequence[str], *, loop: str = "", security=None, gateway_user: str = "",
                  zid: str = "") -> zenoh.Config:
    """A zenoh router's config (the bridge to another machine; tests and docs).

    With `security` enabled, the router holds the same users file and applies the same roles
    to its clients, trusts `gateway_user` (the gateway logs in with it) and takes the id `zid`
    (the gateway's ``zenoh.access.router_id``).
    """
    if security is None or not security.enabled:
        return _config("router", listen, [], tls=security.tls if security else None, zid=zid)
    acl = access_control(loop, security.viewers, security.operators,
                         trusted_users=(gateway_user,) if gateway_user else ())
    return _config("router", listen, [], users_file=security.users_file, acl=acl, tls=security.tls, zid=zid)


def client_config(connect: Sequence[str], login: Credentials | None = None,
                  tls: TlsFiles | None = None) -> zenoh.Config:
    """A client's zenoh config: client mode, connects to `connect`, listens nowhere, logs in with `login`."""
    if not connect:
        raise UnreachableError("no zenoh endpoint to connect to (conf.zenoh.listen or --connect)")
    return _config("client", [], connect, login=login, tls=tls)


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
