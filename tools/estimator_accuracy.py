#!/usr/bin/env python3
"""The simulated autopilot's estimator against the plant's truth, from a run folder (issue 4).

    .venv/bin/python tools/estimator_accuracy.py runs/demo [--json]

Attitude error is the angle of R_est^T R_true; position error the distance of the estimated
from the true position. Both come from the record files: the autopilot's estimate
(`autopilot/est/*`) and the plant's truth (`plant/truth/*`), matched by sim time. Reported per
flight regime, chosen by the companion's mission phase: hover (TAKEOFF .. APPROACH, free flight)
and contact (INTERACT + HOLD).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from firmware_interface.frames import quat_to_rot
from firmware_interface.tap import read_records

FREE = ("TAKEOFF", "SET_JOINT", "GOTO_APPROACH", "APPROACH")
CONTACT = ("INTERACT", "HOLD")


def accuracy(run_dir: Path) -> dict[str, dict[str, float]]:
    plant = {}
    for r in read_records(run_dir / "plant.jsonl"):
        if r["p"] in ("plant/truth/pos_w", "plant/truth/quat_w_b"):
            plant.setdefault(r["t"], {})[r["p"]] = r["v"]
    est = {}
    for r in read_records(run_dir / "autopilot.jsonl"):
        if r["p"] in ("autopilot/est/pos_w", "autopilot/est/quat_w_b"):
            est.setdefault(r["t"], {})[r["p"]] = r["v"]
    phases = [
        (r["t"], r["s"])
        for r in read_records(run_dir / "companion.jsonl")
        if r["p"] == "companion/phase"
    ]

    def phase_at(t: int) -> str:
        name = "NONE"
        for t0, p in phases:
            if t0 <= t:
                name = p
            else:
                break
        return name

    times = np.array(sorted(t for t, v in plant.items() if len(v) == 2), dtype=np.int64)

    def truth_near(t: int) -> dict | None:
        """The truth sample nearest in sim time, within one 4 ms sensor tick."""
        if times.size == 0:
            return None
        i = int(np.clip(np.searchsorted(times, t), 1, times.size - 1))
        j = i if abs(times[i] - t) < abs(times[i - 1] - t) else i - 1
        return plant[int(times[j])] if abs(int(times[j]) - t) <= 4000 else None

    out: dict[str, dict[str, float]] = {}
    for regime, names in (("hover", FREE), ("contact", CONTACT)):
        att, pos = [], []
        for t, e in est.items():
            tr = truth_near(t)
            if tr is None or len(e) < 2 or len(tr) < 2 or phase_at(t) not in names:
                continue
            R = quat_to_rot(e["autopilot/est/quat_w_b"]).T @ quat_to_rot(tr["plant/truth/quat_w_b"])
            att.append(math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))))
            pos.append(
                float(
                    np.linalg.norm(np.subtract(e["autopilot/est/pos_w"], tr["plant/truth/pos_w"]))
                )
            )
        if att:
            out[regime] = {
                "samples": len(att),
                "attitude_rms_deg": float(np.sqrt(np.mean(np.square(att)))),
                "attitude_max_deg": float(np.max(att)),
                "position_rms_m": float(np.sqrt(np.mean(np.square(pos)))),
                "position_max_m": float(np.max(pos)),
            }
    return out


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", type=Path)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    res = accuracy(a.run_dir)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for regime, d in res.items():
            print(
                f"{regime:<8} attitude RMS {d['attitude_rms_deg']:.3f} deg (max {d['attitude_max_deg']:.3f}), position RMS {d['position_rms_m']:.3f} m (max {d['position_max_m']:.3f}), {d['samples']} samples"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
