"""Errors of the zenoh gateway and its client."""

from rtc.errors import RTCError

__all__ = ["GatewayError", "UnreachableError", "RefusedError", "NoAnswerError"]


class GatewayError(RTCError):
    """Base of every error raised by rtc.gateway (the CLI prints its message as one line)."""


class UnreachableError(GatewayError):
    """No zenoh session could be opened to the given endpoints (gateway or router down)."""


class RefusedError(GatewayError):
    """The gateway answered with an error: unknown process or parameter, bad value, ..."""


class NoAnswerError(GatewayError):
    """The session is up but nothing answered the query before the timeout."""
