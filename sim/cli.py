"""``udt-sim``: the plant as a simulator server for PX4 / the simulated autopilot or ArduPilot.

    udt-sim --autopilot px4|ardupilot [--port P] [--case N | --scenario FILE]
            [--lockstep | --speed X] [--pipeline] [--duration S] [--gui] [--seed K]
            [--record-to FILE]

Prints exactly one ``udt-sim: listening on tcp:HOST:PORT (px4)`` (or ``udp:...(ardupilot)``)
line once it listens, then one status line per sim second. Pacing: real time times ``--speed``
(default ``run.speed``, 1) unless ``--lockstep`` (unpaced: step as soon as the autopilot
answers). ``--pipeline`` (px4 only) steps each period with the answer to the sample before
the last one, the physics running while the autopilot computes (one sensor period of actuator
latency; only for an autopilot that answers every HIL_SENSOR, i.e. udt-autopilot). Exit codes: 0 at ``--duration``, 2 bad arguments or scenario values, 3 lockstep
timeout, 4 autopilot gone, 1 anything else (PROTOCOLS.md sections 1 and 3).
"""

from __future__ import annotations

import argparse
import signal
import sys
import traceback

import numpy as np

from firmware_interface.mavlink import LinkConfigError, udp_peer
from firmware_interface.scenario import Scenario, ScenarioError, resolve
from firmware_interface.tap import Tap

__all__ = ["main"]

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_TIMEOUT = 3
EXIT_GONE = 4


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="udt-sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), required=True)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback)")
    p.add_argument("--port", type=int, default=None, help="listen port (0 = a free port)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--case", type=int, default=None, help="paper case 1..6 (default 3)")
    src.add_argument("--scenario", default=None, help="scenario TOML file")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--lockstep", action="store_true", help="unpaced: step on every answer")
    pace.add_argument("--speed", type=float, default=None, help="real-time speed factor")
    p.add_argument(
        "--pipeline",
        action="store_true",
        help="pipelined lockstep (px4): one sensor period of actuator latency; udt-autopilot only",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="sim seconds (run.duration_s; unset: 90 for px4, 150 for ardupilot)",
    )
    p.add_argument("--gui", action="store_true", help="PyBullet GUI")
    p.add_argument("--seed", type=int, default=None, help="random seed (run.seed)")
    p.add_argument("--record-to", default=None, help="write plant/truth records (JSON lines)")
    p.add_argument(
        "--companion-gate",
        type=int,
        default=None,
        metavar="PORT",
        help="lockstep with a companion outside the firmware's loop: listen on this UDP port "
        "for its clock (udt-offboard --clock-to) and stay within two control periods of it; "
        "end one second of sim time after the companion ended",
    )
    p.add_argument(
        "--companion-clock",
        type=int,
        default=None,
        metavar="PORT",
        help="listen on this UDP port for the companion's clock (udt-offboard --clock-to) "
        "without gating: end one second of sim time after the companion ended",
    )
    p.add_argument(
        "--mocap-to",
        default=None,
        metavar="HOST:PORT",
        help="send the motion-capture pose (sensors.mocap_rate_hz) as ODOMETRY datagrams here, "
        "the companion's mocap port",
    )
    return p


def _scenario(args: argparse.Namespace) -> Scenario:
    s = resolve(args.case, args.scenario)
    over: dict[str, object] = {}
    if args.seed is not None:
        over["run.seed"] = args.seed
    if args.duration is not None:
        over["run.duration_s"] = args.duration
    if args.speed is not None:
        over["run.speed"] = args.speed
    return s.override(over) if over else s


