"""udt-autopilot's process loop: the sockets of one `Autopilot`, read and waited on.

The `Autopilot` steps on the frames it is given (``process``) and answers through its links; this
loop is what a process adds around it: select() on the simulator link and the MAVLink links,
and the busy-poll of the pipelined companion lockstep. The in-process stack steps the same
object without it (``udt_sitl.harness.inprocess``).
"""

from __future__ import annotations

import os
import select

from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.sim_side import SimClosedError, SimConnection

__all__ = ["serve"]


def _no_yield() -> None:
    return None


def serve(pilot: Autopilot, sim: SimConnection) -> int:
    """Run until the plant closes the simulator link; the exit code of the process."""
    pilot.start(sim)
    servers = pilot.servers
    all_fds = [sim.fileno(), *[s.link.fileno() for s in servers]]
    # In pipelined companion lockstep the onboard link is read only at the wait points (the
    # HIGHRES_IMU ticks), so what the companion sends takes effect at a sim time that does not
    # depend on when it arrived: the run stays deterministic.
    gated = [fd for fd in all_fds if not servers or fd != servers[0].link.fileno()]
    by_fd = {s.link.fileno(): s for s in servers}
    polls = pilot.sim_busy_polls
    yield_cpu = getattr(os, "sched_yield", _no_yield)
    try:
        while True:
            pipelined = pilot.companion_active and pilot.companion_pipeline
            # Pipelined, the next HIL_SENSOR is usually there already (the plant runs a step
            # ahead): read first, select only when it is not. The other links are looked at
            # with each HIGHRES_IMU (Autopilot._after_tick) as well.
            frames = sim.read() if pipelined else []
            if not frames and pipelined:
                # The sample is due within about one plant step: pays where a sleep in select()
                # is a costly wake-up (a VM's halted vCPU), neutral elsewhere (docs/PERFORMANCE.md).
                for _ in range(polls):
                    yield_cpu()
                    frames = sim.read()
                    if frames:
                        break
            if not frames:
                r, _, _ = select.select(gated if pipelined else all_fds, [], [], 1.0)
                for fd in r:
                    srv = by_fd.get(fd)
                    if srv is not None:
                        srv.service()
                frames = sim.read() if sim.fileno() in r else []
            if frames:
                pilot.process(frames)
    except SimClosedError as exc:
        print(f"udt-autopilot: {exc}; exiting", file=pilot.out, flush=True)
    finally:
        pilot.close()
    return 0
