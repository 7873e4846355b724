#!/usr/bin/env python3
"""Whole-stack speed: case 3 in full lockstep (plant + autopilot + companion, three processes),
and the plant alone, measured in the same invocation (issue 6, "Speed").

    .venv/bin/python tools/bench_stack.py [--case 3] [--duration S] [--no-record] [--json]
                                          [--lockstep pipelined|exact] [--no-pin]
                                          [--in-process [--warm] [--breakdown]]

With --in-process the three programs run in this interpreter (``udt-sitl run --in-process``),
pinned with the plant alone to one CPU: stack.rtf is then start to end on one CPU. --warm adds
stack_warm, a second run in the same interpreter (imports paid: what a sweep worker's later runs
see). --breakdown times that run by program (wrappers at the programs' entry points, the time
of a nested call given to the callee): breakdown.us_per_tick.

Reported:
- stack.rtf: sim time / wall time of the whole three-process run, start to end, and once sim
  time runs (stack.rtf_running: after the programs' start-up, imports and the rendezvous);
- plant_alone.rtf: the same plant stepping in this process with no peer (hover commands,
  sensors and HIL_SENSOR encoding included), over as many ticks as the run had;
- stack.cpu_s per program (psutil, sampled while each runs) and each program's own RTF
  (stack.program_rtf: sim time / its CPU seconds): where the time goes;
- stack.cpu_running_us_per_tick: CPU per 4 ms tick of each program (and of the launcher, which
  tails the record files) while sim time runs, with its kernel share (NAME.sys);
- ratio_stack_over_plant = stack.rtf / plant_alone.rtf, and ratio_running_over_plant.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_interface.scenario import load_case


def plant_alone(case: int, ticks: int) -> dict[str, Any]:
    from firmware_interface.px4_sim import MavlinkPacker
    from sim.bridge import Px4Encoder
    from sim.plant import Plant

    s = load_case(case)
    plant = Plant(s, np.random.default_rng(s.run.seed))
    encoder = Px4Encoder(plant, MavlinkPacker(1, 200))  # the HIL_SENSOR / HIL_GPS bytes of a tick
    v = s.vehicle
    omega_hover = float(np.sqrt(s.mass_total_kg * s.world.gravity_m_s2 / 4 / v.k_f))
    hover = (omega_hover - v.omega_min_rad_s) / (v.omega_max_rad_s - v.omega_min_rad_s)
    t0 = time.perf_counter()
    for _ in range(ticks):
        plant.step([hover] * 4, 0.0)
        encoder.tick()
    wall = time.perf_counter() - t0
    sim_s = ticks / s.sensors.imu_rate_hz
    return {"ticks": ticks, "wall_s": wall, "rtf": sim_s / wall, "us_per_tick": 1e6 * wall / ticks}


def stack(
    case: int,
    duration: float | None,
    record: bool,
    out: Path,
    lockstep: str = "pipelined",
    pin_cpus: bool = True,
    sets: dict[str, Any] | None = None,
    idle_pump: bool = True,
    share_cpu: bool | None = None,
) -> dict[str, Any]:
    import psutil

    from udt_sitl.harness.launcher import Stack, apply_overrides, run

    s = apply_overrides(load_case(case), duration_s=duration)
    if sets:
        s = s.override(sets)
    cpu: dict[str, float] = {}
    samples: list[tuple[float, dict[str, float]]] = []  # (wall, cpu so far) per look
    me = psutil.Process()
    procs: dict[str, psutil.Process] = {}

    def sample(st: Stack) -> None:
        # each program's own process only (its pid is the Python interpreter): a scan of /proc
        # for children at every look would weigh on the launcher's figure it measures
        now = time.monotonic()
        mt = me.cpu_times()
        cpu["launcher"] = mt.user + mt.system
        for name, prog in st.programs.items():
            if prog.proc is None or prog.proc.poll() is not None:
                continue
            try:
                p = procs.get(name)
                if p is None:
                    p = procs[name] = psutil.Process(prog.proc.pid)
                ct = p.cpu_times()
                cpu[name] = max(cpu.get(name, 0.0), ct.user + ct.system)
                cpu[name + ".sys"] = max(cpu.get(name + ".sys", 0.0), ct.system)
            except psutil.Error:
                pass
        samples.append((now, dict(cpu)))

    # The looks come from a thread of this process every 0.2 s, not from the launcher's pump: the
    # pump of a default run works at idle priority and may fall behind (idle_pump=True keeps
    # that default although a `during` hook is given; the hook only hands over the Stack).
    seen: list[Stack] = []
    done = threading.Event()

    def sampler() -> None:
        while not done.wait(0.2):
            if seen:
                sample(seen[0])

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    t0 = time.monotonic()
    try:
        res = run(
            s,
            out,
            record=record,
            during=lambda st: seen.append(st) if not seen else None,
            lockstep=lockstep,
            pin_cpus=pin_cpus,
            idle_pump=idle_pump,
            share_cpu=share_cpu,
        )
    finally:
        done.set()
        th.join()
    sm = res.summary
    sim_s = sm["sim_time_s"]
    # CPU while sim time ran: from the last look before start-up ended to the last look
    t_run = t0 + sm["wall_startup_s"]
    before = [c for w, c in samples if w <= t_run]
    start = before[-1] if before else {}
    ticks = round(sim_s * s.sensors.imu_rate_hz)
    running_cpu = {k: v - start.get(k, 0.0) for k, v in cpu.items()}
    return {
        "cpu_running_s": running_cpu,
        "cpu_running_us_per_tick": {k: 1e6 * v / ticks for k, v in running_cpu.items()},
        "sim_time_s": sim_s,
        "wall_time_s": sm["wall_time_s"],
        "rtf": sm["rtf"],
        "rtf_running": sm["rtf_running"],
        "wall_startup_s": sm["wall_startup_s"],
        "mission_ok": sm["mission_ok"],
        "cpu_s": cpu,
        "program_rtf": {k: (sim_s / v if v > 0 else None) for k, v in cpu.items()},
        "ticks": round(sim_s * s.sensors.imu_rate_hz),
    }


def in_process(case: int, duration: float | None, record: bool, out: Path) -> dict[str, Any]:
    from udt_sitl.harness.launcher import apply_overrides, run

    s = apply_overrides(load_case(case), duration_s=duration)
    cpu0 = time.process_time()
    sm = run(s, out, record=record, in_process=True).summary
    cpu = time.process_time() - cpu0
    sim_s = sm["sim_time_s"]
    return {
        "sim_time_s": sim_s,
        "wall_time_s": sm["wall_time_s"],
        "rtf": sm["rtf"],
        "rtf_running": sm["rtf_running"],
        "wall_startup_s": sm["wall_startup_s"],
        "mission_ok": sm["mission_ok"],
        "cpu_s": {"in_process": cpu},
        "program_rtf": {"in_process": sim_s / cpu if cpu > 0 else None},
        "cpu_running_us_per_tick": {},
        "ticks": round(sim_s * s.sensors.imu_rate_hz),
    }


def _breakdown() -> tuple[dict[str, float], dict[str, int], Any]:
    """Exclusive wall time by program in an in-process run: wrappers on the entry points.

    Each wrapper costs about a microsecond a call (some 30 000 calls in case 3): small beside
    the figures it splits. Returns (seconds by part, calls by part, undo)."""
    from firmware_interface.autopilot.app import Autopilot
    from firmware_interface.mavlink.codec import Parser
    from firmware_interface.mavlink.link import Link
    from firmware_interface.px4_sim import MavlinkPacker
    from firmware_interface.tap import Tap
    from sim.bridge import Px4Bridge, Px4Encoder
    from sim.plant import Plant
    from udt_sitl.harness import inprocess

    pc = time.perf_counter
    acc: dict[str, float] = {}
    calls: dict[str, int] = {}
    stack: list[list[Any]] = []  # [part, start of its current exclusive stretch]
    undo: list[tuple[Any, str, Any]] = []

    def wrap(owner: Any, name: str, part: str) -> None:
        f = getattr(owner, name)

        def timed(*a: Any, **k: Any) -> Any:
            t = pc()
            if stack:
                top = stack[-1]
                acc[top[0]] = acc.get(top[0], 0.0) + t - top[1]
            stack.append([part, t])
            try:
                return f(*a, **k)
            finally:
                t2 = pc()
                acc[part] = acc.get(part, 0.0) + t2 - stack.pop()[1]
                calls[part] = calls.get(part, 0) + 1
                if stack:
                    stack[-1][1] = t2

        undo.append((owner, name, f))
        setattr(owner, name, timed)

    wrap(Px4Bridge, "run", "plant (bridge)")
    wrap(Plant, "step", "plant (physics and sensors)")
    wrap(Px4Encoder, "tick", "plant (HIL encoding)")
    wrap(Autopilot, "pump", "autopilot")
    wrap(inprocess._Companion, "turn", "companion")
    for name in ("log", "log_many", "text"):
        wrap(Tap, name, "records (jsonl)")
    wrap(Parser, "feed", "MAVLink parse")
    wrap(Link, "encode", "MAVLink encode")
    wrap(MavlinkPacker, "hil_actuator_controls", "MAVLink encode")

    def restore() -> None:
        for owner, name, f in reversed(undo):
            setattr(owner, name, f)

    return acc, calls, restore


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--case", type=int, default=3)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--out", default="runs/bench")
    p.add_argument("--json", action="store_true")
    p.add_argument("--lockstep", choices=("pipelined", "exact"), default="pipelined")
    p.add_argument("--no-pin", action="store_true", help="programs not pinned to CPUs")
    p.add_argument("--in-process", action="store_true", help="udt-sitl run --in-process, one CPU")
    p.add_argument("--warm", action="store_true", help="and again in the same interpreter")
    p.add_argument("--breakdown", action="store_true", help="the warm run's time by program")
    # A/B switches of the whole-process speed tricks (docs/PERFORMANCE.md)
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override"
    )
    p.add_argument("--no-idle-pump", action="store_true", help="launcher pump at normal priority")
    p.add_argument("--no-share-cpu", action="store_true", help="companion without --share-cpu")
    a = p.parse_args()
    sets = {}
    for item in a.set:
        key, _, text = item.partition("=")
        sets[key] = json.loads(text)  # a JSON value: 0, 1.5, true, "exact"
    if a.in_process:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        st = in_process(a.case, a.duration, not a.no_record, Path(a.out))
        a.lockstep = "exact, in process, one CPU"
        if a.warm or a.breakdown:
            parts = _breakdown() if a.breakdown else None
            warm = in_process(a.case, a.duration, not a.no_record, Path(a.out + "-warm"))
            if parts is not None:
                acc, calls, restore = parts
                restore()
                ticks = warm["ticks"]
                running = warm["sim_time_s"] / warm["rtf_running"]
                warm["breakdown"] = {
                    "us_per_tick": {k: 1e6 * v / ticks for k, v in acc.items()},
                    "calls": calls,
                    "running_us_per_tick": 1e6 * running / ticks,
                }
    else:
        st = stack(
            a.case,
            a.duration,
            not a.no_record,
            Path(a.out),
            a.lockstep,
            not a.no_pin,
            sets=sets,
            idle_pump=not a.no_idle_pump,
            share_cpu=False if a.no_share_cpu else None,
        )
    pl = plant_alone(a.case, max(st["ticks"], 2500))
    result = {
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "stack": st,
        "plant_alone": pl,
        "ratio_stack_over_plant": st["rtf"] / pl["rtf"],
        "ratio_running_over_plant": st["rtf_running"] / pl["rtf"],
    }
    if a.in_process and (a.warm or a.breakdown):
        result["stack_warm"] = warm
        result["ratio_warm_over_plant"] = warm["rtf"] / pl["rtf"]
    if a.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"whole stack, case {a.case}, full lockstep ({a.lockstep}): {st['rtf']:.1f}x real time ({st['sim_time_s']:.1f} s sim in {st['wall_time_s']:.1f} s wall, mission_ok={st['mission_ok']})"
        )
        print(
            f"  running (after {st['wall_startup_s']:.1f} s of start-up): {st['rtf_running']:.1f}x real time"
        )
        for k, v in st["cpu_s"].items():
            if k.endswith(".sys"):
                continue
            print(
                f"  {k:<10} cpu {v:6.2f} s  -> {st['program_rtf'][k]:.1f}x on its own; "
                + (
                    f"running {st['cpu_running_us_per_tick'][k]:.0f} us per tick "
                    f"({st['cpu_running_us_per_tick'].get(k + '.sys', 0.0):.0f} in the kernel)"
                    if k in st["cpu_running_us_per_tick"]
                    else ""
                )
            )
        print(
            f"plant alone (in process):         {pl['rtf']:.1f}x real time ({pl['us_per_tick']:.0f} us per 4 ms tick)"
        )
        print(
            f"ratio stack / plant alone:        {result['ratio_stack_over_plant']:.2f} "
            f"(running: {result['ratio_running_over_plant']:.2f})"
        )
        if "stack_warm" in result:
            w = result["stack_warm"]
            print(
                f"again in this interpreter:        {w['rtf']:.1f}x start to end, "
                f"{w['rtf_running']:.1f}x running (ratio {result['ratio_warm_over_plant']:.2f})"
            )
            for k, v in sorted(
                w.get("breakdown", {}).get("us_per_tick", {}).items(), key=lambda kv: -kv[1]
            ):
                print(f"  {k:<28} {v:6.1f} us per tick")
    return 0


if __name__ == "__main__":
    sys.exit(main())
