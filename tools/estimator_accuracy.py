#!/usr/bin/env python3
"""An autopilot's estimator against the plant's truth, from a run folder (issues 4 and 12).

    .venv/bin/python tools/estimator_accuracy.py runs/demo [--json]

The simulated autopilot (``autopilot.jsonl`` in the folder): attitude error is the angle of
R_est^T R_true, position error the distance of the estimated from the true position, both from
the record files (``autopilot/est/*`` against ``plant/truth/*``) matched by sim time, per flight
regime chosen by the companion's mission phase: hover (TAKEOFF .. APPROACH, free flight) and
contact (INTERACT + HOLD).

A real firmware (``px4/log/*/*.ulg`` or ``ardupilot/logs/*.BIN`` in the folder): the firmware's
own log, in one geodetic frame with the truth. PX4: ``vehicle_local_position`` x, y, z about its
origin ref_lat / ref_lon / ref_alt (PX4's map projection, radius 6371 km); ArduPilot: ``XKF1``
PN, PE, PD of the primary core about the EKF origin ``ORGN`` (type 0). Both become lat / lon /
alt and then NED about the scenario's home (world.home_lat_deg / home_lon_deg / home_alt_m), the
frame of ``plant/truth/pos_w``. The firmware's clock is checked against the plant's sim time (the
vertical velocity of the climb, the offset that fits best within +-0.5 s) and aligned when the
fit finds more than 50 ms (below that it is the estimator's own lag). Reported
per regime: ground (before TAKEOFF, once the estimator has converged: PX4 10 s after its origin
was set; ArduPilot logs from arming, which its EKF pre-arm checks allow only once converged) and
hover (TAKEOFF and SET_JOINT while the true speed is under 0.25 m/s): the 95th percentile of
|dz| and of the horizontal distance, the mean error, and the raw offset of the local frame
(LOCAL_POSITION_NED read as if its origin were home, what a user comparing it with pos_w sees).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_interface import frames
from firmware_interface.frames import quat_to_rot
from firmware_interface.scenario import load_scenario
from firmware_interface.tap import read_records

FREE = ("TAKEOFF", "SET_JOINT", "GOTO_APPROACH", "APPROACH")
CONTACT = ("INTERACT", "HOLD")


def accuracy(run_dir: Path) -> dict[str, dict[str, float]]:
    plant: dict[int, dict[str, Any]] = {}
    for r in read_records(run_dir / "plant.jsonl"):
        if r["p"] in ("plant/truth/pos_w", "plant/truth/quat_w_b"):
            plant.setdefault(r["t"], {})[r["p"]] = r["v"]
    est: dict[int, dict[str, Any]] = {}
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


# ---- real firmware: its own log against the truth in one geodetic frame ----------------------

GROUND_SETTLE_S = 10.0  # PX4: the estimator's convergence time after its origin was set
HOVER = ("TAKEOFF", "SET_JOINT")
HOVER_SPEED_M_S = 0.25  # hover: the true speed under this
CLOCK_SEARCH_US = 500_000
# Applied only above this: an estimator's own lag (a few ms) is part of its error, not a clock
# offset; PX4 in lockstep and ArduPilot's JSON backend both run on the plant's time stamps.
CLOCK_APPLY_US = 50_000


@dataclass
class FirmwareTrack:
    """A firmware's position estimate: NED about its origin and the origin itself."""

    firmware: str
    log: Path
    t_us: np.ndarray  # the firmware's clock
    local_ned: np.ndarray  # [n, 3] m about the origin (LOCAL_POSITION_NED)
    vel_d: np.ndarray  # [n] m/s, for the clock check
    origin: np.ndarray  # [n, 3] lat deg, lon deg, alt m AMSL of each sample's origin
    radius_m: float  # the sphere of the firmware's local projection
    converged_us: int  # from here on the estimate counts


def firmware_log(run_dir: Path) -> tuple[str, Path] | None:
    """(firmware, its log) of a real-firmware run folder, or None."""
    ulg = sorted(run_dir.glob("px4/log/*/*.ulg"))
    if ulg:
        return "px4", ulg[-1]
    binlogs = sorted(run_dir.glob("ardupilot/logs/*.BIN"))
    if binlogs:
        return "ardupilot", binlogs[-1]
    return None


