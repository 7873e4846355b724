#!/usr/bin/env python3
"""The highest speed at which real firmware still flies the mission within its bounds (issue 12).

    .venv/bin/python tools/bench_firmware_speed.py [--autopilot px4 ardupilot] [--cases 3 5]
        [--speeds 1 2 4 8 12 16 24 32] [--out runs/speed] [--json]

For each autopilot and each speed in turn (ascending), every case runs paced on the wall clock
(`udt-sitl run --realtime --speed X`: PX4_SIM_SPEED_FACTOR for PX4, `--speedup` for
ArduPilot; the companion on the autopilot's clock) and is held to udt_sitl.harness.summary.BOUNDS. A
speed counts when every case meets them; the highest such speed below the first failing one is
reported, with the rate the machine reached (the slowest case's rtf_running). The search stops
where a case ran under 80 % of the speed asked: beyond it the machine gives no more. PX4 also runs once in full lockstep (unpaced), the way the launcher runs it without
--realtime: its figure is the rate the machine reached, not a speed asked for.

A benchmark, not a test: the figures belong to the machine and its load (docs/PERFORMANCE.md
and docs/REAL_FIRMWARE.md give them with the machine). Needs PX4_SITL_BIN / ARDUPILOT_SITL_BIN.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import bound_failures

ENV = {"px4": "PX4_SITL_BIN", "ardupilot": "ARDUPILOT_SITL_BIN"}
#: sim time a run may take (boot, ArduPilot's ~40 s GPS / EKF3 start-up, the mission)
DURATION_S = 150.0
#: a speed is beyond the machine when a case ran at less than this fraction of it
SATURATED = 0.8


def one(autopilot: str, case: int, speed: float | None, out: Path) -> dict:
    s = apply_overrides(load_case(case), duration_s=DURATION_S)
    tag = "lockstep" if speed is None else f"x{speed:g}"
    res = run(
        s,
        out / f"{autopilot}_{tag}_case{case}",
        autopilot=autopilot,
        realtime=speed is not None,
        speed=speed or 1.0,
        record=False,
        wall_timeout_s=900.0,
    )
    sm = res.summary
    fails = bound_failures(sm, autopilot)
    return {
        "autopilot": autopilot,
        "case": case,
        "speed": speed,
        "ok": not fails,
        "failures": fails,
        "settle_time_s": sm.get("settle_time_s"),
        "rtf": sm.get("rtf"),
        "rtf_running": sm.get("rtf_running"),
        "wall_time_s": sm.get("wall_time_s"),
    }


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--autopilot", nargs="+", choices=sorted(ENV), default=["px4", "ardupilot"])
    p.add_argument("--cases", type=int, nargs="+", default=[3, 5])
    p.add_argument("--speeds", type=float, nargs="+", default=[1, 2, 4, 8, 12, 16, 24, 32])
    p.add_argument("--out", default="runs/speed")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    out = Path(a.out)
    rows: list[dict] = []
    best: dict[str, float | None] = {}
    reached: dict[str, float] = {}
    for ap in a.autopilot:
        if not os.environ.get(ENV[ap]):
            print(f"bench_firmware_speed: {ENV[ap]} not set, {ap} skipped", file=sys.stderr)
            continue
        best[ap] = None
        if ap == "px4":
            for c in a.cases:
                rows.append(one(ap, c, None, out))
                print(_line(rows[-1]), file=sys.stderr)
        for x in sorted(a.speeds):
            runs = []
            for c in a.cases:
                runs.append(one(ap, c, x, out))
                print(_line(runs[-1]), file=sys.stderr)
            rows += runs
            if not all(r["ok"] for r in runs):
                break
            best[ap] = x
            got = min(r["rtf_running"] or 0.0 for r in runs)
            reached[ap] = max(reached.get(ap, 0.0), got)
            if got < SATURATED * x:
                break  # the machine gives no more: a higher speed asked is the same run
    if a.json:
        print(json.dumps({"best_speed": best, "reached_rtf": reached, "runs": rows}, default=str))
    else:
        print(
            "| autopilot | case | speed asked | bounds | settle (s) | rtf running | rtf start to end |"
        )
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            sp = "lockstep" if r["speed"] is None else f"{r['speed']:g}x"
            print(
                f"| {r['autopilot']} | {r['case']} | {sp} | {'ok' if r['ok'] else '; '.join(r['failures'])} "
                f"| {_f(r['settle_time_s'])} | {_f(r['rtf_running'])} | {_f(r['rtf'])} |"
            )
        for ap, x in best.items():
            print(
                f"{ap}: highest speed asked within the bounds: {'none' if x is None else f'{x:g}x'}"
                f", reached {reached.get(ap, 0.0):.1f}x real time (the slowest case's rtf_running)"
            )
    return 0


def _f(v: float | None) -> str:
    return "-" if v is None or v != v else f"{v:.2f}"


def _line(r: dict) -> str:
    sp = "lockstep" if r["speed"] is None else f"{r['speed']:g}x"
    return (
        f"{r['autopilot']} case {r['case']} {sp}: {'ok' if r['ok'] else r['failures']}, "
        f"settle {_f(r['settle_time_s'])} s, rtf running {_f(r['rtf_running'])}"
    )


if __name__ == "__main__":
    sys.exit(main())
