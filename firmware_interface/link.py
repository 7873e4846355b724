"""MAVLink 2 link layer used by every program of the project (PROTOCOLS.md sections 1, 2, 5;
issue 4 "Link layer").

One `Link` per connection, chosen by a pymavlink-style URL (`udpin:`, `udpout:`, `tcp:`,
`tcpin:`, `serial:`), speaking MAVLink 2 with pymavlink's generated `common` dialect for the
message classes and the `xxx_encode` builders, plus:

* the project's one MAVLink codec (`firmware_interface.mavlink`): frames byte-identical to
  pymavlink's packer, its parser with the one resync rule for streams and datagrams (a
  datagram is a stream that ends after it; see `firmware_interface.mavlink.codec`), and
  decoded messages that are instances of the pymavlink classes (`mavlink.messages`), as with
  pymavlink's robust parser (tests/unit/firmware_interface/test_link_codec.py checks both for
  every message of the dialect, signed and unsigned);
* counters per link (`LinkCounters`) for every frame that was dropped and why, so bad input is
  counted, never raised;
* MAVLink 2 signing (the codec's `Signing` with `firmware_interface.signing`), wired into
  pymavlink's `mav.signing` so that `mav.xxx_send()` and `Link.send()` share one sequence
  number and one signing timestamp;
* `Dispatcher`: one handler per message type (PX4 SimulatorMavlink style); there is no
  `recv_match` anywhere, because it silently drops messages of other types;
* `HeartbeatMonitor`: link-loss detection on sim time (integer microseconds).

Wall clock: this module reads the monotonic clock only for socket timeouts and connect retries,
never for anything that feeds control or estimation (those run on the plant's sim time).
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message as MAVLinkMessage

from firmware_interface.mavlink.codec import HDR_V2, MESSAGES, Parser, Signing, frame
from firmware_interface.mavlink.messages import (
    CLASS_LEVEL,
    DecodePlan,
    PackError,
    WireHeader,
    decode_plan,
    decoder,
    pack_plan,
)
from firmware_interface.signing import SigningConfig, SigningError

__all__ = [
    "Dispatcher",
    "HeartbeatMonitor",
    "Link",
    "LinkConfigError",
    "LinkCounters",
    "LinkError",
    "LinkLostError",
    "ParsedUrl",
    "mavlink2",
    "parse_url",
    "wall_clock",
]


# The MAVLink 2 header as the codec unpacks it (tests build builder arguments with it).
_HDR_V2 = HDR_V2
_MAVLINK_MAP = MESSAGES
# Names of the codec's message plans as tests and tools know them from this module.
_DecodePlan = DecodePlan
_WireHeader = WireHeader
_CLASS_LEVEL = CLASS_LEVEL
_decode_plan = decode_plan

_UDP_RCVBUF = 4 * 1024 * 1024  # large enough for a burst of several thousand datagrams
_MAX_DATAGRAM = 65535
_MAX_DATAGRAMS_PER_POLL = 4096  # bound one poll() under a flood; the rest waits in the socket
_MAX_TCP_OUTBUF = 4 * 1024 * 1024  # a peer this far behind is not reading: fail loudly


def wall_clock() -> float:
    """Seconds on the monotonic wall clock, the one source of it outside the plant's pacing.

    For I/O only: connect retries, lockstep and rendezvous timeouts, keep-alives, cost figures.
    Sim time (the plant's microseconds) drives everything that estimates or controls."""
    return time.monotonic()


class LinkError(Exception):
    """A link cannot be opened or used (bad URL, port in use, peer gone, send failure)."""


class LinkConfigError(LinkError, ValueError):
    """A connection string or link option is invalid."""


class LinkLostError(LinkError):
    """The peer closed the connection (TCP end of stream, serial device gone)."""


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
# connection strings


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
    "mem": "mem",  # in-memory (firmware_interface.memory), given to Link as its transport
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


# --------------------------------------------------------------------------------------------
# transports: one class per medium behind a small interface (crazyflie-lib-python style)


class _Transport:
    """recv() -> list of (chunk, source address or None), non-blocking; write()/write_many()."""

    datagram = False
    name = ""

    def fileno(self) -> int:
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        return True

    @property
    def local_address(self) -> tuple[str, int]:
        return ("", 0)

    def recv(self) -> list[tuple[bytes, Any]]:
        raise NotImplementedError

    def write(self, data: bytes) -> bool:
        raise NotImplementedError

    def write_many(self, frames: Sequence[bytes]) -> tuple[int, int]:
        """Write each frame; return (frames written, bytes written)."""
        n_ok = n_bytes = 0
        for f in frames:
            if self.write(f):
                n_ok += 1
                n_bytes += len(f)
        return n_ok, n_bytes

    def wait_readable(self, timeout: float | None) -> bool:
        r, _, _ = select.select([self.fileno()], [], [], timeout)
        return bool(r)

    def flush(self) -> None:
        """Push queued output (stream transports only)."""

    def accept_peer(self, addr: Any) -> None:
        """A datagram from addr held at least one valid message (udpin replies go there)."""

    def close(self) -> None:
        raise NotImplementedError


def _make_ready(fd: int) -> Callable[[float | None], list[Any]]:
    """A readability check for fd: `ready(0)` is truthy if a read would not block; `ready(ms)`
    waits up to ms milliseconds (None: without limit), as select.poll's poll() does.

    select.poll (registered once) is cheaper than a recv that raises BlockingIOError on an
    empty socket, and poll() is called every 4 ms tick by three programs."""
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        return poller.poll
    return lambda ms: select.select(  # pragma: no cover - Windows
        [fd], [], [], None if ms is None else ms / 1000.0
    )[0]


def _udp_socket(family: int) -> socket.socket:
    sock = socket.socket(family, socket.SOCK_DGRAM)
    # The kernel caps the size at net.core.rmem_max; a refusal is harmless.
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF)
    sock.setblocking(False)
    return sock


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


