"""The run summary (issue 6): steady-state force, error against the model, observer error.

Computed from the record files of the three programs (``firmware_interface.tap``), so it needs
no program to be alive at the end and is identical for identical runs.

Definitions:
- steady state: the mean over the last ``ss_window_s`` (2 s) of the HOLD phase;
- settle time: from the first true contact to the last time the true force was outside
  +-5 % of the desired force before the end of HOLD;
- contact lost: any truth sample without contact between the start and the end of HOLD;
- slide: the largest distance of the true contact point from where it was when HOLD began;
- observer RMS: the estimate against the truth over INTERACT and HOLD (truth sampled at the
  estimate's sim times, nearest record).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from firmware_interface.scenario import Scenario
from udt_sitl.companion import model

SETTLE_BAND = 0.05
SS_WINDOW_S = 2.0
CONTACT_PHASES = ("INTERACT", "HOLD")


def desired_pose(s: Scenario) -> model.Pose:
    """The scenario's desired pose, refused (typed error) when infeasible for the vehicle."""
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    t_max = s.mission.max_thrust_fraction * s.vehicle.thrust_max_n
    beta = math.radians(s.surface.beta_deg)
    if s.mission.force_n is not None:
        return model.pose_for_force(beta, s.mission.force_n, g_t, t_max)
    if s.mission.roll_deg is None:
        raise model.InfeasiblePoseError(
            "the mission gives neither mission.roll_deg nor mission.force_n"
        )
    return model.pose_for_roll(beta, math.radians(s.mission.roll_deg), g_t, t_max)


class _Series:
    def __init__(self) -> None:
        self.t: list[int] = []
        self.v: list[Any] = []

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.t, dtype=np.int64), np.asarray(self.v, dtype=np.float64)


def collect(records: Iterable[dict[str, Any]], paths: Iterable[str]) -> dict[str, _Series]:
    want = set(paths)
    out = {p: _Series() for p in want}
    for r in records:
        p = r.get("p")
        if p in want:
            out[p].t.append(r["t"])
            out[p].v.append(r.get("v") if "v" in r else r.get("s"))
    return out


def phase_spans(phases: list[tuple[int, str]]) -> dict[str, tuple[int, int]]:
    """First entry and the following transition, per phase name (the end is -1 if none)."""
    spans: dict[str, tuple[int, int]] = {}
    for i, (t, name) in enumerate(phases):
        end = phases[i + 1][0] if i + 1 < len(phases) else -1
        if name not in spans:
            spans[name] = (t, end)
    return spans


def _mean_in(t: np.ndarray, v: np.ndarray, lo: int, hi: int) -> float:
    m = (t >= lo) & (t <= hi)
    return float(np.mean(v[m])) if np.any(m) else float("nan")


