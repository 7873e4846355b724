"""``udt-sitl run --in-process``: the plant, udt-autopilot and the companion in one interpreter.

The same three programs as ``udt-sitl run --lockstep exact`` (their own objects, built as their
process mains build them), joined by in-memory transports that carry the same MAVLink bytes
(``firmware_interface.mavlink.memory``) instead of loopback sockets. Nothing runs by itself:
the plant steps, and its read of the autopilot's answer steps the autopilot; the autopilot's
wait for the companion's setpoint steps the companion. The exact lockstep's order becomes a
chain of calls, and the records are byte for byte those of the socket run (a test compares
them).

Only the simulated autopilot runs in process; PX4 and ArduPilot stay programs of their own.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_interface.autopilot.app import Autopilot, make_signing
from firmware_interface.autopilot.offboard_api import COMPID, SYSID
from firmware_interface.autopilot.sim_side import SimConnection
from firmware_interface.companion_clock import ClockReport
from firmware_interface.dialects import get_dialect
from firmware_interface.mavlink import Link
from firmware_interface.mavlink.memory import End, MemorySocket, MemoryTransport, Pipe
from firmware_interface.scenario import Scenario, load_scenario
from firmware_interface.signing import SigningConfig, load_key
from firmware_interface.tap import Tap
from udt_sitl.companion.mission import Phase, plan_mission
from udt_sitl.companion.offboard import OffboardNode, finish, turn

__all__ = ["InProcessRun", "run_in_process"]

#: the companion's MAVLink ids (udt-offboard's defaults: system 1, 191 onboard computer)
COMPANION_SYSID = 1
COMPANION_COMPID = 191


@dataclass
class InProcessRun:
    """What an in-process run gives the launcher: each program's exit code and printed lines."""

    returncodes: dict[str, int | None]
    lines: dict[str, list[str]] = field(default_factory=dict)
    t_loop0: float = 0.0  # time.monotonic() when the plant's loop began (start-up before it)


class _Lines(io.StringIO):
    """A program's printed output, kept as lines (the launcher's ``Program.lines``)."""

    def lines(self) -> list[str]:
        return self.getvalue().splitlines()


def run_in_process(
    scenario_file: Path,
    files: dict[str, Path],
    companion_json: Path,
    signing_key: Path | None,
) -> InProcessRun:
    """One run of the three programs in this interpreter; the records go to ``files`` as the
    programs' ``--record-to`` would write them."""
    sc = load_scenario(scenario_file)  # what each program reads from the run folder
    out = {name: _Lines() for name in ("plant", "autopilot", "companion")}
    sim, offboard, gcs, clock, mocap = (
        Pipe(n) for n in ("sim", "offboard", "gcs", "clock", "mocap")
    )
    gcs.b.discard = True  # no ground station: the GCS link sends into the void, as to a free port

    companion = _Companion(sc, files["companion"], companion_json, signing_key, out["companion"])
    companion.attach(offboard.b, clock.a, mocap.b if sc.sensors.mocap_rate_hz > 0 else None)
    pilot = _autopilot(sc, files["autopilot"], signing_key, out["autopilot"], offboard.a, gcs.a)
    offboard.a.on_empty = companion.turn  # the autopilot waits for the companion: it steps

    codes: dict[str, int | None] = {"plant": None, "autopilot": None, "companion": None}
    try:
        pilot.rendezvous()
        conn = SimConnection("mem:sim:0")
        conn.attach(MemorySocket(sim.b))
        pilot.start(conn)
        sim.a.on_empty = pilot.pump  # the plant waits for the autopilot's answer: it steps
        started: list[float] = []
        codes["plant"] = _plant(
            sc, files["plant"], out["plant"], sim.a, clock.b, mocap.a, started.append
        )
        pilot.pump()  # the plant's last tick, as the autopilot reads it before the close
    finally:
        sim.a.close()
        pilot.close()
        codes["autopilot"] = 0
        codes["companion"] = companion.end()
    lines = {name: o.lines() for name, o in out.items()}
    return InProcessRun(codes, lines, started[0] if started else time.monotonic())


def _autopilot(
    sc: Scenario, record_to: Path, key: Path | None, out: _Lines, offboard: End, gcs: End
) -> Autopilot:
    """udt-autopilot --lockstep-companion with its offboard and GCS links (its cli.main)."""
    links = []
    for name, end, link_id in (("offboard", offboard, 0), ("gcs", gcs, 1)):
        link = Link(
            f"mem:{name}:0",
            source_system=SYSID,
            source_component=COMPID,
            signing=make_signing(None if key is None else str(key), link_id),
            name=name,
            transport=MemoryTransport(end),
        )
        links.append((link, name, name == "gcs"))
    pilot = Autopilot(sc, lockstep_companion=True, record_to=str(record_to), out=out)
    for link, name, is_gcs in links:
        pilot.attach(link, name, gcs=is_gcs)
    return pilot


