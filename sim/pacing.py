"""Wall-clock pacing of the plant loop: the only place the plant reads the wall clock.

PROTOCOLS.md section 1: the simulator owns the clock. Paced runs keep sim time at ``speed``
times wall time (as PX4's Gazebo does at speed 1); unpaced lockstep runs step as soon as the
autopilot answers. Sim time always comes from the plant (integer microseconds); the pacer only
decides how long to wait before the next step, and measures the real-time factor.
"""

from __future__ import annotations

import time

__all__ = ["Pacer", "wall_s"]

#: a paced loop that falls this far behind re-anchors instead of bursting to catch up
_MAX_LAG_S = 0.25


def wall_s() -> float:
    """Monotonic wall clock (s), for pacing, timeouts and real-time factors only."""
    return time.monotonic()


class Pacer:
    """Maps sim time to wall deadlines at a speed factor; ``speed=None`` means unpaced."""

    def __init__(self, speed: float | None) -> None:
        if speed is not None and not speed > 0.0:
            raise ValueError(f"speed factor must be > 0, got {speed}")
        self.speed = speed
        self._wall0 = wall_s()
        self._sim0_us = 0
        self._rtf_wall = self._wall0
        self._rtf_sim_us = 0

    @property
    def paced(self) -> bool:
        return self.speed is not None

    def anchor(self, sim_us: int) -> None:
        """Sim time sim_us is now."""
        self._wall0 = wall_s()
        self._sim0_us = sim_us

    def deadline(self, sim_us: int, speed: float | None = None) -> float:
        """Wall time at which sim time sim_us is due (now when unpaced)."""
        sp = speed if speed is not None else self.speed
        if sp is None:
            return wall_s()
        return self._wall0 + (sim_us - self._sim0_us) * 1e-6 / sp

    def wait_until(self, sim_us: int) -> None:
        """Sleep until sim time sim_us is due (returns at once when unpaced)."""
        if self.speed is None:
            return
        d = self.deadline(sim_us)
        now = wall_s()
        if d > now:
            time.sleep(d - now)
        elif now - d > _MAX_LAG_S:
            self.anchor(sim_us)

    def rtf(self, sim_us: int) -> float:
        """Real-time factor since the last call (sim seconds per wall second)."""
        now = wall_s()
        dw = now - self._rtf_wall
        ds = (sim_us - self._rtf_sim_us) * 1e-6
        self._rtf_wall, self._rtf_sim_us = now, sim_us
        return ds / dw if dw > 0.0 else float("inf")
