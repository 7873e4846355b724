"""MAVLink 2 link layer used by every program of the project (PROTOCOLS.md sections 1, 2, 5;
issue 4 "Link layer").

One `Link` per connection, chosen by a pymavlink-style URL (`udpin:`, `udpout:`, `tcp:`,
`tcpin:`, `serial:`), speaking MAVLink 2 with pymavlink's generated `common` dialect for the
message classes and the `xxx_encode` builders, plus:

* a frame codec of its own on the hot path. pymavlink's `parse_buffer` walks the buffer through
  `parse_char` once per message and its `_pack` rebuilds header objects and CRC accumulators per
  frame; the plant / autopilot / companion lockstep calls `send()` and `poll()` every 4 ms tick,
  so this module splits frames, checks CRC (fastcrc when installed) and signatures itself and
  only uses pymavlink's per-class `struct.Struct` unpackers. Decoded messages are instances of
  the pymavlink classes (a subclass per class that builds `_header` on first read and keeps
  the class-wide constructor attributes on the class), filled by a generated builder in one
  dict display instead of pymavlink's constructor chain. The output is byte-identical to
  pymavlink's packer and every valid frame decodes to the same message as with pymavlink's
  robust parser (tests/unit/test_link_codec.py checks both for every message of the dialect,
  signed and unsigned, and the builder against the constructor). Differences on bad input, both deliberate: after a bad
  frame the scan resumes one byte after its marker (a garbled length cannot swallow the frames
  behind it), and a signed stream's timestamp only advances on a verified signature;
* counters per link (`LinkCounters`) for every frame that was dropped and why, so bad input is
  counted, never raised;
* MAVLink 2 signing (`firmware_interface.signing`), wired into pymavlink's `mav.signing` so that
  `mav.xxx_send()` and `Link.send()` share one sequence number and one signing timestamp;
* `Dispatcher`: one handler per message type (PX4 SimulatorMavlink style); there is no
  `recv_match` anywhere, because it silently drops messages of other types;
* `HeartbeatMonitor`: link-loss detection on sim time (integer microseconds).

Wall clock: this module reads the monotonic clock only for socket timeouts and connect retries,
never for anything that feeds control or estimation (those run on the plant's sim time).
"""

from __future__ import annotations

import contextlib
import hashlib
import select
import socket
import struct
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.dialects.v20.common import MAVLink_message as MAVLinkMessage

from firmware_interface.signing import SigningClock, SigningConfig

# MAVLink 2 always: HIL_SENSOR.id and other extension fields only exist in v2 frames
# (PROTOCOLS.md section 1). The v20 dialect packs v2; this module's encoder writes v2 only.
assert mavlink2.WIRE_PROTOCOL_VERSION == "2.0"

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


def _mcrf4xx_py(data: bytes, crc: int | None = 0xFFFF) -> int:
    acc = mavlink2.x25crc()
    acc.crc = 0xFFFF if crc is None else crc
    acc.accumulate(data)
    return int(acc.crc)


try:  # fastcrc is what pymavlink itself uses when available (a C implementation of X.25 CRC)
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - exercised only without fastcrc
    _mcrf4xx = _mcrf4xx_py  # type: ignore[assignment]


# MAVLink 2 wire constants (mavlink-devguide serialization.md).
_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_SIG_LEN = 13
_IFLAG_SIGNED = 0x01
# A new signed stream may be at most one minute behind our own timestamp (10 us units).
_NEW_STREAM_WINDOW = 60 * 100_000

_HDR_V2 = struct.Struct("<BBBBBBBHB")  # stx, len, incompat, compat, seq, sys, comp, id lo/hi
_HDR9 = struct.Struct("<BBBBBBHB")  # header after STX: len, incompat, compat, seq, sys, comp, id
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
    """Per-link frame counters. Every received frame lands in exactly one of received,
    bad_crc, unknown_id, unsigned_rejected, bad_signature or malformed (junk bytes count once per
    run); dropped counts sequence-number gaps (frames the peer sent that never arrived)."""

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
# codec plans: per message class, computed once on first use


_MAVLINK_MAP: dict[int, type[MAVLinkMessage]] = mavlink2.mavlink_map
# build(t, hd, crc, msgbuf, signed, link_id) -> message, with t the unpacked payload and hd
# the MAVLink 2 header as _HDR_V2 unpacks it (stx, len, incompat, compat, seq, sys, comp, id).
_Builder = Callable[[tuple[Any, ...], tuple[int, ...], int, bytes, bool, Any], MAVLinkMessage]


