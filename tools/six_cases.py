#!/usr/bin/env python3
"""Run the paper's six cases (and optional extra poses) in closed loop and print the README table.

    .venv/bin/python tools/six_cases.py [--out runs/six] [--extra 45:12 --extra=-75:-20] [--json]

Each case is one full-lockstep `udt-sitl run`; the table compares the true steady-state contact
force and thrust with the model (Table I) and lists settle time, slide and observer error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_interface.scenario import load_case
from udt_sitl.launcher import apply_overrides, run

COLUMNS = (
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
    ("mission_ok", "ok", "{}"),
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
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    jobs = [(f"case{n}", load_case(n)) for n in args.cases]
    for spec in args.extra:
        b, r = (float(x) for x in spec.split(":"))
        jobs.append((f"beta{b:g}_roll{r:g}", apply_overrides(load_case(3), beta_deg=b, roll_deg=r)))
    for name, s in jobs:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        res = run(s, Path(args.out) / name)
        r = row(res.summary)
        r["case"] = s.case if s.case is not None else name
        rows.append(r)
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
    else:
        print(markdown(rows))
    return 0 if all(r["mission_ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