class _Companion:
    """udt-offboard --lockstep, stepped by ``turn`` (its main and receive loop)."""

    def __init__(
        self, sc: Scenario, record_to: Path, summary_out: Path, key: Path | None, out: _Lines
    ) -> None:
        self.sc = sc
        self.record_to = record_to
        self.summary_out = summary_out
        self.signing = None if key is None else SigningConfig(load_key(str(key)))
        self.out = out
        self.ended = False

    def attach(self, offboard: End, clock: End, mocap: End | None) -> None:
        sc = self.sc
        plan = plan_mission(sc)
        self.link = Link(
            "mem:offboard:0",
            source_system=COMPANION_SYSID,
            source_component=COMPANION_COMPID,
            signing=self.signing,
            name="offboard",
            transport=MemoryTransport(offboard),
        )
        self.mocap_link = (
            None
            if mocap is None
            else Link("mem:mocap:0", name="mocap", transport=MemoryTransport(mocap))
        )
        self.clock = ClockReport(("mem", 0), sock=MemorySocket(clock))
        self.tap = Tap(str(self.record_to), source="companion")
        self.node = OffboardNode(
            sc, plan, self.link, get_dialect("px4"), "px4", self.tap, log=self.out
        )
        self.node._say(f"plan: {plan.describe()}; listening in process (px4)")

    def turn(self) -> None:
        if self.ended:
            return
        turn(self.node, self.link, self.mocap_link, self.clock)
        if self.node.mission.done:
            self.end()

    def end(self) -> int:
        """As udt-offboard ends (its finally block); the exit code it would give."""
        if not self.ended:
            self.ended = True
            finish(
                self.node,
                self.tap,
                [self.link, self.mocap_link],
                self.clock,
                str(self.summary_out),
            )
        return 0 if self.node.mission.phase is Phase.DONE else 1


def _plant(
    sc: Scenario,
    record_to: Path,
    out: _Lines,
    conn_end: End,
    clock_end: End,
    mocap_end: End,
    on_start: Callable[[float], None],
) -> int:
    """udt-sim --autopilot px4 --lockstep --companion-clock (sim/cli.py main); its exit code."""
    from sim.bridge import (
        AutopilotGoneError,
        BridgeError,
        LockstepTimeoutError,
        Px4Bridge,
        StatusPrinter,
        TruthRecorder,
    )
    from sim.cli import EXIT_ERROR, EXIT_GONE, EXIT_OK, EXIT_TIMEOUT
    from sim.companion_gate import CompanionEnded, CompanionGate
    from sim.pacing import Pacer
    from sim.plant import Plant

    run = sc.run
    pacer = Pacer(None)
    plant = Plant(sc, np.random.default_rng(run.seed))
    tap = Tap(str(record_to), source="plant")
    hooks: list = [StatusPrinter(pacer, out=out)]
    mocap = None
    if sc.sensors.mocap_rate_hz > 0:
        from sim.mocap import MocapStream

        mocap = MocapStream(plant, ("mem", 0), sock=MemorySocket(mocap_end))
        hooks.append(mocap)
    if tap.enabled:
        hooks.append(TruthRecorder(tap, run.record_rate_hz))
    gate = CompanionGate(None, sock=MemorySocket(clock_end))
    hooks.append(gate)  # last: a tick is recorded before the gate ends the run
    bridge = Px4Bridge(plant, pacer, timeout_s=run.lockstep_timeout_s, hooks=tuple(hooks))
    bridge.attach(MemorySocket(conn_end))
    try:
        on_start(time.monotonic())  # the harness's start-up figure, not the plant's clock
        bridge.run(run.duration_for("sim"))
        tap.log(plant.time_us, "plant/end_s", plant.time_us * 1e-6)
        print(f"udt-sim: done at sim time {plant.time_us * 1e-6:.3f} s", file=out)
        return EXIT_OK
    except CompanionEnded as exc:
        tap.log(exc.t_us, "plant/end_s", exc.t_us * 1e-6)
        print(f"udt-sim: {exc}; done at sim time {exc.t_us * 1e-6:.3f} s", file=out)
        return EXIT_OK
    except LockstepTimeoutError as exc:
        print(f"udt-sim: stopped: {exc}", file=out)
        return EXIT_TIMEOUT
    except AutopilotGoneError as exc:
        print(f"udt-sim: stopped: {exc}", file=out)
        return EXIT_GONE
    except BridgeError as exc:
        print(f"udt-sim: stopped: {exc}", file=out)
        return EXIT_ERROR
    finally:
        print(f"udt-sim: link: {bridge.summary()}", file=out)
        print(f"udt-sim: companion gate: {gate.summary()}", file=out)
        tap.close()
        plant.close()
