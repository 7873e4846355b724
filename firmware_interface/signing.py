"""MAVLink 2 message signing configuration (PROTOCOLS.md section 5, mavlink-devguide
`message_signing.md`).

A signed frame carries link_id (1 byte), a 48-bit timestamp in units of 10 us since
2015-01-01 00:00 UTC and the first 48 bits of SHA-256(key + header + payload + CRC + link_id +
timestamp). The receiver rejects a timestamp that does not increase per (link_id, sysid, compid)
and a new stream more than one minute behind its own clock.

Time: the signing timestamp is the only place in the project where the link layer reads the
real-time clock (`time.time_ns`), once per `SigningClock`, to place the initial timestamp on the
2015 epoch as the protocol requires. After that it advances with the monotonic clock (never
backwards, at least +1 per signed frame), so it keeps tracking real time the way PX4's and
ArduPilot's signing clocks do; a clock that only counted frames would fall more than a minute
behind a peer that starts later and every new stream would be rejected.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "DEFAULT_ACCEPT_UNSIGNED",
    "EPOCH_2015_UNIX_S",
    "KEY_LEN",
    "SigningClock",
    "SigningConfig",
    "SigningError",
    "load_key",
]

KEY_LEN = 32
"""Bytes in a MAVLink 2 signing key (SETUP_SIGNING.secret_key)."""

EPOCH_2015_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC as a Unix time: the origin of the signing timestamp."""

TIMESTAMP_UNIT_NS = 10_000
"""One signing-timestamp tick is 10 us."""

DEFAULT_ACCEPT_UNSIGNED: tuple[str, ...] = ("HEARTBEAT", "RADIO_STATUS")
"""Message types accepted without a valid signature (issue 4; PX4 also allows ADSB_VEHICLE
and COLLISION, ArduPilot only RADIO_STATUS)."""


class SigningError(ValueError):
    """A signing key or configuration is unusable (wrong length, bad file, bad link id)."""


def _parse_key(data: bytes, where: str) -> bytes:
    if len(data) == KEY_LEN:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise SigningError(f"{where}: 64 characters but not hexadecimal ({exc})") from exc
    raise SigningError(
        f"{where}: a signing key must be {KEY_LEN} raw bytes or {2 * KEY_LEN} hex characters, "
        f"got {len(data)} bytes"
    )


def load_key(path: str | Path) -> bytes:
    """Read a 32-byte signing key from `path`: 32 raw bytes, or 64 hex characters (surrounding
    whitespace and a trailing newline allowed)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningError(f"cannot read signing key file {p}: {exc}") from exc
    key = _parse_key(data, f"signing key file {p}")
    if key == bytes(KEY_LEN):
        # SETUP_SIGNING with an all-zero key means "disable signing" (PROTOCOLS.md section 5).
        raise SigningError(f"signing key file {p}: an all-zero key disables signing")
    return key


class SigningClock:
    """Signing timestamps in 10 us units since 2015-01-01, monotonic non-decreasing.

    `now()` never returns less than a previous value; the caller bumps it by one per signed
    frame (pymavlink's `sign_packet` does so)."""

    __slots__ = ("_base", "_mono0")

    def __init__(self) -> None:
        # The one real-time clock read of the link layer (see the module docstring).
        unix_ns = time.time_ns()
        self._base = (unix_ns - EPOCH_2015_UNIX_S * 1_000_000_000) // TIMESTAMP_UNIT_NS
        self._mono0 = time.monotonic_ns()

    def now(self) -> int:
        """Current timestamp in 10 us units since the 2015 epoch (tracks the monotonic clock)."""
        return self._base + (time.monotonic_ns() - self._mono0) // TIMESTAMP_UNIT_NS


@dataclass(frozen=True)
class SigningConfig:
    """How one link signs and checks MAVLink 2 frames.

    key: the 32-byte shared secret. link_id: this link's id in the signature block (0..255; one
    per physical link so replay protection is per channel). sign_outgoing: sign every frame sent.
    accept_unsigned: message type names accepted without a valid signature."""

    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    accept_unsigned: tuple[str, ...] = field(default=DEFAULT_ACCEPT_UNSIGNED)

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes | bytearray) or len(self.key) != KEY_LEN:
            raise SigningError(f"SigningConfig.key must be {KEY_LEN} bytes, got {self.key!r:.40}")
        if not 0 <= int(self.link_id) <= 255:
            raise SigningError(f"SigningConfig.link_id must be in 0..255, got {self.link_id}")
        object.__setattr__(self, "key", bytes(self.key))
        object.__setattr__(self, "accept_unsigned", tuple(self.accept_unsigned))

    @classmethod
    def from_file(cls, path: str | Path, link_id: int = 0, **kwargs: object) -> SigningConfig:
        """A config with the key read by `load_key(path)`."""
        return cls(load_key(path), link_id, **kwargs)  # type: ignore[arg-type]
