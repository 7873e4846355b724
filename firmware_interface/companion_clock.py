"""The companion clock: the sim time the companion has acted on, for the plant's companion gate
(sim/companion_gate.py; docs/INTERFACES.md "Companion gate").

One UDP datagram per report: the time in microseconds, 8 bytes, little-endian, signed. DONE_US
means "ending: do not wait for me". Both ends import this module, so the format is written once.
"""

from __future__ import annotations

import contextlib
import socket
import struct

#: the companion's "I am ending: do not wait for me"
DONE_US = 2**62
TIME = struct.Struct("<q")


class ClockReport:
    """The companion's side: after each batch of autopilot messages the sim time acted on, and
    DONE_US at the end, so that the plant does not wait for a companion that has finished."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._last = -1

    def report(self, t_us: int) -> None:
        if t_us != self._last:
            self._last = t_us
            self._send(t_us)

    def done(self) -> None:
        self._send(DONE_US)
        self.sock.close()

    def _send(self, t_us: int) -> None:
        with contextlib.suppress(OSError):  # the plant not listening (yet): it gates later
            self.sock.sendto(TIME.pack(int(t_us)), self.address)