class _Udp(_Transport):
    datagram = True

    def __init__(self, url: ParsedUrl) -> None:
        self.name = str(url)
        self.sock = _udp_socket(_family(url.host))
        self.peer: Any = None
        self._listen = url.kind == "udpin"
        try:
            if self._listen:
                self.sock.bind((url.host, url.port))
            else:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                # Bind first so local_address is known before anything is sent.
                self.sock.bind(("::" if self.sock.family == socket.AF_INET6 else "0.0.0.0", 0))
                self.peer = socket.getaddrinfo(url.host, url.port, self.sock.family)[0][4]
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"{self.name}: cannot open UDP socket: {exc}") from exc
        self._fd = self.sock.fileno()
        self._ready = _make_ready(self._fd)

    def fileno(self) -> int:
        return self._fd

    @property
    def connected(self) -> bool:
        return self.peer is not None

    @property
    def local_address(self) -> tuple[str, int]:
        addr = self.sock.getsockname()
        return (str(addr[0]), int(addr[1]))

    def wait_readable(self, timeout: float | None) -> bool:
        # The poller registered once (no select() lists per wait); poll() takes milliseconds
        # and blocks without limit for a negative value, so clamp at 0.
        return bool(self._ready(None if timeout is None else max(0.0, timeout) * 1000.0))

    def recv(self) -> list[tuple[bytes, Any]]:
        ready = self._ready
        if not ready(0):
            return []
        out: list[tuple[bytes, Any]] = []
        recvfrom = self.sock.recvfrom
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            try:
                out.append(recvfrom(_MAX_DATAGRAM))
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                # Linux reports an ICMP port-unreachable from an earlier sendto here: the
                # peer is not listening (yet). Not an input error; keep reading.
                pass
            except OSError as exc:
                raise LinkError(f"{self.name}: receive failed: {exc}") from exc
            if not ready(0):
                break
        return out

    def accept_peer(self, addr: Any) -> None:
        if self._listen:
            self.peer = addr

    def write(self, data: bytes) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(data, self.peer)
        except (BlockingIOError, InterruptedError):
            return False  # socket buffer full: a lost datagram, as the network would lose it
        except ConnectionRefusedError:
            return False  # ICMP unreachable from an earlier datagram: peer not listening
        except OSError as exc:
            raise LinkError(f"{self.name}: send to {self.peer} failed: {exc}") from exc
        return True

    def close(self) -> None:
        self.sock.close()


