"""The link layer's errors (`firmware_interface.mavlink.link`, its URLs and transports)."""

from __future__ import annotations

__all__ = ["LinkConfigError", "LinkError", "LinkLostError"]


class LinkError(Exception):
    """A link cannot be opened or used (bad URL, port in use, peer gone, send failure)."""


class LinkConfigError(LinkError, ValueError):
    """A connection string or link option is invalid."""


class LinkLostError(LinkError):
    """The peer closed the connection (TCP end of stream, serial device gone)."""
