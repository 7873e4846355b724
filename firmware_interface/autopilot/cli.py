"""``udt-autopilot``: the simulated PX4-flavoured autopilot (issue 4; docs/INTERFACES.md).

udt-autopilot --sim tcp:127.0.0.1:4560 --offboard udpout:127.0.0.1:14540
              [--gcs udpout:127.0.0.1:14550] [--case N | --scenario FILE]
              [--signing-key FILE] [--lockstep-companion] [--record-to FILE]
"""

from __future__ import annotations

import argparse
import signal
import sys

from firmware_interface.autopilot.app import Autopilot, make_signing
from firmware_interface.autopilot.loop import serve
from firmware_interface.autopilot.offboard_api import COMPID, SYSID
from firmware_interface.autopilot.sim_side import SimConnectError, SimConnection
from firmware_interface.mavlink import Link, LinkError
from firmware_interface.scenario import ScenarioError, resolve
from firmware_interface.signing import SigningError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="udt-autopilot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim", default="tcp:127.0.0.1:4560", help="plant's PX4 simulator TCP server")
    ap.add_argument("--offboard", default="udpout:127.0.0.1:14540", help="onboard API link")
    ap.add_argument("--gcs", default=None, help="GCS link, e.g. udpout:127.0.0.1:14550")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--case", type=int, default=None, help="paper case 1..6 (default 3)")
    g.add_argument("--scenario", default=None, help="scenario TOML file")
    ap.add_argument("--signing-key", default=None, help="32-byte MAVLink 2 signing key file")
    ap.add_argument(
        "--lockstep-companion",
        action="store_true",
        help="wait for the companion's setpoint after each HIGHRES_IMU (deterministic runs)",
    )
    ap.add_argument("--record-to", default=None, help="write autopilot/* records (JSON lines)")
    ap.add_argument("--connect-timeout", type=float, default=60.0, help="s to wait for the plant")
    return ap


def _terminated(signum: int, frame: object) -> None:
    # SIGTERM (the launcher's stop): leave through the finally blocks, which write the last
    # link counters and close the records
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)
    try:
        sc = resolve(args.case, args.scenario)
        off = Link(
            args.offboard,
            source_system=SYSID,
            source_component=COMPID,
            signing=make_signing(args.signing_key, 0),
            name="offboard",
        )
        links = [(off, "offboard", False)]
        if args.gcs:
            gcs = Link(
                args.gcs,
                source_system=SYSID,
                source_component=COMPID,
                signing=make_signing(args.signing_key, 1),
                name="gcs",
            )
            links.append((gcs, "gcs", True))
    except (ScenarioError, LinkError, SigningError, OSError) as exc:
        print(f"udt-autopilot: {exc}", file=sys.stderr)
        return 2
    pilot = Autopilot(sc, lockstep_companion=args.lockstep_companion, record_to=args.record_to)
    for link, name, is_gcs in links:
        pilot.attach(link, name, gcs=is_gcs)
    if pilot.lockstep_companion:
        pilot.rendezvous()
    sim = SimConnection(args.sim)
    try:
        sim.connect(args.connect_timeout)
    except SimConnectError as exc:
        print(f"udt-autopilot: {exc}", file=sys.stderr)
        pilot.close()
        return 1
    # each link with the local address it sends from (and where a stranger's frames would land)
    where = ", ".join(
        f"{name} on {link.url} (local {':'.join(map(str, link.local_address))})"
        for link, name, _ in links
    )
    print(
        f"udt-autopilot: connected to the simulator on {args.sim}; {where}"
        + (" (signed)" if args.signing_key else ""),
        flush=True,
    )
    try:
        return serve(pilot, sim)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
