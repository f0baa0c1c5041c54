"""The exceptions of the streams package: one base class, one subclass per thing a caller can handle."""

__all__ = [
    "StreamError",
    "StreamNotFoundError",
    "StreamExistsError",
    "StreamMismatchError",
    "StreamFormatError",
    "StreamClosedError",
    "StreamWriterError",
]


class StreamError(Exception):
    """Base class of every error raised by the streams package."""


class StreamNotFoundError(StreamError, FileNotFoundError):
    """The named stream has no segment in /dev/shm."""


class StreamExistsError(StreamError, FileExistsError):
    """create(..., replace=False) found a stream of that name already."""


class StreamMismatchError(StreamError, ValueError):
    """The stream's shape or dtype differs from what the caller expects."""


class StreamFormatError(StreamError):
    """The segment is not a stream, or has a format version this code does not read."""


class StreamClosedError(StreamError):
    """The handle was closed and can no longer be used."""


class StreamWriterError(StreamError):
    """Another live process holds the stream's writer claim (one writer at a time)."""
