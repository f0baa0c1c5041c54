"""The zenoh gateway of a loop and its client (DESIGN.md, "Parameters, state and the zenoh gateway").

``processes.gateway`` runs a `Gateway`; the ``rtc`` CLI and experiments use a `Client`.
Key expressions are built by `rtc.gateway.keys`; payload layouts are in docs/telemetry.md.
"""

from rtc.gateway.client import Client
from rtc.gateway.errors import GatewayError, NoAnswerError, RefusedError, UnreachableError
from rtc.gateway.server import GATEWAY_PROC, Gateway
from rtc.gateway.settings import GatewaySettings, StreamSpec, client_endpoint

__all__ = [
    "Gateway",
    "GatewaySettings",
    "StreamSpec",
    "Client",
    "client_endpoint",
    "GATEWAY_PROC",
    "GatewayError",
    "UnreachableError",
    "RefusedError",
    "NoAnswerError",
]
