"""Transports of a `Link`: one class per medium behind a small interface (crazyflie-lib-python
style): UDP, TCP client and server, serial; the in-memory one is `mavlink.memory`."""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

from firmware_interface.mavlink.errors import LinkError, LinkLostError
from firmware_interface.mavlink.url import ParsedUrl

__all__ = ["Serial", "TcpClient", "TcpServer", "TcpStream", "Transport", "Udp"]

_UDP_RCVBUF = 4 * 1024 * 1024  # large enough for a burst of several thousand datagrams
_MAX_DATAGRAM = 65535
_MAX_DATAGRAMS_PER_POLL = 4096  # bound one poll() under a flood; the rest waits in the socket
_MAX_TCP_OUTBUF = 4 * 1024 * 1024  # a peer this far behind is not reading: fail loudly


class Transport:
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


class Udp(Transport):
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


class TcpStream(Transport):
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


class TcpClient(TcpStream):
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


class TcpServer(TcpStream):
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


class Serial(Transport):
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
