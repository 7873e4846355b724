"""Lockstep with a companion outside the firmware's loop (real PX4 in full lockstep).

PX4's lockstep ties PX4 to the plant's clock, but not the companion: unpaced, the plant and PX4
run as fast as their CPUs allow while the companion, sharing a CPU, may fall behind. Its
setpoints then reach the vehicle hundreds of milliseconds of sim time late, which no real
companion would do (a load-dependent run: on a busy 2-CPU machine the thrust followed the
setpoint 0.8 s late and the vehicle shot into the surface).

The companion reports the sim time of the last autopilot sample it has acted on
(``udt-offboard --clock-to HOST:PORT``; the wire format is firmware_interface/companion_clock.py).
This hook, after each plant tick, holds the plant while it is more than ``max_lag_us`` ahead of that time. It gates
only once the companion has reported, stops gating for good when the companion reports
``DONE_US`` (it is ending) or stays silent for ``timeout_s`` of wall time (it died: the plant
runs on as before), and counts and drops any datagram that is not 8 bytes.
"""

from __future__ import annotations

import select
import socket

from firmware_interface.companion_clock import DONE_US, TIME
from sim.pacing import wall_s
from sim.plant import Plant

__all__ = ["DONE_US", "CompanionGate"]


class CompanionGate:
    def __init__(
        self, max_lag_us: int, *, host: str = "127.0.0.1", port: int = 0, timeout_s: float = 2.0
    ) -> None:
        self.max_lag_us = int(max_lag_us)
        self.timeout_s = timeout_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        self.t_companion_us: int | None = None
        self.enabled = True
        self.waits = 0  # ticks on which the plant waited
        self.wait_s = 0.0  # wall time spent waiting
        self.timeouts = 0
        self.malformed = 0

    def _drain(self) -> None:
        """Read every queued report (the latest time wins; malformed ones are counted)."""
        while True:
            try:
                data = self.sock.recv(64)
            except (BlockingIOError, InterruptedError):
                return
            if len(data) != TIME.size:
                self.malformed += 1
                continue
            (t,) = TIME.unpack(data)
            if self.t_companion_us is None or t > self.t_companion_us:
                self.t_companion_us = t

    def __call__(self, plant: Plant) -> None:
        if not self.enabled:
            return
        self._drain()
        t_c = self.t_companion_us
        if t_c is not None and t_c >= DONE_US:
            self.enabled = False
            return
        if t_c is None or plant.time_us - t_c <= self.max_lag_us:
            return
        self.waits += 1
        t0 = wall_s()  # wall clock: only the bound on waiting for a dead companion
        while plant.time_us - t_c > self.max_lag_us:
            left = self.timeout_s - (wall_s() - t0)
            if left <= 0.0:
                self.timeouts += 1
                self.enabled = False
                break
            ready, _, _ = select.select([self.sock], [], [], left)
            if ready:
                self._drain()
                t_c = self.t_companion_us or t_c  # only moves forward; DONE_US ends the wait
        self.wait_s += wall_s() - t0

    def summary(self) -> str:
        return (
            f"waits={self.waits} wait_s={self.wait_s:.2f} timeouts={self.timeouts} "
            f"malformed={self.malformed}"
        )

    def close(self) -> None:
        self.sock.close()
