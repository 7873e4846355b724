"""One MAVLink 2 connection (`Link`), used by every program of the project (PROTOCOLS.md
sections 1, 2, 5).

A `Link` is chosen by a pymavlink-style URL (`url`), carried by a transport (`transports`, or
`memory` in process), and speaks MAVLink 2 with pymavlink's generated `common` dialect for the
message classes and the `xxx_encode` builders through the package's one codec (`codec`,
`messages`: frames byte-identical to pymavlink's packer, decoded messages instances of the
pymavlink classes; tests/unit/firmware_interface/mavlink/test_link_codec.py checks both for
every message of the dialect, signed and unsigned). Every dropped frame is counted
(`LinkCounters`), never raised. Signing (the codec's `Signing`) is wired into pymavlink's
`mav.signing`, so `mav.xxx_send()` and `Link.send()` share one sequence and one timestamp.

Wall clock: read only for socket timeouts and connect retries, never for anything that feeds
control or estimation (those run on the plant's sim time).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message as MAVLinkMessage

from firmware_interface.mavlink.codec import Parser, Signing, frame
from firmware_interface.mavlink.errors import LinkConfigError, LinkError
from firmware_interface.mavlink.messages import (
    PackError,
    decoder,
    pack_plan,
)
from firmware_interface.mavlink.transports import Serial, TcpClient, TcpServer, Udp
from firmware_interface.mavlink.url import parse_url
from firmware_interface.signing import SigningConfig, SigningError

__all__ = ["Link", "LinkCounters", "mavlink2", "wall_clock"]


def wall_clock() -> float:
    """Seconds on the monotonic wall clock, the one source of it outside the plant's pacing.

    For I/O only: connect retries, lockstep and rendezvous timeouts, keep-alives, cost figures.
    Sim time (the plant's microseconds) drives everything that estimates or controls."""
    return time.monotonic()


@dataclass(slots=True)
class LinkCounters:
    """Per-link frame counters, the codec parser's under the link's names. Every received frame
    lands in exactly one of received (the parser's frames), bad_crc, unknown_id (unknown_msgid),
    unsigned_rejected, bad_signature or malformed (garbage_runs + bad_payload: a stretch of junk
    or a truncated frame counts once); dropped counts sequence-number gaps (seq_gaps: frames the
    peer sent that never arrived)."""

    received: int = 0
    sent: int = 0
    bad_crc: int = 0
    unknown_id: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    malformed: int = 0
    dropped: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    send_failed: int = 0  # sends with nowhere to go (udpin / tcpin before a peer appeared)
    datagrams_dropped: int = 0  # UDP datagrams of which nothing was accepted

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# --------------------------------------------------------------------------------------------
# the link


class _MavWriter:
    """`mav.file` for pymavlink's own `xxx_send()` helpers: route their frames through the link."""

    def __init__(self, link: Link) -> None:
        self._link = link

    def write(self, data: bytes) -> None:
        self._link.counters.sent += 1
        self._link.send_bytes(bytes(data))


class Link:
    """One MAVLink 2 connection. See the module docstring and `parse_url` for URLs.

    `poll()` returns every complete, valid message that has arrived (waiting up to `timeout`
    seconds of wall clock for the first one) and counts everything it drops; it raises only
    `LinkLostError` when a TCP peer closed or a serial device vanished."""

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = 1,
        signing: SigningConfig | None = None,
        name: str = "",
        connect_timeout: float = 10.0,
        transport: Any = None,
    ) -> None:
        if not 0 <= source_system <= 255 or not 0 <= source_component <= 255:
            raise LinkConfigError(
                f"source_system / source_component must be 0..255, got "
                f"{source_system} / {source_component}"
            )
        self.url = parse_url(url)
        self.name = name or str(self.url)
        self.counters = LinkCounters()
        self.mav = mavlink2.MAVLink(
            _MavWriter(self), srcSystem=source_system, srcComponent=source_component
        )
        self.mav.robust_parsing = True  # if anyone feeds mav.parse_buffer directly
        self._signing: Signing | None = None
        self._key: bytes | None = None
        self.signing_config = signing
        if signing is not None:
            try:
                self._signing = Signing(signing, self.mav.signing)
            except SigningError as exc:
                raise LinkConfigError(str(exc)) from exc
            self._key = signing.key
        self._parser = Parser(decoder, self._signing)
        kind = self.url.kind
        if kind == "mem":
            if transport is None:
                raise LinkConfigError(f"{url!r}: an in-memory link needs its transport")
        elif kind in ("udpin", "udpout"):
            transport = Udp(self.url)
        elif kind == "tcp":
            transport = TcpClient(self.url, connect_timeout)
        elif kind == "tcpin":
            transport = TcpServer(self.url)
        else:
            transport = Serial(self.url)
        self._t = transport
        self._datagram = transport.datagram
        self._closed = False

    # -- signing --------------------------------------------------------------------------

    @property
    def _sign_clock(self) -> Any:
        """The signing clock (tests freeze it)."""
        return None if self._signing is None else self._signing.clock

    @_sign_clock.setter
    def _sign_clock(self, clock: Any) -> None:
        assert self._signing is not None
        self._signing.clock = clock

    def _signing_timestamp(self) -> int:
        """Our current signing timestamp: never behind the real-time clock, never decreasing."""
        assert self._signing is not None
        return self._signing.timestamp()

    # -- properties -----------------------------------------------------------------------

    @property
    def signing_key(self) -> bytes | None:
        return self._key

    def signing_timestamp(self) -> int:
        """This link's signing timestamp now (10 us units since 2015-01-01), for SETUP_SIGNING."""
        if self._key is None:
            raise LinkConfigError(f"{self.name}: not signed")
        return self._signing_timestamp()

    @property
    def signed(self) -> bool:
        """Signing is on: outgoing frames are signed, unsigned ones refused but for the few
        types the signing config accepts (HEARTBEAT, RADIO_STATUS by default)."""
        return self._key is not None

    @property
    def connected(self) -> bool:
        """tcp: connected; tcpin: a client was accepted; udpin: a valid message arrived;
        udpout: always (it has a destination)."""
        if isinstance(self._t, TcpServer) and self._t.sock is None:
            self._t.try_accept()
        return self._t.connected

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); with port 0 in the URL, the one the OS picked."""
        return self._t.local_address

    @property
    def peer_address(self) -> Any:
        """Where sends go (udp), or the accepted client (tcpin); None before there is one."""
        return getattr(self._t, "peer", None)

    def fileno(self) -> int:
        """The socket to select() on (for tcpin the listener until a client is accepted)."""
        return self._t.fileno()

    def wait_connected(self, timeout: float) -> bool:
        """tcpin: wait up to timeout s (wall clock) for the client; others return connected."""
        t = self._t
        if isinstance(t, TcpServer):
            deadline = time.monotonic() + timeout
            while not t.try_accept():
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not t.wait_readable(remaining):
                    return t.try_accept()
            return True
        return self.connected

    # -- sending --------------------------------------------------------------------------

    def frame_unsigned(self, msgid: int, crc_extra: bytes, payload: bytes) -> bytes:
        """The frame ``encode`` gives on an unsigned link for a message already packed into
        its payload (this link's next sequence number): for hot paths that pack their own
        payloads (the autopilot's streams, the companion's step) without a pymavlink object."""
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        return frame(msgid, crc_extra, payload, seq, mav.srcSystem, mav.srcComponent)

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """The MAVLink 2 frame for msg with this link's next sequence number (and signature).

        Byte-identical to pymavlink's `msg.pack(mav)`; uses a cached per-class field getter and
        struct packer instead of pymavlink's per-frame header objects."""
        plan = pack_plan(msg)
        try:
            payload = plan.payload(msg)
        except PackError as exc:
            raise LinkError(str(exc)) from exc
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        return frame(
            plan.msgid,
            plan.crc_extra,
            payload,
            seq,
            mav.srcSystem,
            mav.srcComponent,
            self._signing,
        )

    def send(self, msg: MAVLinkMessage) -> None:
        """Pack msg with this link's sequence / signing and write it (one datagram for UDP)."""
        frame = self.encode(msg)
        self.counters.sent += 1
        self.send_bytes(frame)

    def send_many(self, msgs: Iterable[MAVLinkMessage]) -> None:
        """Send several messages: one datagram each on UDP, one write on TCP / serial."""
        frames = [self.encode(m) for m in msgs]
        if not frames:
            return
        c = self.counters
        c.sent += len(frames)
        n_ok, n_bytes = self._t.write_many(frames)
        c.send_failed += len(frames) - n_ok
        c.bytes_out += n_bytes

    def send_bytes(self, data: bytes) -> None:
        """Write raw bytes (already framed, or deliberately broken ones in tests)."""
        if self._t.write(data):
            self.counters.bytes_out += len(data)
        else:
            self.counters.send_failed += 1

    # -- receiving ------------------------------------------------------------------------

    def poll(self, timeout: float | None = 0.0) -> list[Any]:
        """Every complete, valid message received so far (pymavlink message objects; typed
        Any because their fields are dynamic attributes).

        timeout: 0 returns at once; > 0 waits up to that many seconds (wall clock) until at
        least one valid message has arrived; None waits without limit. Invalid input is counted
        in `counters` and dropped, and does not end the wait."""
        t = self._t
        t.flush()
        chunks = t.recv()
        msgs = self._decode(chunks) if chunks else []
        if msgs or timeout == 0.0:
            return msgs
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if deadline is None:
                remaining = None
            else:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return msgs
            if not t.wait_readable(remaining):
                return msgs
            chunks = t.recv()
            if chunks:
                msgs = self._decode(chunks)
                if msgs:
                    return msgs

    def feed(self, data: bytes, datagram: bool = True) -> list[Any]:
        """Decode bytes as if they had arrived on this link (tests, replay, fuzzing)."""
        return self._decode([(data, None)], datagram)

    def _decode(self, chunks: list[tuple[bytes, Any]], datagram: bool | None = None) -> list[Any]:
        out: list[Any] = []
        c = self.counters
        feed = self._parser.feed
        if datagram is None:
            datagram = self._datagram
        if datagram:
            for data, addr in chunks:
                c.bytes_in += len(data)
                got = feed(data, True)
                if not got:
                    c.datagrams_dropped += 1
                    continue
                out += got
                # udpin replies follow the last sender of a valid message (junk cannot
                # redirect them); with signing only a verified signature moves them, so an
                # unsigned HEARTBEAT, accepted as such, cannot either.
                if addr is not None and (self._key is None or any(m._signed for m in got)):
                    self._t.accept_peer(addr)
        else:
            for data, _ in chunks:
                c.bytes_in += len(data)
                out += feed(data)
        # The codec's counters under the link's names (LinkCounters).
        p = self._parser
        c.received = p.frames
        c.bad_crc = p.bad_crc
        c.unknown_id = p.unknown_msgid
        c.unsigned_rejected = p.unsigned_rejected
        c.bad_signature = p.bad_signature
        c.malformed = p.garbage_runs + p.bad_payload
        c.dropped = p.seq_gaps
        return out

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._t.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Link({self.name!r}, local={self.local_address})"
