"""The errors of the rtc package, in one place, so callers catch what they can handle."""

__all__ = ["RTCError", "ConfigError", "CalibrationError", "short_repr"]


def short_repr(value: object, n: int = 40) -> str:
    """``repr(value)`` cut to about `n` characters, for error messages (a 400-digit integer helps nobody)."""
    text = repr(value)
    return text if len(text) <= n else f"{text[:n // 2]}...{text[-8:]} ({len(text)} characters)"


class RTCError(Exception):
    """Base of every error the rtc package raises on bad input or state."""


class ConfigError(RTCError, ValueError):
    """A conf file is unreadable or does not fit the schema (the message names file, line, key)."""


class CalibrationError(RTCError):
    """A calibration product does not fit the loop (shape, conf hash) or is unreadable."""
