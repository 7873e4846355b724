"""In-memory transports: the same MAVLink bytes as the sockets, between programs that run in
one interpreter (``udt-sitl run --in-process``).

A ``Pipe`` joins two ends. What one end writes is queued, chunk by chunk (a datagram, or one
``send`` of a stream), for the other. Nothing runs on its own: an end that is read while empty
calls its ``on_empty`` hook first, which steps the program on the other side (the one whose
answer is awaited) until it has written something or has nothing to do. That makes the lockstep
of the three programs a chain of calls, in the order the socket lockstep gives: the plant waits
for the autopilot's answer, the autopilot waits for the companion's.

Two faces over one end: ``MemorySocket`` looks like a non-blocking socket (``send``,
``sendall``, ``recv``, ``recvfrom``) for the simulator link and the companion clock, and
``MemoryTransport`` is a ``link.Link`` transport for the MAVLink links.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["End", "MemorySocket", "MemoryTransport", "Pipe"]


class End:
    """One end of a ``Pipe``: its inbox, its peer, and the hook that fills an empty inbox."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.inbox: deque[bytes] = deque()
        self.peer: End | None = None
        self.on_empty: Callable[[], None] | None = None
        self.closed = False  # this end was closed
        self.discard = False  # nobody reads this end: what comes is dropped (a GCS port)
        self.bytes_written = 0

    def write(self, data: bytes) -> None:
        peer = self.peer
        self.bytes_written += len(data)
        if peer is None or peer.closed or peer.discard or self.closed:
            return  # as UDP to nobody: gone (a stream peer sees the close instead)
        peer.inbox.append(bytes(data))

    def fill(self) -> bool:
        """Whether there is something to read, after the peer's program had its turn."""
        if not self.inbox and self.on_empty is not None:
            self.on_empty()
        return bool(self.inbox)

    @property
    def peer_closed(self) -> bool:
        return self.peer is None or self.peer.closed

    def close(self) -> None:
        self.closed = True


class Pipe:
    """Two joined ends, ``a`` and ``b``."""

    def __init__(self, name: str) -> None:
        self.a = End(f"{name}/a")
        self.b = End(f"{name}/b")
        self.a.peer, self.b.peer = self.b, self.a


class MemorySocket:
    """A non-blocking socket over an ``End``: ``recv`` of an empty inbox (after ``on_empty``)
    raises BlockingIOError, and returns b"" once the peer has closed and all was read."""

    bounded = True  # a read returns at once (after the peer's turn): waits loop on it

    def __init__(self, end: End, address: tuple[str, int] = ("mem", 0)) -> None:
        self.end = end
        self.address = address

    def send(self, data: bytes) -> int:
        self.end.write(data)
        return len(data)

    def sendall(self, data: bytes) -> None:
        self.end.write(data)

    def recv(self, bufsize: int) -> bytes:
        end = self.end
        if end.fill():
            return end.inbox.popleft()
        if end.peer_closed:
            return b""
        raise BlockingIOError

    def recvfrom(self, bufsize: int) -> tuple[bytes, tuple[str, int]]:
        """A datagram: BlockingIOError when none is queued (a closed peer sends no more)."""
        end = self.end
        if end.fill():
            return end.inbox.popleft(), self.address
        raise BlockingIOError

    def readable(self, timeout: float | None = None) -> bool:
        """Whether a recv would return something (the peer had its turn); no waiting."""
        return self.end.fill() or self.end.peer_closed

    def close(self) -> None:
        self.end.close()


class MemoryTransport:
    """A ``link.Link`` transport (datagram semantics, as UDP) over an ``End``."""

    datagram = True

    def __init__(self, end: End) -> None:
        self.end = end
        self.name = end.name

    def fileno(self) -> int:
        raise OSError(f"{self.name}: an in-memory link has no file descriptor")

    @property
    def connected(self) -> bool:
        return not self.end.peer_closed

    @property
    def local_address(self) -> tuple[str, int]:
        return ("mem", 0)

    def recv(self) -> list[tuple[bytes, Any]]:
        inbox = self.end.inbox
        out = [(c, None) for c in inbox]
        inbox.clear()
        return out

    def write(self, data: bytes) -> bool:
        self.end.write(data)
        return True

    def write_many(self, frames: Sequence[bytes]) -> tuple[int, int]:
        n = 0
        for f in frames:
            self.end.write(f)
            n += len(f)
        return len(frames), n

    def wait_readable(self, timeout: float | None) -> bool:
        return self.end.fill()

    def flush(self) -> None:
        pass

    def accept_peer(self, addr: Any) -> None:
        pass

    def close(self) -> None:
        self.end.close()