class _WireHeader:
    """`_header` of a decoded message, built on first access from the raw header tuple.

    A non-data descriptor: the first access stores the MAVLink_header in the instance dict,
    which then shadows the descriptor (later reads are plain attribute reads, assignments work
    as on any pymavlink message). Most received messages never have their header read (the
    handlers read payload fields), so the header object is not built for them at all."""

    __slots__ = ("msgid",)

    def __init__(self, msgid: int) -> None:
        self.msgid = msgid

    def __get__(self, m: Any, owner: type | None = None) -> Any:
        if m is None:
            return self
        d = m.__dict__
        hd = d.pop("_wire")
        # compat_flags stays 0 and the id comes from the class, as pymavlink's own decode does.
        h = d["_header"] = mavlink2.MAVLink_header(self.msgid, hd[2], 0, hd[1], hd[4], hd[5], hd[6])
        return h


def _received_class(cls: type[MAVLinkMessage]) -> type[MAVLinkMessage]:
    """A subclass of cls for decoded messages: isinstance, methods, equality and every
    attribute value are pymavlink's. Two differences in where the attributes live, both to
    build each message with fewer dictionary entries: `_header` is built on first access
    (_WireHeader), and the attributes pymavlink's constructor sets to the same value for every
    message of the class (the unsigned defaults included) are class attributes here, so they
    read the same and an assignment still lands in the instance."""
    ns: dict[str, Any] = {
        "__reduce_ex__": _reduce_received,
        "_header": _WireHeader(int(cls.id)),
        "_payload": None,
        "_fieldnames": cls.fieldnames,
        "_type": cls.msgname,
        "_signed": False,
        "_link_id": None,
        "_instances": None,
        "_instance_field": cls.instance_field,
        "_instance_offset": cls.instance_offset,
    }
    sub = type(cls.__name__, (cls,), ns)
    sub.__module__ = cls.__module__
    sub.__qualname__ = cls.__qualname__
    return sub


def _reduce_received(m: Any, _protocol: object) -> tuple[Any, ...]:
    """Pickle / copy a decoded message as an instance of the pymavlink class itself, with every
    attribute in its dict (the subclass is made at run time, so pickle could not find it)."""
    m._header  # noqa: B018 - builds the header if it was not read yet
    state = {k: getattr(m, k) for k in _CLASS_LEVEL}
    state.update(vars(m))
    return (_rebuild_message, (type(m).__base__, state))


def _rebuild_message(cls: type[MAVLinkMessage], state: dict[str, Any]) -> MAVLinkMessage:
    """The unpickling side of _reduce_received: a pymavlink message with exactly state."""
    m = object.__new__(cls)
    m.__dict__.update(state)
    return m


#: Attributes of a decoded message that live on its class (see _received_class).
_CLASS_LEVEL = (
    "_payload",
    "_fieldnames",
    "_type",
    "_signed",
    "_link_id",
    "_instances",
    "_instance_field",
    "_instance_offset",
)