def read_px4(log: Path) -> FirmwareTrack:
    from pyulog import ULog

    lp = ULog(str(log), ["vehicle_local_position"]).get_dataset("vehicle_local_position").data
    ok = (
        (lp["xy_valid"] == 1)
        & (lp["z_valid"] == 1)
        & (lp["xy_global"] == 1)
        & (lp["z_global"] == 1)
        & np.isfinite(lp["ref_lat"])
    )
    ref_t = lp["ref_timestamp"][ok]
    return FirmwareTrack(
        "px4",
        log,
        lp["timestamp"][ok].astype(np.int64),
        np.column_stack([lp["x"][ok], lp["y"][ok], lp["z"][ok]]).astype(float),
        lp["vz"][ok].astype(float),
        np.column_stack([lp["ref_lat"][ok], lp["ref_lon"][ok], lp["ref_alt"][ok]]).astype(float),
        frames.PX4_EARTH_RADIUS_M,
        int(ref_t.max()) + int(GROUND_SETTLE_S * 1e6) if ref_t.size else 0,
    )


def read_ardupilot(log: Path) -> FirmwareTrack:
    from pymavlink import DFReader

    df = DFReader.DFReader_binary(str(log), zero_time_base=True)
    origin: tuple[float, float, float] | None = None
    t, ned, vd, org = [], [], [], []
    while True:
        m = df.recv_match(type=["ORGN", "XKF1"])
        if m is None:
            break
        if m.get_type() == "ORGN":
            if m.Type == 0:  # the EKF origin (1 is home)
                origin = (m.Lat, m.Lng, m.Alt)
        elif m.C == 0 and origin is not None:  # the primary core
            t.append(m.TimeUS)
            ned.append((m.PN, m.PE, m.PD))
            vd.append(m.VD)
            org.append(origin)
    tt = np.array(t, dtype=np.int64)
    return FirmwareTrack(
        "ardupilot",
        log,
        tt,
        np.array(ned, dtype=float).reshape(-1, 3),
        np.array(vd, dtype=float),
        np.array(org, dtype=float).reshape(-1, 3),
        frames.EARTH_RADIUS_M,
        int(tt[0]) if tt.size else 0,
    )


def _truth(run_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t us, pos_w [n, 3], vel_w [n, 3]) of the plant's truth records."""
    pos, vel = {}, {}
    for r in read_records(run_dir / "plant.jsonl"):
        if r["p"] == "plant/truth/pos_w":
            pos[r["t"]] = r["v"]
        elif r["p"] == "plant/truth/vel_w":
            vel[r["t"]] = r["v"]
    t = np.array(sorted(k for k in pos if k in vel), dtype=np.int64)
    return t, np.array([pos[k] for k in t]), np.array([vel[k] for k in t])


def _phases(run_dir: Path) -> list[tuple[int, str]]:
    return [
        (r["t"], r["s"])
        for r in read_records(run_dir / "companion.jsonl")
        if r["p"] == "companion/phase"
    ]


def clock_offset_us(
    t_fw: np.ndarray, vel_d_fw: np.ndarray, t_truth: np.ndarray, vel_d_truth: np.ndarray
) -> int:
    """The offset (us) to add to the firmware's clock to get the plant's sim time: the one whose
    vertical velocities agree best (RMS) over the samples that move (|v| > 0.1 m/s), searched on
    a 1 ms grid within +-0.5 s; 0 when nothing moved."""
    moving = np.abs(vel_d_fw) > 0.1
    if moving.sum() < 10:
        return 0
    tf, vf = t_fw[moving].astype(float), vel_d_fw[moving]
    offs = np.arange(-CLOCK_SEARCH_US, CLOCK_SEARCH_US + 1, 1000)
    rms = [np.mean((np.interp(tf + o, t_truth, vel_d_truth) - vf) ** 2) for o in offs]
    return int(offs[int(np.argmin(rms))])


def _in(t: np.ndarray, phases: list[tuple[int, str]], names: tuple[str, ...]) -> np.ndarray:
    """Mask of the times t (plant clock) spent in one of the named phases."""
    m = np.zeros(t.shape, dtype=bool)
    for k, (t0, name) in enumerate(phases):
        t1 = phases[k + 1][0] if k + 1 < len(phases) else np.iinfo(np.int64).max
        if name in names:
            m |= (t >= t0) & (t < t1)
    return m


