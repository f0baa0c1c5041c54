"""What the gateway and the client take from a loop conf (the `loop` and `zenoh` sections)."""

from __future__ import annotations

import dataclasses
from typing import Any

from rtc.config import is_loopback, parse_endpoint
from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import check_chunk
from rtc.gateway.security import Security, SecurityError

__all__ = ["StreamSpec", "GatewaySettings", "client_endpoint", "check_exposure"]

_ANY_HOST = ("0.0.0.0", "[::]", "::")


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """One stream the gateway republishes on ``rtc/{loop}/stream/{name}``.

    Attributes
    ----------
    name : str
        Stream name without the loop prefix (``modeval`` is the shared-memory stream
        ``{loop}_modeval``; a name with no such stream, e.g. ``dm00disp``, is taken as is).
    mode : str
        ``"decimate"``: one frame every `size` frames, one message each;
        ``"batch"``: every frame, `size` frames a message.
    size : int
        Decimation factor or batch length, frames.
    """

    name: str
    mode: str
    size: int

    def __post_init__(self) -> None:
        check_chunk("stream", self.name)
        if self.mode not in ("decimate", "batch"):
            raise GatewayError(f"stream {self.name!r}: mode {self.mode!r}; choose decimate or batch")
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 1:
            raise GatewayError(f"stream {self.name!r}: size {self.size!r} must be an integer >= 1")


@dataclasses.dataclass(frozen=True)
class GatewaySettings:
    """The gateway's settings.

    Attributes
    ----------
    loop : str
        Loop name (conf.loop.name).
    listen : tuple of str
        Zenoh endpoints the gateway listens on (conf.zenoh.listen).
    connect : tuple of str
        Zenoh endpoints the gateway connects to, e.g. a router (conf.zenoh.connect).
    telemetry_hz : float
        Hz, telemetry publication and process-scan rate (conf.zenoh.telemetry_hz).
    streams : tuple of StreamSpec
        Streams to republish (conf.zenoh.streams).
    dm_index : int
        DM number NN of the ``dm{NN}disp`` stream, read for the end-to-end latency.
    security : Security
        Access control, TLS, the insecure switch (conf.zenoh.access, tls, insecure).
    source : str
        The conf file, for error messages.
    conf : Section or None
        The loop conf the settings came from (the dashboard's views and actions need it); None
        for settings made by hand, which then serve no views and no actions.

    Raises
    ------
    GatewayError
        A bad endpoint, or an endpoint off loopback that the security settings do not allow
        (`check_exposure`); SecurityError for a bad users or credentials file.
    """

    loop: str
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    telemetry_hz: float = 10.0
    streams: tuple[StreamSpec, ...] = ()
    dm_index: int = 0
    security: Security = Security()
    source: str = ""
    conf: Any = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        check_chunk("loop", self.loop)
        if not 0.1 <= self.telemetry_hz <= 100.0:
            raise GatewayError(f"telemetry_hz = {self.telemetry_hz}; allowed 0.1..100 Hz")
        check_exposure(self.listen, self.connect, self.security, self.source)
        self.security.check_users()
        if self.security.enabled and self.connect and not (self.security.own and self.security.router_id):
            raise SecurityError(
                f"{self.source or 'conf'}: zenoh.connect = {list(self.connect)} with access control on needs "
                "zenoh.access.gateway_credentials (the gateway's login to the router) and zenoh.access.router_id "
                "(the router's zenoh id, whose link the gateway trusts); docs/telemetry.md, \"Security\"")

    @classmethod
    def from_conf(cls, conf: Any) -> GatewaySettings:
        """Build the settings from a conf tree loaded by `rtc.config.load`."""
        z = conf.zenoh
        specs = []
        for s in z.streams:
            mode = s.mode
            specs.append(StreamSpec(s.name, mode, int(s.batch if mode == "batch" else s.every)))
        return cls(
            loop=conf.loop.name,
            listen=(z.listen,),
            connect=tuple(z.connect),
            telemetry_hz=float(z.telemetry_hz),
            streams=tuple(specs),
            dm_index=int(conf.loop.dm_index),
            security=Security.from_conf(conf),
            source=str(conf.path) if "path" in conf else "",
            conf=conf,
        )


def check_exposure(listen: tuple[str, ...], connect: tuple[str, ...], security: Security, source: str = "") -> None:
    """Refuse an endpoint off loopback unless access control is on and the link is TLS, or the conf says insecure.

    Off loopback, anyone who reaches the address could read and set the loop without access
    control, and without TLS the traffic (telemetry, sets) crosses the network in clear.

    Raises
    ------
    GatewayError
        Naming the conf key, the endpoint and what would allow it.
    """
    where = f"{source}: " if source else ""
    keyed = [("zenoh.listen", e) for e in listen] + [(f"zenoh.connect[{i}]", e) for i, e in enumerate(connect)]
    for key, endpoint in keyed:
        try:
            proto, host, _ = parse_endpoint(endpoint)
        except ValueError as exc:
            raise GatewayError(f"{where}{key} = {exc}") from None
        if is_loopback(host) or security.insecure:
            continue
        if not security.enabled:
            raise GatewayError(
                f"{where}{key} = {endpoint} is off loopback with access control off: anyone reaching {host} "
                "could read and set the loop. Turn on zenoh.access (users, roles) and use a tls/ endpoint "
                "(zenoh.tls), or set zenoh.insecure: true on a private bench network")
        if proto != "tls":
            raise GatewayError(
                f"{where}{key} = {endpoint} is off loopback over {proto}: telemetry and sets would cross the "
                f"network in clear. Use tls/{host}:... with zenoh.tls (docs/telemetry.md, \"Security\"), "
                "or set zenoh.insecure: true")
        if security.tls is None:
            raise GatewayError(f"{where}{key} = {endpoint} needs zenoh.tls.root_ca (and certificate, private_key)")


def client_endpoint(listen: str) -> str:
    """The endpoint a local client connects to for a gateway listening on `listen`.

    A wildcard host (``0.0.0.0``, ``[::]``) is replaced by loopback.
    """
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in _ANY_HOST:
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"