class _DecodePlan:
    """How one message id is decoded: CRC extra, payload size, unpacker and a builder.

    `build(t, hd, crc, msgbuf, signed, link_id)` returns the message object for the unpacked
    payload tuple t, with the wire header hd. It is generated per class and fills the instance
    dictionary in one dict display instead of running pymavlink's constructor chain (message
    __init__, base __init__, header __init__, then the wire fields one by one): the companion
    decodes five telemetry messages per control step. The object is an instance of a subclass
    of the pymavlink class (`_received_class`) that builds `_header` on first access; after
    that its attributes are the constructor's, one for one. `_fast_builder` checks exactly that
    on probe payloads when the plan is made and falls back to the constructor for any class
    where it does not hold (tests/unit/test_link_codec.py checks every class of the dialect)."""

    __slots__ = (
        "build",
        "cls",
        "crc_extra",
        "fields",
        "simple",
        "size",
        "unpack",
        "unpack_from",
        "zeros",
    )

    def __init__(self, cls: type[MAVLinkMessage]) -> None:
        self.cls = cls
        self.crc_extra = bytes([cls.crc_extra])
        self.unpack = cls.unpacker.unpack
        self.unpack_from = cls.unpacker.unpack_from
        self.size = cls.unpacker.size
        self.zeros = bytes(self.size)
        lengths = list(cls.lengths)
        orders = list(cls.orders)
        char_fields = {
            name
            for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True)
            if ftype == "char"
        }
        # For constructor argument i (fieldnames order): its first index in the unpacked tuple,
        # its item count, and whether it is a string (pymavlink strips trailing NULs).
        spec: list[tuple[int, int, bool]] = []
        for i, order in enumerate(orders):
            tip = sum(lengths[:order])
            spec.append((tip, lengths[order], cls.fieldnames[i] in char_fields))
        self.fields = tuple(spec)
        self.simple = orders == list(range(len(orders))) and all(
            length == 1 and not is_str for _, length, is_str in spec
        )
        slow = self._ctor_builder()
        self.build = self._fast_builder(slow) or slow

    def _args(self) -> list[str]:
        """Constructor arguments (fieldnames order) as expressions of the unpacked tuple t."""
        args = []
        for tip, length, is_str in self.fields:
            if length == 1:
                args.append(f"t[{tip}].rstrip(b'\\x00')" if is_str else f"t[{tip}]")
            else:
                args.append(f"list(t[{tip}:{tip + length}])")
        return args

    def _ctor_builder(self) -> _Builder:
        """The always-correct builder: pymavlink's constructor, then the wire fields."""
        namespace: dict[str, Any] = {"cls": self.cls}
        # Source built only from integers and the fixed text here (no external input).
        exec(
            "def build(t, hd, crc, msgbuf, signed, link_id):\n"
            f"    m = cls({', '.join(self._args())})\n"
            "    h = m._header\n"
            "    h.incompat_flags = hd[2]\n"
            "    h.mlen = hd[1]\n"
            "    h.seq = hd[4]\n"
            "    h.srcSystem = hd[5]\n"
            "    h.srcComponent = hd[6]\n"
            "    m._crc = crc\n"
            "    if signed:\n"
            "        m._signed = True\n"
            "        m._link_id = link_id\n"
            "    m._msgbuf = msgbuf\n"
            "    return m\n",
            namespace,
        )
        build: _Builder = namespace["build"]
        return build

    def _fast_builder(self, slow: _Builder) -> _Builder | None:
        cls = self.cls
        # The constructor's per-message attributes (the rest are class attributes of
        # _received_class), then one per field; strings keep their raw bytes in _<name>_raw
        # and a NUL-cut ASCII str in <name>, as pymavlink's __init__ does.
        items = ["'_wire': hd", "'_msgbuf': msgbuf", "'_crc': crc"]
        for k, (name, arg, (_, length, is_str)) in enumerate(
            zip(cls.fieldnames, self._args(), self.fields, strict=True)
        ):
            if not name.isidentifier():  # pragma: no cover - generated names always are
                return None
            if is_str and length == 1:
                items.append(f"'_{name}_raw': (s{k} := {arg})")
                items.append(f"'{name}': s{k}.split(b'\\x00', 1)[0].decode('ascii', 'replace')")
            else:
                items.append(f"'{name}': {arg}")
        namespace: dict[str, Any] = {"new": object.__new__, "cls": _received_class(cls)}
        # Source built only from the generated class's field names (checked identifiers) and
        # integers: no external input.
        exec(
            "def build(t, hd, crc, msgbuf, signed, link_id):\n"
            "    m = new(cls)\n"
            f"    m.__dict__ = {{{', '.join(items)}}}\n"
            "    if signed:\n"
            "        m._signed = True\n"
            "        m._link_id = link_id\n"
            "    return m\n",
            namespace,
        )
        fast: _Builder = namespace["build"]
        # Probe payloads: all 0x41 ('A' strings, finite floats) and all zero (empty strings).
        for fill in (b"\x41", b"\x00"):
            t = self.unpack(fill * self.size)
            for signed, link_id in ((False, None), (True, 7)):
                hd = (_STX_V2, 20, int(signed), 0, 3, 1, 2, 0, 0)
                try:
                    a = fast(t, hd, 0x1234, b"probe", signed, link_id)
                    b = slow(t, hd, 0x1234, b"probe", signed, link_id)
                    if not _same_message(a, b):
                        return None
                except Exception:
                    return None
        return fast


def _same_message(a: MAVLinkMessage, b: MAVLinkMessage) -> bool:
    """a (fast builder) reads as b (constructor) attribute for attribute, header included."""
    if vars(a._header) != vars(b._header):
        return False
    va, vb = vars(a), vars(b)
    if not va.keys() <= vb.keys() or not vb.keys() <= va.keys() | set(_CLASS_LEVEL):
        return False
    return all(k == "_header" or getattr(a, k) == v for k, v in vb.items())


