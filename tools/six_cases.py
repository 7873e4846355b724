#!/usr/bin/env python3
"""Run the paper's six cases (and optional extra poses) in closed loop and print the README table.

    .venv/bin/python tools/six_cases.py [--out runs/six] [--extra 45:12 --extra=-75:-20] [--json]
    .venv/bin/python tools/six_cases.py --autopilot px4 ardupilot [--speed 4]   # real firmware

Each case is one `udt-sitl run` (full lockstep with the simulated autopilot and with PX4;
ArduPilot paced at --speed, it needs the wall clock); the table compares the true
steady-state contact force and thrust with the model (Table I) and lists settle time, slide
and observer error, and whether the run met its autopilot's bounds (udt_sitl.harness.summary.BOUNDS).
Real firmware needs PX4_SITL_BIN / ARDUPILOT_SITL_BIN (README).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import bound_failures

COLUMNS = (
    ("autopilot", "autopilot", "{}"),
    ("case", "case", "{}"),
    ("beta_deg", "beta (deg)", "{:.0f}"),
    ("roll_deg_desired", "phi_d (deg)", "{:.1f}"),
    ("force_desired_n", "f_E^d (N)", "{:.4f}"),
    ("force_true_ss_n", "f_E true (N)", "{:.4f}"),
    ("force_err_pct", "err (%)", "{:+.2f}"),
    ("thrust_desired_n", "T^d (N)", "{:.4f}"),
    ("thrust_ss_n", "T (N)", "{:.4f}"),
    ("thrust_err_pct", "err (%)", "{:+.2f}"),
    ("settle_time_s", "settle (s)", "{:.2f}"),
    ("slide_m", "slide (mm)", "{:.1f}"),
    ("observer_rms_n", "obs RMS (N)", "{:.3f}"),
    ("sim_time_s", "sim (s)", "{:.0f}"),
    ("bounds_ok", "bounds", "{}"),
)


def row(summary: dict) -> dict:
    r = dict(summary)
    f, fd = r.get("force_true_ss_n"), r["force_desired_n"]
    t, td = r.get("thrust_ss_n"), r["thrust_desired_n"]
    r["force_err_pct"] = None if f is None else 100 * (f - fd) / fd
    r["thrust_err_pct"] = None if t is None else 100 * (t - td) / td
    if r.get("slide_m") is not None:
        r["slide_m"] = 1000 * r["slide_m"]
    return r


def markdown(rows: list[dict]) -> str:
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "---|" * len(COLUMNS)
    lines = [head, sep]
    for r in rows:
        cells = []
        for key, _, fmt in COLUMNS:
            v = r.get(key)
            cells.append("-" if v is None else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="runs/six")
    p.add_argument("--cases", type=int, nargs="*", default=[1, 2, 3, 4, 5, 6])
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        help="an extra pose BETA:ROLL (deg) on case 3's scenario; repeat it; negative: --extra=-75:-20",
    )
    p.add_argument(
        "--autopilot",
        nargs="+",
        choices=("sim", "px4", "ardupilot"),
        default=["sim"],
        help="one table for each in turn (default: the simulated autopilot)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=4.0,
        help="real-time factor of ArduPilot runs (--speedup; default 4)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    jobs = [(f"case{n}", load_case(n)) for n in args.cases]
    for spec in args.extra:
        b, r = (float(x) for x in spec.split(":"))
        jobs.append((f"beta{b:g}_roll{r:g}", apply_overrides(load_case(3), beta_deg=b, roll_deg=r)))
    for ap in args.autopilot:
        for name, s in jobs:
            print(f"running {ap} {name} ...", file=sys.stderr, flush=True)
            if ap == "sim":
                res = run(s, Path(args.out) / name, record=False)
            else:
                # real firmware: boot, EKF alignment and (ArduPilot) GPS lock come first
                s = apply_overrides(s, duration_s=max(s.run.duration_for(ap), 150.0))
                res = run(
                    s,
                    Path(args.out) / ap / name,
                    autopilot=ap,
                    realtime=ap == "ardupilot",
                    speed=args.speed,
                    record=False,
                )
            r = row(res.summary)
            r["case"] = s.case if s.case is not None else name
            r["autopilot"] = ap
            misses = bound_failures(res.summary, ap)
            r["bounds_ok"] = not misses
            if misses:
                print(f"  {ap} {name}: {'; '.join(misses)}", file=sys.stderr, flush=True)
            rows.append(r)
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
    else:
        print(markdown(rows))
    return 0 if all(r["bounds_ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
