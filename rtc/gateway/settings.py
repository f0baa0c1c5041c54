"""What the gateway and the client take from a loop conf (the `loop` and `zenoh` sections)."""

from __future__ import annotations

import dataclasses
from typing import Any

from rtc.gateway.errors import GatewayError
from rtc.gateway.keys import check_chunk

__all__ = ["StreamSpec", "GatewaySettings", "client_endpoint"]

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
    conf : Section or None
        The loop conf the settings came from (the dashboard's views and actions need it); None
        for settings made by hand, which then serve no views and no actions.
    """

    loop: str
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    telemetry_hz: float = 10.0
    streams: tuple[StreamSpec, ...] = ()
    dm_index: int = 0
    conf: Any = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        check_chunk("loop", self.loop)
        if not 0.1 <= self.telemetry_hz <= 100.0:
            raise GatewayError(f"telemetry_hz = {self.telemetry_hz}; allowed 0.1..100 Hz")

    @classmethod
    def from_conf(cls, conf: Any) -> "GatewaySettings":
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
            conf=conf,
        )


def client_endpoint(listen: str) -> str:
    """The endpoint a local client connects to for a gateway listening on `listen`.

    A wildcard host (``0.0.0.0``, ``[::]``) is replaced by loopback.
    """
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in _ANY_HOST:
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"
