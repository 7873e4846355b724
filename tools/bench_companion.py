#!/usr/bin/env python3
"""Companion speed in one process: ``udt-offboard``'s per-step cost without sockets (issue 6).

    .venv/bin/python tools/bench_companion.py [--case 3] [--steps N] [--no-record] [--json]
                                              [--profile]

Synthetic PX4 telemetry at the control rate, as the simulated autopilot sends it in lockstep
(one datagram per control period: ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
ACTUATOR_OUTPUT_STATUS, NAMED_VALUE_FLOAT ARM_JOINT, HIGHRES_IMU, and a HEARTBEAT once per sim
second that reports OFFBOARD and armed) is fed to ``Link.feed`` and dispatched to an
``OffboardNode``, exactly the receive path of the CLI loop minus the socket. The vehicle hovers
with seeded sensor noise, so the mission walks STREAM .. TAKEOFF and stays there; both
observers, the mission step, the MAVLink encoding of the step's messages and (unless
``--no-record``) the ``companion/*`` records run every step. Sends go nowhere (a udpin link
without a peer makes no syscall). Reported (the fastest of ``--repeat`` runs): CPU and wall
microseconds per control step (parse + dispatch + step + encode + records), the CPU per step of
the second half alone (both Kalman filters on their converged gain by then), and the time to
import ``udt_sitl.companion.offboard``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pymavlink.dialects.v20 import common as mavlink2

from firmware_interface.dialects import get_dialect
from firmware_interface.dialects.px4 import PX4_MODES
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case
from firmware_interface.tap import Tap
from udt_sitl.companion.mission import plan_mission
from udt_sitl.companion.offboard import OffboardNode

_ARMED_CUSTOM = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def telemetry(case: int, steps: int, seed: int = 1) -> list[bytes]:
    """One datagram per control step (the autopilot's lockstep telemetry), hovering at 1 m."""
    s = load_case(case)
    mav = mavlink2.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(seed)
    period_us = round(1e6 / s.companion.control_rate_hz)
    g = s.world.gravity_m_s2
    hover = math.sqrt(s.mass_total_kg * g / (4 * s.vehicle.k_f))
    v = s.vehicle
    c_hover = (hover - v.omega_min_rad_s) / (v.omega_max_rad_s - v.omega_min_rad_s)
    out: list[bytes] = []
    for k in range(steps):
        t = (k + 1) * period_us
        a = rng.normal(0.0, 0.05, 3)
        w = rng.normal(0.0, 0.01, 3)
        frames = [
            mavlink2.MAVLink_attitude_quaternion_message(t // 1000, 1.0, 0.0, 0.0, 0.0, 0, 0, 0),
            mavlink2.MAVLink_local_position_ned_message(t // 1000, 0, 0, -1.0, 0, 0, 0),
            mavlink2.MAVLink_actuator_output_status_message(t, 4, [c_hover] * 4 + [0.0] * 28),
            mavlink2.MAVLink_named_value_float_message(t // 1000, b"ARM_JOINT", 0.0),
            mavlink2.MAVLink_highres_imu_message(
                t, a[0], a[1], a[2] - g, w[0], w[1], w[2], 0, 0, 0, 1013.0, 0, 0, 20.0, 0x3F
            ),
        ]
        if k % s.companion.control_rate_hz == 0:
            frames.insert(
                0,
                mavlink2.MAVLink_heartbeat_message(
                    2, 12, _ARMED_CUSTOM, PX4_MODES["OFFBOARD"], 4, 3
                ),
            )
        out.append(b"".join(bytes(f.pack(mav)) for f in frames))
    return out


def bench(case: int, steps: int, record: bool, profile: bool = False) -> dict[str, Any]:
    s = load_case(case)
    data = telemetry(case, steps)
    link = Link("udpin:127.0.0.1:0", source_system=1, source_component=191, name="bench")
    with tempfile.TemporaryDirectory() as tmp:
        tap = Tap(Path(tmp) / "companion.jsonl" if record else None, source="companion")
        node = OffboardNode(
            s, plan_mission(s), link, get_dialect("px4"), "px4", tap, log=io.StringIO()
        )
        feed, dispatch = link.feed, node.dispatcher.dispatch
        prof = None
        if profile:
            from pyinstrument import Profiler

            prof = Profiler(interval=0.0001)
            prof.start()
        half = len(data) // 2
        t0, c0 = time.perf_counter(), time.process_time()
        for d in data[:half]:
            dispatch(feed(d))
        steps_half, c_half = node.steps, time.process_time()
        for d in data[half:]:
            dispatch(feed(d))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        cpu_late = time.process_time() - c_half
        if prof is not None:
            prof.stop()
            print(prof.output_text(unicode=False, color=False))
        tap.close()
    link.close()
    return {
        "steps": node.steps,
        "phase": node.mission.phase.value,
        "record": record,
        "wall_s": wall,
        "us_per_step": 1e6 * wall / max(1, node.steps),
        "cpu_us_per_step": 1e6 * cpu / max(1, node.steps),
        # The second half only: both Kalman filters on their fixed gain (it engages once their
        # covariances have held still for ``_SteadyGain.n`` samples) and the hover settled.
        "cpu_us_per_step_late": 1e6 * cpu_late / max(1, node.steps - steps_half),
        "kalman_steady_gain": [node.kalman._ss_t.active, node.kalman._ss_r.active],
    }


def import_time_s() -> float:
    """Wall time of a fresh interpreter importing the companion (its start-up before main)."""
    code = "import time; t = time.perf_counter(); import udt_sitl.companion.offboard; "
    code += "print(time.perf_counter() - t)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return float(out.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--case", type=int, default=3)
    p.add_argument("--steps", type=int, default=1500, help="control steps (50 Hz: 30 s)")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", action="store_true", help="pyinstrument profile of the loop")
    p.add_argument(
        "--repeat", type=int, default=3, help="runs; the fastest is reported (shared machine)"
    )
    a = p.parse_args()
    runs = [bench(a.case, a.steps, not a.no_record, a.profile) for _ in range(max(1, a.repeat))]
    r = min(runs, key=lambda x: x["cpu_us_per_step"])
    r["import_s"] = min(import_time_s() for _ in range(3))
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(
            f"companion in process: {r['cpu_us_per_step']:.0f} us CPU "
            f"({r['us_per_step']:.0f} us wall) per control step over "
            f"{r['steps']} steps (records {'on' if r['record'] else 'off'}, ended in "
            f"{r['phase']}); second half (converged Kalman gains) "
            f"{r['cpu_us_per_step_late']:.0f} us; import udt_sitl.companion.offboard "
            f"{r['import_s'] * 1e3:.0f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
