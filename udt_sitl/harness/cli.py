"""The ``udt-sitl`` command line: the force model, the force-profile figure, and whole runs.

    udt-sitl model --table [--json]
    udt-sitl model --beta-deg B (--force-n F | --roll-deg P) [--json]
    udt-sitl profiles --out FILE.png
    udt-sitl run (--case N | --scenario FILE) [...]          (see ``udt-sitl run --help``)
    udt-sitl sweep SPEC.toml [--out DIR] [...]                (see ``udt-sitl sweep --help``)
    udt-sitl sweep-report DIR
    udt-sitl demo                                              (what ``make demo`` runs)

Exit status 2 with one line on stderr for a request the model refuses or a bad scenario value.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence

from firmware_interface.scenario import ScenarioError, load_case
from udt_sitl.companion import model
from udt_sitl.harness.paper_table import print_table, table_rows

#: the keys of ``udt-sitl model --beta-deg``'s output, in the order printed
_MODEL_KEYS = (
    "beta_deg",
    "roll_deg",
    "alpha_deg",
    "force_n",
    "thrust_n",
    "force_z_n",
    "singularity_margin_deg",
    "dforce_droll_n_per_deg",
)


def cmd_model(args: argparse.Namespace) -> int:
    if args.table:
        rows = table_rows()
        if args.json:
            print(json.dumps(rows))
        else:
            print_table(rows)
        return 0
    if args.beta_deg is None or (args.force_n is None) == (args.roll_deg is None):
        print(
            "udt-sitl model: give --table, or --beta-deg with one of --force-n / --roll-deg",
            file=sys.stderr,
        )
        return 2
    s = load_case(3)
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    t_max = s.vehicle.thrust_max_n
    beta = math.radians(args.beta_deg)
    if args.force_n is not None:
        pose = model.pose_for_force(beta, args.force_n, g_t, t_max)
    else:
        pose = model.pose_for_roll(beta, math.radians(args.roll_deg), g_t, t_max)
    d = pose.as_dict_deg()
    # the inputs as given, not back from radians (-60 would print as -59.99999999999999)
    d["beta_deg"] = float(args.beta_deg)
    given = "force_n" if args.force_n is not None else "roll_deg"
    d[given] = float(getattr(args, given))
    out = {k: d[k] for k in _MODEL_KEYS}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>24} {v:.4f}")
    return 0


def cmd_profiles(args: argparse.Namespace) -> int:
    from udt_sitl.harness.profiles import draw_profiles

    s = load_case(3)
    draw_profiles(args.out, s.mass_total_kg * s.world.gravity_m_s2, s.vehicle.thrust_max_n)
    print(f"udt-sitl: wrote {args.out}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from udt_sitl.harness.launcher import run_from_args

    return run_from_args(args)


def cmd_sweep(args: argparse.Namespace) -> int:
    from udt_sitl.harness.sweep import sweep_from_args

    return sweep_from_args(args)


def cmd_sweep_report(args: argparse.Namespace) -> int:
    from udt_sitl.harness.sweep_report import report_from_args

    return report_from_args(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from udt_sitl.harness.launcher import demo

    return demo(args.out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="udt-sitl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("model", help="the static-equilibrium force model (paper Sec. III)")
    m.add_argument(
        "--table", action="store_true", help="print the paper's Table I for the six cases"
    )
    m.add_argument("--beta-deg", type=float, help="surface angle beta (deg), sign kept (k_s)")
    g = m.add_mutually_exclusive_group()
    g.add_argument(
        "--force-n", type=float, help="desired contact force f_E^d (N): gives roll and joint angle"
    )
    g.add_argument(
        "--roll-deg", type=float, help="roll phi (deg): gives the force (forward direction)"
    )
    m.add_argument("--json", action="store_true", help="JSON instead of text")
    m.set_defaults(func=cmd_model)

    pr = sub.add_parser("profiles", help="draw the paper's force-profile figure")
    pr.add_argument("--out", required=True, help="output PNG file")
    pr.set_defaults(func=cmd_profiles)

    from udt_sitl.harness.launcher import add_run_arguments

    r = sub.add_parser("run", help="plant + autopilot + companion on loopback for one scenario")
    add_run_arguments(r)
    r.set_defaults(func=cmd_run)

    from udt_sitl.harness.sweep_args import add_report_arguments, add_sweep_arguments

    sw = sub.add_parser("sweep", help="many runs of one scenario over axes (README Sweeps)")
    add_sweep_arguments(sw)
    sw.set_defaults(func=cmd_sweep)
    sr = sub.add_parser("sweep-report", help="PNGs and report.md of a sweep folder")
    add_report_arguments(sr)
    sr.set_defaults(func=cmd_sweep_report)

    d = sub.add_parser("demo", help="the main job (make demo)")
    d.add_argument("--out", default="runs/demo", help="run folder")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from udt_sitl.companion.mission import MissionPlanError
    from udt_sitl.harness.launcher import LaunchError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (model.ModelError, ScenarioError, LaunchError, MissionPlanError) as exc:
        print(f"udt-sitl: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