class _PackPlan:
    __slots__ = ("crc_extra", "id_hi", "id_lo", "msgid", "pack_fields", "size")

    def __init__(self, msg: MAVLinkMessage) -> None:
        cls = type(msg)
        self.msgid = int(cls.id)
        self.id_lo = self.msgid & 0xFFFF  # the header's id as _HDR9 packs it
        self.id_hi = self.msgid >> 16
        self.crc_extra = bytes([cls.crc_extra])
        self.size = cls.unpacker.size
        ftype = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        args: list[str] = []
        for name, alen in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
            if not name.isidentifier():  # pragma: no cover - generated names always are
                raise LinkError(f"{cls.msgname}: unexpected field name {name!r}")
            if ftype[name] == "char" and alen > 0 and hasattr(msg, f"_{name}_raw"):
                # pymavlink keeps the raw bytes of strings in _<name>_raw and packs those.
                args.append(f"m._{name}_raw")
            elif alen >= 16 and ftype[name] != "char":
                # The first alen elements, as pymavlink's pack takes them one by one (a short
                # array is an error: struct.error for the argument count, raised as LinkError).
                # One slice beats alen subscripts from about 16 elements (a star call costs).
                args.append(f"*m.{name}[:{alen}]")
            elif alen > 0 and ftype[name] != "char":
                # Element by element, as pymavlink's pack does (a short array is an error).
                args.extend(f"m.{name}[{k}]" for k in range(alen))
            else:
                args.append(f"m.{name}")
        namespace: dict[str, Any] = {"pack": cls.unpacker.pack}
        # Source built only from the generated class's field names (checked identifiers above):
        # the same argument list pymavlink's own pack() passes, without its per-frame objects.
        exec(f"def pack_fields(m):\n    return pack({', '.join(args)})\n", namespace)
        self.pack_fields: Callable[[MAVLinkMessage], bytes] = namespace["pack_fields"]

    def payload(self, msg: MAVLinkMessage) -> bytes:
        try:
            return self.pack_fields(msg)
        except (struct.error, IndexError, TypeError, AttributeError) as exc:
            raise LinkError(f"{msg.get_type()}: cannot pack field values: {exc}") from exc


_DECODE_PLANS: dict[int, _DecodePlan] = {}
_PACK_PLANS: dict[type, _PackPlan] = {}


def _decode_plan(msgid: int) -> _DecodePlan | None:
    plan = _DECODE_PLANS.get(msgid)
    if plan is None:
        cls = _MAVLINK_MAP.get(msgid)
        if cls is None:
            return None
        plan = _DECODE_PLANS[msgid] = _DecodePlan(cls)
    return plan