class _TcpStream(_Transport):
    """Connected TCP socket with an output queue so a full send buffer never blocks the loop."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.sock: socket.socket | None = None
        self._fd = -1
        self._out = bytearray()
        self._eof = False
        self._ready: Callable[[float | None], list[Any]] = lambda _timeout: []

    def _attach(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self._fd = sock.fileno()
        self._ready = _make_ready(self._fd)

    def fileno(self) -> int:
        return self._fd

    @property
    def connected(self) -> bool:
        return self.sock is not None and not self._eof

    @property
    def local_address(self) -> tuple[str, int]:
        if self.sock is None:
            return ("", 0)
        addr = self.sock.getsockname()
        return (str(addr[0]), int(addr[1]))

    def recv(self) -> list[tuple[bytes, Any]]:
        sock = self.sock
        if sock is None:
            return []
        if self._eof:
            raise LinkLostError(f"{self.name}: peer closed the connection")
        if not self._ready(0):
            return []
        chunks: list[bytes] = []
        while True:
            try:
                data = sock.recv(262144)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._eof = True
                if chunks:
                    break
                raise LinkLostError(f"{self.name}: connection failed: {exc}") from exc
            if not data:
                self._eof = True
                if chunks:  # deliver what arrived before the close; raise on the next call
                    break
                raise LinkLostError(f"{self.name}: peer closed the connection")
            chunks.append(data)
            if len(data) < 262144:
                break
        if not chunks:
            return []
        return [(chunks[0] if len(chunks) == 1 else b"".join(chunks), None)]

    def write(self, data: bytes) -> bool:
        if self.sock is None or self._eof:
            return False
        if self._out:
            self._out += data
            self.flush()
            return True
        try:
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._eof = True
            raise LinkLostError(f"{self.name}: send failed: {exc}") from exc
        if n < len(data):
            self._out += data[n:]
        return True

    def write_many(self, frames: Sequence[bytes]) -> tuple[int, int]:
        data = b"".join(frames)
        if self.write(data):
            return len(frames), len(data)
        return 0, 0

    def flush(self) -> None:
        if not self._out or self.sock is None:
            return
        try:
            n = self.sock.send(self._out)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._eof = True
            raise LinkLostError(f"{self.name}: send failed: {exc}") from exc
        del self._out[:n]
        if len(self._out) > _MAX_TCP_OUTBUF:
            raise LinkError(f"{self.name}: {len(self._out)} bytes queued, the peer is not reading")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class _TcpClient(_TcpStream):
    def __init__(self, url: ParsedUrl, connect_timeout: float) -> None:
        super().__init__(str(url))
        deadline = time.monotonic() + connect_timeout
        last: OSError | None = None
        while True:
            remaining = deadline - time.monotonic()
            try:
                sock = socket.create_connection((url.host, url.port), timeout=max(remaining, 0.05))
                break
            except OSError as exc:
                last = exc
            if time.monotonic() >= deadline:
                raise LinkError(
                    f"{self.name}: could not connect within {connect_timeout:g} s: {last}"
                )
            # PX4 retries its simulator connection in a tight loop; 20 ms is quick enough for a
            # peer that is still starting and light on a 2-core machine.
            time.sleep(0.02)
        self._attach(sock)


class _TcpServer(_TcpStream):
    """Listens and accepts one client; until then fileno() is the listening socket."""

    def __init__(self, url: ParsedUrl) -> None:
        super().__init__(str(url))
        lsock = socket.socket(_family(url.host), socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lsock.bind((url.host, url.port))
            lsock.listen(1)
        except OSError as exc:
            lsock.close()
            raise LinkError(f"{self.name}: cannot listen: {exc}") from exc
        lsock.setblocking(False)
        self.listener: socket.socket | None = lsock
        addr = lsock.getsockname()
        self._local = (str(addr[0]), int(addr[1]))
        self._fd = lsock.fileno()
        self.peer: Any = None

    @property
    def local_address(self) -> tuple[str, int]:
        return self._local

    def try_accept(self) -> bool:
        if self.sock is not None:
            return True
        if self.listener is None:
            return False
        try:
            sock, self.peer = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return False
        self._attach(sock)
        # One client per link (the PX4 simulator protocol has exactly one autopilot).
        self.listener.close()
        self.listener = None
        return True

    def recv(self) -> list[tuple[bytes, Any]]:
        if self.sock is None and not self.try_accept():
            return []
        return super().recv()

    def write(self, data: bytes) -> bool:
        if self.sock is None:
            self.try_accept()
        return super().write(data)

    def close(self) -> None:
        if self.listener is not None:
            self.listener.close()
            self.listener = None
        super().close()


class _Serial(_Transport):
    def __init__(self, url: ParsedUrl) -> None:
        self.name = str(url)
        try:
            import serial  # pyserial, optional
        except ImportError as exc:
            raise LinkError(
                f"{self.name}: serial links need pyserial (pip install pyserial)"
            ) from exc
        try:
            self.port = serial.Serial(url.host, url.port, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: cannot open serial device: {exc}") from exc
        self._fd = int(self.port.fileno())

    def fileno(self) -> int:
        return self._fd

    def recv(self) -> list[tuple[bytes, Any]]:
        try:
            n = self.port.in_waiting
            data = self.port.read(n if n > 0 else 1)
        except OSError as exc:
            raise LinkLostError(f"{self.name}: serial read failed: {exc}") from exc
        except Exception as exc:  # pyserial raises SerialException (an OSError subclass, mostly)
            raise LinkLostError(f"{self.name}: serial read failed: {exc}") from exc
        return [(bytes(data), None)] if data else []

    def write(self, data: bytes) -> bool:
        try:
            self.port.write(data)
        except Exception as exc:
            raise LinkLostError(f"{self.name}: serial write failed: {exc}") from exc
        return True

    def write_many(self, frames: Sequence[bytes]) -> tuple[int, int]:
        data = b"".join(frames)
        self.write(data)
        return len(frames), len(data)

    def close(self) -> None:
        self.port.close()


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
            transport = _Udp(self.url)
        elif kind == "tcp":
            transport = _TcpClient(self.url, connect_timeout)
        elif kind == "tcpin":
            transport = _TcpServer(self.url)
        else:
            transport = _Serial(self.url)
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
        if isinstance(self._t, _TcpServer) and self._t.sock is None:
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
        if isinstance(t, _TcpServer):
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


# --------------------------------------------------------------------------------------------
# dispatch and link loss


Handler = Callable[[Any], object]


class Dispatcher:
    """One handler per message type, PX4 SimulatorMavlink style: every message goes to its
    handler; messages without one are counted per type in `unhandled`."""

    def __init__(self) -> None:
        self._handlers: dict[str, Handler] = {}
        self.unhandled: dict[str, int] = {}
        self.handled = 0

    def on(self, msg_type: str, handler: Handler, *, replace: bool = False) -> None:
        """Register handler(msg) for msg_type (e.g. "HEARTBEAT")."""
        name = msg_type.upper()
        if name not in _MSG_NAMES:
            raise LinkConfigError(f"Dispatcher.on: {msg_type!r} is not a MAVLink common message")
        if name in self._handlers and not replace:
            raise LinkConfigError(f"Dispatcher.on: {name} already has a handler")
        self._handlers[name] = handler

    def handler(self, msg_type: str) -> Handler | None:
        return self._handlers.get(msg_type.upper())

    @property
    def types(self) -> list[str]:
        """The message types with a handler, sorted."""
        return sorted(self._handlers)

    def dispatch(self, msgs: Iterable[Any]) -> None:
        handlers = self._handlers
        n = 0  # handled, added once (also when a handler raises: it counted before its call)
        try:
            for m in msgs:
                h = handlers.get(m._type)
                if h is None:
                    t = m._type
                    self.unhandled[t] = self.unhandled.get(t, 0) + 1
                else:
                    n += 1
                    h(m)
        finally:
            self.handled += n


_MSG_NAMES = frozenset(cls.msgname for cls in _MAVLINK_MAP.values())


class HeartbeatMonitor:
    """Link-loss detection on sim time (integer microseconds), never on the wall clock.

    `lost(t_us)` is True once a heartbeat has been seen and none arrived for more than
    timeout_us; before the first heartbeat the link is "not yet up", not "lost" (see `seen`)."""

    __slots__ = ("last_us", "timeout_us")

    def __init__(self, timeout_us: int) -> None:
        if timeout_us <= 0:
            raise LinkConfigError(f"HeartbeatMonitor timeout_us must be > 0, got {timeout_us}")
        self.timeout_us = int(timeout_us)
        self.last_us: int | None = None

    @property
    def seen(self) -> bool:
        return self.last_us is not None

    def feed(self, t_us: int) -> None:
        """A heartbeat arrived at sim time t_us."""
        if self.last_us is None or t_us > self.last_us:
            self.last_us = t_us

    def lost(self, t_us: int) -> bool:
        return self.last_us is not None and t_us - self.last_us > self.timeout_us

    def alive(self, t_us: int) -> bool:
        return self.last_us is not None and t_us - self.last_us <= self.timeout_us
