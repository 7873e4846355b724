"""The companion's clock at the plant: lockstep with a companion outside the firmware's loop
(real PX4 in full lockstep), and the end of the run.

PX4's lockstep ties PX4 to the plant's clock, but not the companion: unpaced, the plant and PX4
run as fast as their CPUs allow while the companion, sharing a CPU, may fall behind. Its
setpoints then reach the vehicle hundreds of milliseconds of sim time late, which no real
companion would do (a load-dependent run: on a busy 2-CPU machine the thrust followed the
setpoint 0.8 s late and the vehicle shot into the surface).

The companion reports the sim time of the last autopilot sample it has acted on
(``udt-offboard --clock-to HOST:PORT``; the wire format is firmware_interface/companion_clock.py).
With ``max_lag_us`` this hook, after each plant tick, holds the plant while it is more than
that ahead of the companion. It gates only once the companion has reported, stops gating when
the companion reports its end or stays silent for ``timeout_s`` of wall time (it died: the
plant runs on as before). Without ``max_lag_us`` it only listens for the end.

The companion's last report carries the sim time it ended at; the plant ends ``END_TAIL_US``
later (``CompanionEnded``), so a run's sim time is the same whatever the host's load.
Reports from a stranger or with an impossible time are counted and dropped (``_drain``).
"""

from __future__ import annotations

import select
import socket
from typing import Any

from firmware_interface.companion_clock import DONE_US, END, END_TAIL_US, TIME
from sim.pacing import wall_s
from sim.plant import Plant

__all__ = ["DONE_US", "CompanionEnded", "CompanionGate"]


class CompanionEnded(Exception):  # noqa: N818 - the normal end of a run, not an error
    """The companion ended and the plant has run END_TAIL_US past it: the run is over."""

    def __init__(self, end_us: int, t_us: int) -> None:
        super().__init__(f"the companion ended at sim time {end_us * 1e-6:.3f} s")
        self.end_us = end_us
        self.t_us = t_us


class CompanionGate:
    def __init__(
        self,
        max_lag_us: int | None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        timeout_s: float = 2.0,
        tail_us: int = END_TAIL_US,
        sock: Any = None,
    ) -> None:
        """``sock``: a bound non-blocking datagram socket to listen on instead of host:port (an
        in-process ``firmware_interface.mavlink.memory.MemorySocket``)."""
        self.max_lag_us = max_lag_us
        self.timeout_s = timeout_s
        self.tail_us = tail_us
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((host, port))
            sock.setblocking(False)
            port = int(sock.getsockname()[1])
        self.sock = sock
        self.port = port
        self.t_companion_us: int | None = None
        self.end_us: int | None = None  # the sim time the companion ended at
        self.enabled = max_lag_us is not None  # gating (the end is always listened for)
        self.waits = 0  # ticks on which the plant waited
        self.wait_s = 0.0  # wall time spent waiting
        self.timeouts = 0
        self.malformed = 0
        self.foreign = 0  # reports from another address than the first sender's
        self.bad_time = 0  # reports ahead of the plant or older than the last one
        self._sender: tuple[str, int] | None = None

    def _drain(self, now_us: int) -> None:
        """Read every queued report. The first sender is the companion; a report from another
        address, one older than the last, or one ahead of the plant's own time (nothing can have
        acted on a sample not yet sent) is counted and dropped, and so is any datagram that is
        neither a time (8 bytes) nor the end (16 bytes, DONE_US first)."""
        while True:
            try:
                data, addr = self.sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            n = len(data)
            if n == END.size:
                done, t = END.unpack(data)
                if done != DONE_US:
                    self.malformed += 1
                    continue
            elif n == TIME.size:
                done, t = 0, TIME.unpack(data)[0]
            else:
                self.malformed += 1
                continue
            if self._sender is None:
                self._sender = addr
            elif addr != self._sender:
                self.foreign += 1
                continue
            last = self.t_companion_us
            if t > now_us or (last is not None and t < last):
                self.bad_time += 1
                continue
            self.t_companion_us = t
            if done:
                self.end_us = t
                self.enabled = False

    def __call__(self, plant: Plant) -> None:
        now = plant.time_us
        if self.end_us is None:
            self._drain(now)
        if self.end_us is not None:
            if now >= self.end_us + self.tail_us:
                raise CompanionEnded(self.end_us, now)
            return
        if not self.enabled:
            return
        t_c = self.t_companion_us
        lag = self.max_lag_us
        assert lag is not None
        if t_c is None or now - t_c <= lag:
            return
        self.waits += 1
        t0 = wall_s()  # wall clock: only the bound on waiting for a dead companion
        while now - t_c > lag and self.end_us is None:
            left = self.timeout_s - (wall_s() - t0)
            if left <= 0.0:
                self.timeouts += 1
                self.enabled = False
                break
            ready, _, _ = select.select([self.sock], [], [], left)
            if ready:
                self._drain(now)
                t_c = self.t_companion_us if self.t_companion_us is not None else t_c
        self.wait_s += wall_s() - t0

    def summary(self) -> str:
        end = "none" if self.end_us is None else f"{self.end_us * 1e-6:.3f}s"
        return (
            f"waits={self.waits} wait_s={self.wait_s:.2f} timeouts={self.timeouts} "
            f"malformed={self.malformed} foreign={self.foreign} bad_time={self.bad_time} "
            f"companion_end={end}"
        )

    def close(self) -> None:
        self.sock.close()
