#!/usr/bin/env python3
"""Random feasible poses in closed loop against issue 6's bounds (beyond the paper's table).

    .venv/bin/python tools/pose_sweep.py [--seed 7] [--n 14] [--out runs/sweep] [--json]

Draws |beta| in [15, 90] deg of either sign, then either a roll phi_d in [3, 25] deg (sign of
beta) or a force f_E^d in [1, 6] N, and a run seed, all from one seeded generator; poses the
model refuses (singular, infeasible, over the thrust limit) are drawn again. Each pose is one
full-lockstep `udt-sitl run` on case 3's vehicle; each line gives the force and thrust errors,
settle time, slide and whether every bound holds (force 2 %, thrust 3 %, settle 3 s, no lost
contact, slide 2 cm). Exit status 1 if any pose misses a bound.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from firmware_interface.scenario import ScenarioError, load_case
from udt_sitl.companion.mission import MissionPlanError, plan_mission
from udt_sitl.companion.model import ModelError
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import desired_pose, json_safe


def draw(rng: np.random.Generator) -> dict[str, Any]:
    beta = float(rng.choice([-1.0, 1.0]) * rng.uniform(15.0, 90.0))
    kw: dict[str, Any] = {"beta_deg": round(beta, 1), "seed": int(rng.integers(1, 100))}
    if rng.random() < 0.5:
        kw["roll_deg"] = round(math.copysign(float(rng.uniform(3.0, 25.0)), beta), 1)
    else:
        kw["force_n"] = round(float(rng.uniform(1.0, 6.0)), 2)
    return kw


def check(sm: dict[str, Any]) -> tuple[bool, float, float]:
    fd, td = sm["force_desired_n"], sm["thrust_desired_n"]
    ft, tt = sm["force_true_ss_n"], sm["thrust_ss_n"]
    fe = 100.0 * (ft / fd - 1.0) if ft is not None else math.nan
    te = 100.0 * (tt / td - 1.0) if tt is not None else math.nan
    ok = (
        bool(sm["mission_ok"])
        and abs(fe) <= 2.0
        and abs(te) <= 3.0
        and sm["settle_time_s"] is not None
        and sm["settle_time_s"] <= 3.0
        and sm["contact_lost"] is False
        and sm["slide_m"] is not None
        and sm["slide_m"] <= 0.02
    )
    return ok, fe, te


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seed", type=int, default=7, help="seed of the pose generator")
    p.add_argument("--n", type=int, default=14, help="number of poses")
    p.add_argument("--out", default="runs/sweep")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)
    rows: list[dict[str, Any]] = []
    while len(rows) < a.n:
        kw = draw(rng)
        try:
            s = apply_overrides(load_case(3), **kw)
            desired_pose(s)
            plan_mission(s)
        except (ModelError, ScenarioError, MissionPlanError):
            continue  # refused before flight, as udt-sitl run would: draw again
        sm = run(s, Path(a.out) / str(len(rows) + 1), record=False).summary
        ok, fe, te = check(sm)
        row = {**kw, "force_desired_n": sm["force_desired_n"], "force_err_pct": fe}
        row |= {"thrust_err_pct": te, "settle_time_s": sm["settle_time_s"]}
        row |= {"slide_m": sm["slide_m"], "mission_ok": sm["mission_ok"], "ok": ok}
        rows.append(row)
        if not a.json:
            print(
                f"{kw} f_E^d {sm['force_desired_n']:.3f} N: force {fe:+.2f} %, thrust "
                f"{te:+.2f} %, settle {sm['settle_time_s']}, slide {sm['slide_m']}, "
                f"mission {sm['mission_ok']} -> {'ok' if ok else 'MISSES A BOUND'}",
                flush=True,
            )
    if a.json:
        print(json.dumps(json_safe(rows), indent=2))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