def _terminated(signum: int, frame: object) -> None:
    # SIGTERM (the launcher's stop): leave through the finally blocks, which close the records
    # and print the link counters
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)
    try:
        scenario = _scenario(args)
    except ScenarioError as exc:
        print(f"udt-sim: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    mocap_to = None
    if args.mocap_to is not None:
        try:
            mocap_to = udp_peer(args.mocap_to)
        except LinkConfigError as exc:
            print(f"udt-sim: --mocap-to: {exc}", file=sys.stderr, flush=True)
            return EXIT_USAGE
    # imported here so --help and scenario errors do not pay for PyBullet
    from sim.bridge import (
        ArduPilotBridge,
        AutopilotGoneError,
        BridgeError,
        LockstepTimeoutError,
        Px4Bridge,
        Px4Listener,
        StatusPrinter,
        TruthRecorder,
    )
    from sim.pacing import Pacer
    from sim.plant import Plant, PlantError

    run = scenario.run
    pacer = Pacer(None if args.lockstep else run.speed)
    try:
        plant = Plant(
            scenario, np.random.default_rng(run.seed), gui=args.gui or scenario.physics.gui
        )
    except ScenarioError as exc:
        print(f"udt-sim: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    except PlantError as exc:  # e.g. --gui without a display
        print(f"udt-sim: {exc}", file=sys.stderr, flush=True)
        return EXIT_ERROR
    tap = Tap(args.record_to, source="plant")
    hooks: list = [StatusPrinter(pacer)]
    mocap = None
    if mocap_to is not None and scenario.sensors.mocap_rate_hz > 0:
        from sim.mocap import MocapStream

        mocap = MocapStream(plant, mocap_to)
        hooks.append(mocap)
    if tap.enabled:
        hooks.append(TruthRecorder(tap, run.record_rate_hz))
    from sim.companion_gate import CompanionEnded, CompanionGate

    gate = None
    clock_port = args.companion_gate if args.companion_gate is not None else args.companion_clock
    if clock_port is not None:
        # last: a tick is recorded before the gate holds the plant or ends the run
        gate = CompanionGate(
            round(2e6 / scenario.companion.control_rate_hz)
            if args.companion_gate is not None
            else None,
            host=args.host,
            port=clock_port,
        )
        hooks.append(gate)
    bridge: Px4Bridge | ArduPilotBridge | None = None
    try:
        if args.autopilot == "px4":
            port = run.sim_port if args.port is None else args.port
            bridge = Px4Bridge(
                plant,
                pacer,
                timeout_s=run.lockstep_timeout_s,
                hooks=tuple(hooks),
                pipeline=args.pipeline,
            )
            listener = Px4Listener(args.host, port)
            print(f"udt-sim: listening on tcp:{args.host}:{listener.port} (px4)", flush=True)
            try:
                bridge.attach(listener.accept(run.lockstep_timeout_s))
            finally:
                listener.close()  # one autopilot: no one else may connect
        else:
            port = run.json_port if args.port is None else args.port

            def on_reset() -> None:
                for h in hooks:
                    reset = getattr(h, "reset", None)
                    if reset is not None:
                        reset()

            bridge = ArduPilotBridge(
                plant,
                pacer,
                host=args.host,
                port=port,
                timeout_s=run.lockstep_timeout_s,
                hooks=tuple(hooks),
                on_reset=on_reset,
            )
            port = bridge.listen()
            print(f"udt-sim: listening on udp:{args.host}:{port} (ardupilot)", flush=True)
        bridge.run(run.duration_for(args.autopilot))
        tap.log(plant.time_us, "plant/end_s", plant.time_us * 1e-6)  # the run's sim time
        print(f"udt-sim: done at sim time {plant.time_us * 1e-6:.3f} s", flush=True)
        return EXIT_OK
    except CompanionEnded as exc:
        tap.log(exc.t_us, "plant/end_s", exc.t_us * 1e-6)
        print(f"udt-sim: {exc}; done at sim time {exc.t_us * 1e-6:.3f} s", flush=True)
        return EXIT_OK
    except LockstepTimeoutError as exc:
        print(f"udt-sim: stopped: {exc}", file=sys.stderr, flush=True)
        return EXIT_TIMEOUT
    except AutopilotGoneError as exc:
        print(f"udt-sim: stopped: {exc}", file=sys.stderr, flush=True)
        return EXIT_GONE
    except (BridgeError, OSError) as exc:
        print(f"udt-sim: stopped: {exc}", file=sys.stderr, flush=True)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("udt-sim: interrupted", file=sys.stderr, flush=True)
        return EXIT_ERROR
    except Exception as exc:  # a bug or an unstable simulation: say where, exit non-zero
        traceback.print_exc()
        print(
            f"udt-sim: stopped: internal error at sim time {plant.time_us} us: {exc!r}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_ERROR
    finally:
        if bridge is not None:
            print(f"udt-sim: link: {bridge.summary()}", file=sys.stderr, flush=True)
            bridge.close()
        if gate is not None:
            print(f"udt-sim: companion gate: {gate.summary()}", file=sys.stderr, flush=True)
            gate.close()
        if mocap is not None:
            print(
                f"udt-sim: mocap: sent={mocap.sent} unreachable={mocap.send_errors}",
                file=sys.stderr,
                flush=True,
            )
            mocap.close()
        tap.close()
        plant.close()


if __name__ == "__main__":
    sys.exit(main())
