"""The companion clock: the sim time the companion has acted on, for the plant's companion gate
(sim/companion_gate.py; docs/INTERFACES.md "Companion gate").

One UDP datagram per report: the time in microseconds, 8 bytes, little-endian, signed. The last
one is 16 bytes, DONE_US and the sim time the companion ended at: "ending: do not wait for me",
and the plant ends END_TAIL_US of sim time later (so a run's length does not depend on when a
launcher notices the end). Both ends import this module, so the format is written once.
"""

from __future__ import annotations

import contextlib
import socket
import struct
from typing import Any

#: the companion's "I am ending: do not wait for me"
DONE_US = 2**62
TIME = struct.Struct("<q")
#: the last report: DONE_US, then the sim time the companion ended at
END = struct.Struct("<qq")
#: sim time the plant runs on after the companion's end (the records show the vehicle at rest)
END_TAIL_US = 1_000_000


class ClockReport:
    """The companion's side: after each batch of autopilot messages the sim time acted on, and
    DONE_US at the end, so that the plant does not wait for a companion that has finished."""

    def __init__(self, address: tuple[str, int], sock: Any = None) -> None:
        """``sock``: a connected datagram socket to send on (an in-process
        ``firmware_interface.mavlink.memory.MemorySocket``) instead of one to ``address``."""
        self.address = address
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # send-only: connected, so the kernel delivers nothing from anyone to this socket
            sock.connect(address)
        self.sock = sock
        self._last = -1

    def report(self, t_us: int) -> None:
        if t_us != self._last:
            self._last = t_us
            self._send(t_us)

    def done(self, t_end_us: int) -> None:
        with contextlib.suppress(OSError):
            self.sock.send(END.pack(DONE_US, int(t_end_us)))
        self.sock.close()

    def _send(self, t_us: int) -> None:
        with contextlib.suppress(OSError):  # the plant not listening (yet): it gates later
            self.sock.send(TIME.pack(int(t_us)))
