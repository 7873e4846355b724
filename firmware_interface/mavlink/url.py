"""Connection strings: pymavlink-style URLs (`udpin:`, `udpout:`, `tcp:`, `tcpin:`, `serial:`,
`mem:`) split into their parts."""

from __future__ import annotations

from dataclasses import dataclass

from firmware_interface.mavlink.errors import LinkConfigError

__all__ = ["ParsedUrl", "parse_url", "udp_peer"]


@dataclass(frozen=True, slots=True)
class ParsedUrl:
    """A connection string split into its parts. For serial, host is the device, port the baud."""

    kind: str  # "udpin" | "udpout" | "tcp" | "tcpin" | "serial"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


_KIND_ALIASES = {
    "udpin": "udpin",
    "udp": "udpin",  # pymavlink and MAVSDK: plain udp listens
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpout": "tcp",
    "tcpin": "tcpin",
    "serial": "serial",
    "mem": "mem",  # in-memory (firmware_interface.mavlink.memory), given to Link as its transport
}


def parse_url(url: str) -> ParsedUrl:
    """Split `kind:HOST:PORT` (or `serial:DEVICE:BAUD`); `kind://...` is accepted too.

    An empty host means 0.0.0.0 for listening kinds and 127.0.0.1 for connecting ones."""
    kind_raw, sep, rest = url.partition(":")
    kind = _KIND_ALIASES.get(kind_raw.lower())
    if not sep or kind is None:
        raise LinkConfigError(
            f"connection string {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
            "tcp:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD"
        )
    if rest.startswith("//"):
        rest = rest[2:]
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkConfigError(f"connection string {url!r}: missing ':PORT' (or ':BAUD')")
    try:
        port = int(port_s)
    except ValueError as exc:
        raise LinkConfigError(f"connection string {url!r}: {port_s!r} is not a number") from exc
    if kind == "mem":
        return ParsedUrl(kind, host, port)
    if kind == "serial":
        if not host:
            raise LinkConfigError(f"connection string {url!r}: missing serial device")
        if port <= 0:
            raise LinkConfigError(f"connection string {url!r}: baud rate must be positive")
        return ParsedUrl(kind, host, port)
    if not 0 <= port <= 65535:
        raise LinkConfigError(f"connection string {url!r}: port {port} out of 0..65535")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not host:
        host = "0.0.0.0" if kind in ("udpin", "tcpin") else "127.0.0.1"
    if kind in ("udpout", "tcp") and port == 0:
        raise LinkConfigError(f"connection string {url!r}: cannot send to port 0")
    return ParsedUrl(kind, host, port)


def udp_peer(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of a UDP peer to send to (``parse_url`` of ``udpout:HOST:PORT``)."""
    u = parse_url(f"udpout:{text}")
    return u.host, u.port