def _find_stx(buf: bytes, start: int) -> int:
    a = buf.find(b"\xfd", start)
    b = buf.find(b"\xfe", start)
    if a < 0:
        return b
    if b < 0:
        return a
    return a if a < b else b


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
        self._sign_clock: SigningClock | None = None
        self._allow_unsigned: Callable[[Any, int], bool] = lambda _mav, _msgid: True
        self._key: bytes | None = None
        self.signing_config = signing
        if signing is not None:
            self._setup_signing(signing)
        self._rx = b""  # stream leftovers (an incomplete frame) between polls
        self._last_seq: dict[int, int] = {}
        kind = self.url.kind
        transport: _Transport
        if kind in ("udpin", "udpout"):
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

    def _setup_signing(self, cfg: SigningConfig) -> None:
        sig = self.mav.signing
        sig.secret_key = cfg.key
        sig.link_id = cfg.link_id
        sig.sign_outgoing = cfg.sign_outgoing
        self._sign_clock = SigningClock()
        sig.timestamp = self._sign_clock.now()
        allowed = frozenset(
            cls.id for cls in _MAVLINK_MAP.values() if cls.msgname in cfg.accept_unsigned
        )
        unknown = set(cfg.accept_unsigned) - {c.msgname for c in _MAVLINK_MAP.values()}
        if unknown:
            raise LinkConfigError(f"accept_unsigned names unknown message types: {sorted(unknown)}")
        sig.allow_unsigned_callback = lambda _mav, msgid: msgid in allowed
        self._allow_unsigned = sig.allow_unsigned_callback
        self._key = cfg.key

    def _signing_timestamp(self) -> int:
        """Our current signing timestamp: never behind the real-time clock, never decreasing."""
        sig = self.mav.signing
        assert self._sign_clock is not None
        now = self._sign_clock.now()
        if now > sig.timestamp:
            sig.timestamp = now
        return int(sig.timestamp)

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
        # MAVLink 2 truncates trailing zero bytes of the payload (at least one byte stays).
        plen = len(payload.rstrip(b"\x00")) or 1
        if plen < len(payload):
            payload = payload[:plen]
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        body = (
            _HDR9.pack(
                plen, 0, 0, seq, mav.srcSystem, mav.srcComponent, msgid & 0xFFFF, msgid >> 16
            )
            + payload
        )
        # X.25 is a running CRC: over body + crc_extra in one call = body, then crc_extra
        return b"\xfd" + body + _mcrf4xx(body + crc_extra, 0xFFFF).to_bytes(2, "little")

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """The MAVLink 2 frame for msg with this link's next sequence number (and signature).

        Byte-identical to pymavlink's `msg.pack(mav)`; uses a cached per-class field getter and
        struct packer instead of pymavlink's per-frame header objects."""
        cls = type(msg)
        plan = _PACK_PLANS.get(cls)
        if plan is None:
            plan = _PACK_PLANS[cls] = _PackPlan(msg)
        payload = plan.payload(msg)
        if not payload[-1]:
            # MAVLink 2 truncates trailing zero bytes of the payload (at least one byte stays).
            payload = payload.rstrip(b"\x00") or b"\x00"
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        signed = mav.signing.sign_outgoing
        body = (
            _HDR9.pack(
                len(payload),
                _IFLAG_SIGNED if signed else 0,
                0,
                seq,
                mav.srcSystem,
                mav.srcComponent,
                plan.id_lo,
                plan.id_hi,
            )
            + payload
        )
        crc = _mcrf4xx(plan.crc_extra, _mcrf4xx(body, 0xFFFF))
        frame = b"\xfd" + body + crc.to_bytes(2, "little")
        if signed:
            ts = self._signing_timestamp()
            tail = bytes((mav.signing.link_id,)) + ts.to_bytes(6, "little")
            frame += tail
            frame += hashlib.sha256(mav.signing.secret_key + frame).digest()[:6]
            mav.signing.timestamp = ts + 1
        return frame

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
        if datagram is None:
            datagram = self._datagram
        if datagram:
            for data, addr in chunks:
                c.bytes_in += len(data)
                n_before = len(out)
                self._parse(data, out, True)
                if len(out) == n_before:
                    c.datagrams_dropped += 1
                # udpin replies follow the last sender of a valid message (junk cannot
                # redirect them); with signing only a verified signature moves them, so an
                # unsigned HEARTBEAT, accepted as such, cannot either.
                if (
                    addr is not None
                    and len(out) > n_before
                    and (self._key is None or any(m._signed for m in out[n_before:]))
                ):
                    self._t.accept_peer(addr)
        else:
            for data, _ in chunks:
                c.bytes_in += len(data)
                buf = self._rx + data if self._rx else data
                used = self._parse(buf, out, False)
                self._rx = buf[used:] if used < len(buf) else b""
        return out

    def _parse(self, buf: bytes, out: list[Any], final: bool) -> int:
        """Append every valid message in buf to out; return how many bytes were consumed.

        final: the buffer is a whole datagram, so an incomplete frame at its end is malformed
        (otherwise it is kept for the next chunk of the stream). After a failed frame the scan
        resumes one byte after its start marker, so a corrupted length byte cannot swallow the
        frames that follow; failures that start inside a failed frame are not counted again.

        Hot (the companion decodes five messages per control step, the autopilot every command):
        one header unpack, the payload unpacked in place when it is not truncated, and the
        message built by its plan's generated builder."""
        c = self.counters
        n = len(buf)
        i = 0
        quiet = -1  # failures starting before this index belong to an already counted one
        key = self._key
        last_seq = self._last_seq
        plans = _DECODE_PLANS
        unpack_v2 = _HDR_V2.unpack_from
        crc16 = _mcrf4xx
        n_ok = 0
        while i < n:
            b0 = buf[i]
            if b0 == _STX_V2 and n - i >= _HEADER_V2:
                # The common case first: one unpack_from for the whole MAVLink 2 header.
                hd = unpack_v2(buf, i)
                _, mlen, iflags, _, seq, sysid, compid, id_lo, id_hi = hd
                if iflags & ~_IFLAG_SIGNED:
                    if i >= quiet:
                        c.malformed += 1
                        quiet = i + 12 + mlen
                    i += 1
                    continue
                hlen = _HEADER_V2
                total = 12 + mlen + (_SIG_LEN if iflags else 0)
                msgid = id_lo | (id_hi << 16)
            elif b0 == _STX_V1 and n - i >= _HEADER_V1:
                mlen = buf[i + 1]
                seq = buf[i + 2]
                sysid = buf[i + 3]
                compid = buf[i + 4]
                msgid = buf[i + 5]
                iflags = 0
                hd = (_STX_V1, mlen, 0, 0, seq, sysid, compid, msgid, 0)
                hlen = _HEADER_V1
                total = 8 + mlen
            elif b0 != _STX_V2 and b0 != _STX_V1:
                j = _find_stx(buf, i)
                if i >= quiet:
                    c.malformed += 1
                if j < 0:
                    i = n
                    break
                i = j
                continue
            else:
                total = n + 1  # a marker with an incomplete header
            if n - i < total:
                if not final:
                    break  # the rest of the frame is still on its way
                # Truncated frame in a datagram: nothing can complete it. Resync after the
                # marker in case a whole frame follows inside the claimed length.
                if i >= quiet:
                    c.malformed += 1
                    quiet = n
                i += 1
                continue
            plan = plans.get(msgid) or _decode_plan(msgid)
            if plan is None:
                if i >= quiet:
                    c.unknown_id += 1
                    quiet = i + total
                i += 1
                continue
            crc_pos = i + hlen + mlen
            crc = crc16(plan.crc_extra, crc16(buf[i + 1 : crc_pos], 0xFFFF))
            if crc != buf[crc_pos] | (buf[crc_pos + 1] << 8):
                if i >= quiet:
                    c.bad_crc += 1
                    quiet = i + total
                i += 1
                continue
            # A frame with a valid CRC: from here on it is consumed whole.
            signed_ok = False
            link_id = None
            if key is not None:
                if iflags:
                    signed_ok = self._check_signature(buf, i, total, crc_pos, sysid, compid)
                    if signed_ok:
                        link_id = buf[crc_pos + 2]
                if not signed_ok and not self._allow_unsigned(self.mav, msgid):
                    if iflags:
                        c.bad_signature += 1
                    else:
                        c.unsigned_rejected += 1
                    i += total
                    quiet = i
                    continue
            try:
                if mlen < plan.size:  # MAVLink 2 trailing-zero truncation (v1: no extensions)
                    t = plan.unpack(buf[i + hlen : crc_pos].ljust(plan.size, b"\x00"))
                else:  # whole (or longer than this dialect knows): unpack in place, no copy
                    t = plan.unpack_from(buf, i + hlen)
                m = plan.build(
                    t, hd, crc, buf if total == n else buf[i : i + total], signed_ok, link_id
                )
            except Exception:  # a payload the generated class refuses: count, never raise
                c.malformed += 1
                i += total
                quiet = i
                continue
            out.append(m)
            n_ok += 1
            # Sequence gaps per sender = frames lost on the way (as mavutil counts mav_loss).
            src = (sysid << 8) | compid
            prev = last_seq.get(src)
            if prev is not None and seq != (prev + 1) & 0xFF:
                c.dropped += (seq - prev - 1) & 0xFF
            last_seq[src] = seq
            i += total
        c.received += n_ok
        return i

    def _check_signature(
        self, buf: bytes, i: int, total: int, crc_pos: int, sysid: int, compid: int
    ) -> bool:
        """Verify the signature block, then the timestamp (PROTOCOLS.md section 5).

        Unlike pymavlink's check_signature, the timestamp of a stream is only advanced by a
        frame whose signature verified, so a forged frame cannot poison replay protection."""
        key = self._key
        assert key is not None
        end = i + total
        if hashlib.sha256(key + buf[i : end - 6]).digest()[:6] != buf[end - 6 : end]:
            return False
        link_id = buf[crc_pos + 2]
        ts = int.from_bytes(buf[crc_pos + 3 : crc_pos + 9], "little")
        sig = self.mav.signing
        stream = (link_id, sysid, compid)
        last = sig.stream_timestamps.get(stream)
        if last is None:
            if ts + _NEW_STREAM_WINDOW < self._signing_timestamp():
                return False
        elif ts <= last:
            return False  # replay or reordering
        sig.stream_timestamps[stream] = ts
        if ts > sig.timestamp:
            sig.timestamp = ts
        return True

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