def summarize(
    records: Iterable[dict[str, Any]],
    scenario: Scenario,
    *,
    wall_time_s: float,
    recording: str,
    mission_exit_ok: bool | None = None,
) -> dict[str, Any]:
    pose = desired_pose(scenario)
    recs = list(records)
    ser = collect(
        recs,
        (
            "plant/truth/force_e",
            "plant/truth/thrust_n",
            "plant/truth/roll_rad",
            "plant/truth/contact",
            "plant/truth/contact_point_w",
            "companion/force_est_n",
            "companion/force_est_hybrid_n",
            "companion/phase",
            "plant/truth/pos_w",
            "companion/ap/pos_w",
        ),
    )
    phases = [
        (t, str(v)) for t, v in zip(ser["companion/phase"].t, ser["companion/phase"].v, strict=True)
    ]
    spans = phase_spans(phases)
    f_des = float(pose.force_n)
    out: dict[str, Any] = {
        "case": scenario.case,
        "beta_deg": scenario.surface.beta_deg,
        "roll_deg_desired": math.degrees(float(pose.roll)),
        "alpha_deg_desired": math.degrees(float(pose.alpha)),
        "force_desired_n": f_des,
        "thrust_desired_n": float(pose.thrust_n),
    }
    nan = float("nan")
    tf = np.asarray(ser["plant/truth/force_e"].t, dtype=np.int64)
    fe = (
        np.asarray([v[2] for v in ser["plant/truth/force_e"].v], dtype=np.float64)
        if tf.size
        else np.zeros(0)
    )
    tt, thrust = ser["plant/truth/thrust_n"].arrays()
    tr, roll = ser["plant/truth/roll_rad"].arrays()
    tc, contact = ser["plant/truth/contact"].arrays()
    tp = np.asarray(ser["plant/truth/contact_point_w"].t, dtype=np.int64)
    cpw = np.asarray(ser["plant/truth/contact_point_w"].v, dtype=np.float64).reshape(-1, 3)
    te, fest = ser["companion/force_est_n"].arrays()
    th, fhyb = ser["companion/force_est_hybrid_n"].arrays()

    hold = spans.get("HOLD")
    if hold is not None:
        h0, h1 = hold
        if h1 < 0:
            h1 = int(max(tf.max(initial=h0), h0))
        w0 = max(h0, h1 - int(SS_WINDOW_S * 1e6))
        out["force_true_ss_n"] = _mean_in(tf, fe, w0, h1)
        out["force_est_ss_n"] = _mean_in(te, fest, w0, h1)
        out["force_est_hybrid_ss_n"] = _mean_in(th, fhyb, w0, h1) if th.size else nan
        out["thrust_ss_n"] = _mean_in(tt, thrust, w0, h1)
        out["roll_ss_deg"] = math.degrees(_mean_in(tr, roll, w0, h1))
        in_hold = (tc >= h0) & (tc <= h1)
        out["contact_lost"] = bool(np.any(contact[in_hold] <= 0)) if np.any(in_hold) else True
        mp = (tp >= h0) & (tp <= h1)
        if np.any(mp):
            pts = cpw[mp]
            out["slide_m"] = float(np.max(np.linalg.norm(pts - pts[0], axis=1)))
        else:
            out["slide_m"] = nan
    else:
        h0 = h1 = -1
        for k in (
            "force_true_ss_n",
            "force_est_ss_n",
            "force_est_hybrid_ss_n",
            "thrust_ss_n",
            "roll_ss_deg",
            "slide_m",
        ):
            out[k] = nan
        out["contact_lost"] = True

    # settle: first true contact, then the last exit from the +-5 % band before HOLD ends
    touching = np.nonzero(contact > 0)[0]
    if touching.size and h1 > 0:
        t_first = int(tc[touching[0]])
        m = (tf >= t_first) & (tf <= h1)
        outside = np.abs(fe[m] - f_des) > SETTLE_BAND * f_des
        tm = tf[m]
        if not np.any(outside):
            out["settle_time_s"] = 0.0
        else:
            last_out = int(tm[np.nonzero(outside)[0][-1]])
            out["settle_time_s"] = nan if last_out >= tm[-1] else (last_out - t_first) * 1e-6
        out["first_contact_s"] = t_first * 1e-6
    else:
        out["settle_time_s"] = nan
        out["first_contact_s"] = nan

    # observer error over the contact phases, truth at the estimate's times
    c0 = spans.get("INTERACT", spans.get("HOLD", (-1, -1)))[0]
    out["observer_rms_n"] = _rms_error(te, fest, tf, fe, c0, h1)
    out["observer_hybrid_rms_n"] = _rms_error(th, fhyb, tf, fe, c0, h1)
    out["position_error_p95_m"] = _position_errors(ser, spans)
    out["phases"] = [{"t_s": t * 1e-6, "phase": name} for t, name in phases]
    final = phases[-1][1] if phases else "NONE"
    out["final_phase"] = final
    out["mission_ok"] = bool(final == "DONE" and (mission_exit_ok is None or mission_exit_ok))
    t_end = max((r["t"] for r in recs if isinstance(r.get("t"), int)), default=0)
    out["sim_time_s"] = t_end * 1e-6
    out["wall_time_s"] = wall_time_s
    out["rtf"] = out["sim_time_s"] / wall_time_s if wall_time_s > 0 else nan
    out["recording"] = recording
    return out


#: What a run must show (issues 6 and 12): force and thrust within a fraction of the model's,
#: settle within a time, no lost contact, a slide under a distance. The simulated autopilot is
#: held to its own tighter force and settle bounds; real PX4 / ArduPilot, with their own
#: estimators and gains, to the real-firmware ones.
BOUNDS: dict[str, dict[str, float]] = {
    "sim": {"force": 0.02, "thrust": 0.03, "settle_s": 3.0, "slide_m": 0.02},
    "px4": {"force": 0.03, "thrust": 0.03, "settle_s": 5.0, "slide_m": 0.02},
    "ardupilot": {"force": 0.03, "thrust": 0.03, "settle_s": 5.0, "slide_m": 0.02},
}


