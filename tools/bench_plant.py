#!/usr/bin/env python3
"""Plant speed: plant-only ticks and lockstep round trips over TCP, as real-time factors.

    .venv/bin/python tools/bench_plant.py [--case 3] [--seconds S] [--json] [--profile]
                                          [--per-step]

- plant (air): hovering in free air; one tick = 4 physics substeps + sensors + truth + the PX4
  tick encoding (HIL_SENSOR and what else is due; HIL_STATE_QUATERNION at udt-autopilot's
  interval), as the bridge does it;
- plant (ground): resting on the ground (box-plane contact makes the solver work);
- plant (contact): holding a pose against the surface (the tool-tip contact), with the
  test-support hold controller's cost subtracted;
- lockstep tcp: ``udt-sim --lockstep`` in its own process and a trivial client here that
  answers every HIL_SENSOR with a HIL_ACTUATOR_CONTROLS: round trips per wall second.
RTF = sim seconds per wall second (one tick = 4 ms of sim time). ``--per-step`` runs the plant
with ``physics.internal_substeps = false`` (one stepSimulation per 1 ms physics step, the
reference path) for before/after pairs.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from firmware_interface.autopilot.sim_side import HIL_STATE_INTERVAL_US
from firmware_interface.px4_sim import (
    HIL_ACTUATOR_CONTROLS_LOCKSTEP,
    FrameParser,
    MavlinkPacker,
    decode_hil_sensor,
)
from firmware_interface.scenario import Scenario, load_case

#: set by --per-step: the scenario overrides of every benchmark
_OVERRIDES: dict[str, Any] = {}


def _scenario(case: int) -> Scenario:
    return load_case(case).override(_OVERRIDES) if _OVERRIDES else load_case(case)


def _plant(case: int) -> tuple[Any, Any, Any]:
    from sim.bridge import Px4Encoder
    from sim.plant import Plant

    s = _scenario(case)
    plant = Plant(s, np.random.default_rng(s.run.seed))
    enc = Px4Encoder(plant, MavlinkPacker(1, 200))
    # HIL_STATE_QUATERNION at the interval udt-autopilot asks for (the stack's load)
    enc.set_state_interval(HIL_STATE_INTERVAL_US)
    return s, plant, enc


def bench_air(case: int, ticks: int) -> dict[str, Any]:
    s, plant, enc = _plant(case)
    w = math.sqrt(s.mass_total_kg * s.world.gravity_m_s2 / (4 * s.vehicle.k_f))
    v = s.vehicle
    # the plant's map omega = omega_min + c (omega_max - omega_min) inverted
    c = (w - v.omega_min_rad_s) / (v.omega_max_rad_s - v.omega_min_rad_s)
    plant.place([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w] * 4)
    cmd = [c] * 4
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        plant.step(cmd, 0.0)
        enc.tick()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    z = plant.truth.pos_w[2]
    plant.close()
    row = _row("plant (air)", ticks, wall, s.sensors.imu_rate_hz, cpu)
    row["z_at_end_m"] = z  # still in the air (started at 1 m)
    return row


def bench_ground(case: int, ticks: int) -> dict[str, Any]:
    s, plant, enc = _plant(case)
    cmd = [0.0] * 4
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        plant.step(cmd, 0.0)
        enc.tick()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    plant.close()
    return _row("plant (ground)", ticks, wall, s.sensors.imu_rate_hz, cpu)


def bench_contact(case: int, ticks: int) -> dict[str, Any]:
    from sim.testing import HoldController, contact_pose
    from udt_sitl.companion import model

    s, plant, enc = _plant(case)
    beta = s.surface.beta_rad
    phi = math.radians(s.mission.roll_deg if s.mission.roll_deg is not None else -10.0)
    alpha = float(model.k_s(beta)) * (abs(beta) - abs(phi))
    pos, quat = contact_pose(plant, phi, alpha)
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    w = math.sqrt(g_t / math.cos(phi) / (4 * s.vehicle.k_f))
    plant.place(pos, quat, alpha, [w] * 4)
    ctl = HoldController(plant, phi, pos[2], pos[0])
    servo = alpha / math.radians(s.arm.servo_range_deg)
    t_ctl = c_ctl = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        a, b = time.perf_counter(), time.process_time()
        cmd = ctl(plant.truth)
        t_ctl += time.perf_counter() - a
        c_ctl += time.process_time() - b
        plant.step(cmd, servo)
        enc.tick()
    wall = time.perf_counter() - t0 - t_ctl
    cpu = time.process_time() - c0 - c_ctl
    contact = plant.truth.contact
    plant.close()
    row = _row("plant (contact)", ticks, wall, s.sensors.imu_rate_hz, cpu)
    row["contact_points_at_end"] = contact
    return row


def bench_lockstep(case: int, ticks: int) -> dict[str, Any]:
    s = _scenario(case)
    src = ["--case", str(case)]
    if _OVERRIDES:
        # the same overrides for udt-sim: a scenario file on the case
        lines = [f'base = "case{case}"']
        for key, value in _OVERRIDES.items():
            section, name = key.split(".")
            lines += [f"[{section}]", f"{name} = {json.dumps(value)}"]
        with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
            f.write("\n".join(lines) + "\n")
        src = ["--scenario", f.name]
    argv = [
        sys.executable,
        "-c",
        "import sys; from sim.cli import main; sys.exit(main())",
        "--autopilot",
        "px4",
        "--port",
        "0",
        *src,
        "--lockstep",
        "--duration",
        str(max(1.0, 2.0 * ticks / s.sensors.imu_rate_hz + 1.0)),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        m = re.search(r"tcp:[\d.]+:(\d+)", proc.stdout.readline())
        if not m:
            raise RuntimeError("udt-sim did not start")
        sock = socket.create_connection(("127.0.0.1", int(m.group(1))))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        parser, packer = FrameParser(), MavlinkPacker(1, 1)
        zeros = [0.0] * 16
        n = 0
        t0 = c0 = 0.0
        while n < ticks:
            data = sock.recv(1 << 16)
            if not data:
                break
            for fr in parser.feed(data):
                if fr.msgid == 107:
                    t = decode_hil_sensor(fr.payload).time_usec
                    sock.sendall(
                        packer.hil_actuator_controls(t, zeros, 1, HIL_ACTUATOR_CONTROLS_LOCKSTEP)
                    )
                    n += 1
                    if n == 50:  # past free-run and start-up
                        t0 = time.perf_counter()
                        c0 = _cpu_s(proc.pid)
        wall = time.perf_counter() - t0
        cpu = _cpu_s(proc.pid) - c0  # udt-sim's own CPU time (the plant side of the round trip)
        sock.close()
    finally:
        proc.kill()
        proc.wait()
    return _row("lockstep tcp", n - 50, wall, s.sensors.imu_rate_hz, cpu)


def _cpu_s(pid: int) -> float:
    import psutil

    t = psutil.Process(pid).cpu_times()
    return float(t.user + t.system)


def _row(
    name: str, ticks: int, wall: float, rate: float, cpu: float | None = None
) -> dict[str, Any]:
    return {
        "name": name,
        "ticks": ticks,
        "wall_s": wall,
        "us_per_tick": 1e6 * wall / ticks,
        # this process's CPU time per tick: steadier than wall time on a shared machine
        "cpu_us_per_tick": None if cpu is None else 1e6 * cpu / ticks,
        "ticks_per_s": ticks / wall,
        "rtf": ticks / rate / wall,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0, help="sim seconds per benchmark")
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", action="store_true", help="pyinstrument profile of plant (air)")
    p.add_argument(
        "--per-step",
        action="store_true",
        help="physics.internal_substeps = false (one engine call per physics step)",
    )
    args = p.parse_args(argv)
    if args.per_step:
        _OVERRIDES["physics.internal_substeps"] = False
    ticks = round(args.seconds * 250)
    if args.profile:
        from pyinstrument import Profiler

        prof = Profiler(interval=0.0001)
        prof.start()
        bench_air(args.case, ticks)
        prof.stop()
        print(prof.output_text(unicode=False, color=False))
        return 0
    rows = [
        bench_air(args.case, ticks),
        bench_ground(args.case, ticks),
        bench_contact(args.case, ticks),
        bench_lockstep(args.case, ticks),
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(
            f"{'benchmark':18s} {'ticks':>7s} {'us/tick':>9s} {'cpu us':>8s} "
            f"{'ticks/s':>9s} {'RTF':>7s}"
        )
        for r in rows:
            cpu = r["cpu_us_per_tick"]
            print(
                f"{r['name']:18s} {r['ticks']:7d} {r['us_per_tick']:9.1f} "
                f"{'-' if cpu is None else f'{cpu:.1f}':>8s} {r['ticks_per_s']:9.0f} {r['rtf']:7.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