def firmware_accuracy(run_dir: Path) -> dict[str, Any]:
    """The firmware's own position estimate against the truth (module docstring)."""
    found = firmware_log(run_dir)
    if found is None:
        raise FileNotFoundError(f"{run_dir}: no px4/log/*/*.ulg or ardupilot/logs/*.BIN")
    firmware, log = found
    tr = read_px4(log) if firmware == "px4" else read_ardupilot(log)
    w = load_scenario(run_dir / "scenario.toml").world
    home = (w.home_lat_deg, w.home_lon_deg, w.home_alt_m)
    t_truth, pos_w, vel_w = _truth(run_dir)
    fit = clock_offset_us(tr.t_us, tr.vel_d, t_truth, -vel_w[:, 2])
    off = fit if abs(fit) >= CLOCK_APPLY_US else 0
    t = tr.t_us + off
    keep = (t >= t_truth[0]) & (t <= t_truth[-1])
    t, local, origin = t[keep], tr.local_ned[keep], tr.origin[keep]
    truth_ned = np.column_stack(
        [np.interp(t, t_truth, s * pos_w[:, i]) for i, s in ((0, 1.0), (1, -1.0), (2, -1.0))]
    )
    speed = np.linalg.norm(
        np.column_stack([np.interp(t, t_truth, vel_w[:, i]) for i in range(3)]), axis=1
    )
    # the estimate about home: local -> geodetic about the firmware's origin (its projection),
    # geodetic -> NED about home (the plant's projection, the one its GPS and truth use)
    est_ned = np.array(
        [
            frames.geodetic_to_ned(
                *frames.local_ned_to_geodetic(p, o[0], o[1], o[2], tr.radius_m), *home
            )
            for p, o in zip(local, origin, strict=True)
        ]
    ).reshape(-1, 3)
    err = est_ned - truth_ned
    raw = local - truth_ned
    phases = _phases(run_dir)
    takeoff = next((t0 for t0, name in phases if name == "TAKEOFF"), np.iinfo(np.int64).max)
    regimes = {
        "ground": (t >= tr.converged_us + off) & (t < takeoff),
        "hover": _in(t, phases, HOVER) & (speed < HOVER_SPEED_M_S),
    }
    o_last = tr.origin[-1] if tr.origin.size else np.full(3, math.nan)
    out: dict[str, Any] = {
        "firmware": firmware,
        "log": str(log),
        "clock_offset_fit_us": fit,
        "clock_offset_us": off,
        "origin": {
            "lat_deg": float(o_last[0]),
            "lon_deg": float(o_last[1]),
            "alt_m": float(o_last[2]),
            "from_home_ned_m": frames.geodetic_to_ned(
                float(o_last[0]), float(o_last[1]), float(o_last[2]), *home
            ).tolist()
            if np.all(np.isfinite(o_last))
            else [math.nan] * 3,
        },
    }
    for name, m in regimes.items():
        if not m.any():
            continue
        e, r = err[m], raw[m]
        out[name] = {
            "samples": int(m.sum()),
            "t_s": [float(t[m][0] * 1e-6), float(t[m][-1] * 1e-6)],
            "dz_p95_m": float(np.percentile(np.abs(e[:, 2]), 95)),
            "dxy_p95_m": float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95)),
            "mean_error_ned_m": e.mean(axis=0).tolist(),
            "local_offset_ned_m": r.mean(axis=0).tolist(),
            "local_dz_p95_m": float(np.percentile(np.abs(r[:, 2]), 95)),
            "local_dxy_p95_m": float(np.percentile(np.hypot(r[:, 0], r[:, 1]), 95)),
        }
    return out


def _print_firmware(res: dict[str, Any]) -> None:
    o = res["origin"]
    n, e, d = o["from_home_ned_m"]
    print(
        f"{res['firmware']}: {res['log']}\n"
        f"clock offset {res['clock_offset_fit_us'] / 1000:+.0f} ms fitted, "
        f"{res['clock_offset_us'] / 1000:+.0f} ms applied (firmware -> plant); origin "
        f"{o['lat_deg']:.7f} {o['lon_deg']:.7f} {o['alt_m']:.3f} m = NED {n:+.3f} {e:+.3f} "
        f"{d:+.3f} m from home"
    )
    for regime in ("ground", "hover"):
        if regime not in res:
            print(f"{regime:<7} no samples")
            continue
        r = res[regime]
        mn, me, md = r["mean_error_ned_m"]
        ln, le, ld = r["local_offset_ned_m"]
        print(
            f"{regime:<7} {r['t_s'][0]:.1f}..{r['t_s'][1]:.1f} s, {r['samples']} samples: "
            f"p95 |dz| {r['dz_p95_m']:.3f} m, |dxy| {r['dxy_p95_m']:.3f} m "
            f"(mean NED {mn:+.3f} {me:+.3f} {md:+.3f}); local frame as if about home: "
            f"p95 |dz| {r['local_dz_p95_m']:.3f} m, |dxy| {r['local_dxy_p95_m']:.3f} m "
            f"(mean {ln:+.3f} {le:+.3f} {ld:+.3f})"
        )


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", type=Path)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    if firmware_log(a.run_dir) is not None:
        fw = firmware_accuracy(a.run_dir)
        if a.json:
            print(json.dumps(fw, indent=2))
        else:
            _print_firmware(fw)
        return 0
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