def bound_failures(sm: dict[str, Any], autopilot: str = "sim") -> list[str]:
    """The bounds a run's summary misses (empty: every one met), each in words."""
    b = BOUNDS[autopilot]
    out: list[str] = []
    if not sm.get("mission_ok"):
        out.append(f"mission not DONE (final phase {sm.get('final_phase')})")
    for key, want, tol in (
        ("force_true_ss_n", "force_desired_n", b["force"]),
        ("thrust_ss_n", "thrust_desired_n", b["thrust"]),
    ):
        got, des = sm.get(key), sm.get(want)
        if got is None or des is None or not abs(got - des) <= tol * des:
            out.append(f"{key} {got} not within {100 * tol:g} % of {des}")
    st = sm.get("settle_time_s")
    if st is None or not st <= b["settle_s"]:
        out.append(f"settle_time_s {st} over {b['settle_s']:g} s")
    if sm.get("contact_lost") is not False:
        out.append("contact lost")
    sl = sm.get("slide_m")
    if sl is None or not sl <= b["slide_m"]:
        out.append(f"slide_m {sl} over {b['slide_m']:g} m")
    return out


#: Where the autopilot's position estimate is compared with the truth: resting armed (the
#: second before take-off), in the calibration hover (the 2 s before the transit to the
#: approach point) and in contact (INTERACT and HOLD).
POSITION_WINDOWS = {
    "ground": ("TAKEOFF", -1.0, "TAKEOFF", 0.0),
    "hover": ("GOTO_APPROACH", -2.0, "GOTO_APPROACH", 0.0),
    "contact": ("INTERACT", 0.0, "RETREAT", 0.0),
}


#: Issue 12: under motion capture the autopilot's estimate within 2 cm of the truth.
MOCAP_POSITION_TOL_M = 0.02


def position_failures(sm: dict[str, Any], tol_m: float = MOCAP_POSITION_TOL_M) -> list[str]:
    """What of ``position_error_p95_m`` is over ``tol_m`` (or missing), one line each."""
    out = []
    for window, e in (sm.get("position_error_p95_m") or {}).items():
        if e is None:
            out.append(f"position error {window}: the run never got there")
            continue
        for k in ("dz", "dxy"):
            if not e[k] <= tol_m:
                out.append(f"position error {window} {k} {e[k]:.4f} m over {tol_m:g} m")
    return out or ([] if sm.get("position_error_p95_m") else ["no position error figures"])


def _position_errors(ser: dict[str, Any], spans: dict[str, tuple[int, int]]) -> dict[str, Any]:
    """95th percentile of |dz| and |dxy| (m) of the autopilot's estimate (companion/ap/pos_w,
    in W) against the truth at the nearest record, per POSITION_WINDOWS entry (None when the
    run never got there)."""
    te = np.asarray(ser["companion/ap/pos_w"].t, dtype=np.int64)
    tt = np.asarray(ser["plant/truth/pos_w"].t, dtype=np.int64)
    out: dict[str, Any] = {}
    if te.size == 0 or tt.size == 0:
        return {k: None for k in POSITION_WINDOWS}
    pe = np.asarray(ser["companion/ap/pos_w"].v, dtype=np.float64).reshape(-1, 3)
    pt = np.asarray(ser["plant/truth/pos_w"].v, dtype=np.float64).reshape(-1, 3)
    for name, (a, da, b, db) in POSITION_WINDOWS.items():
        if a not in spans or b not in spans:
            out[name] = None
            continue
        lo, hi = spans[a][0] + int(da * 1e6), spans[b][0] + int(db * 1e6)
        m = (te >= lo) & (te <= hi)
        if not np.any(m):
            out[name] = None
            continue
        i = np.clip(np.searchsorted(tt, te[m]), 0, tt.size - 1)
        e = pe[m] - pt[i]
        out[name] = {
            "dz": float(np.percentile(np.abs(e[:, 2]), 95)),
            "dxy": float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95)),
        }
    return out


def _rms_error(
    te: np.ndarray, est: np.ndarray, tf: np.ndarray, truth: np.ndarray, lo: int, hi: int
) -> float:
    if lo < 0 or hi < 0 or te.size == 0 or tf.size == 0:
        return float("nan")
    m = (te >= lo) & (te <= hi)
    if not np.any(m):
        return float("nan")
    idx = np.clip(np.searchsorted(tf, te[m]), 0, tf.size - 1)
    err = est[m] - truth[idx]
    return float(np.sqrt(np.mean(err**2)))


def json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """NaN -> None so the summary is strict JSON."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        else:
            out[k] = v
    return out
