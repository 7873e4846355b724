"""Whole runs: plant + simulated autopilot + companion as three processes on loopback (issue 6).

Each run is a full-lockstep `udt-sitl run` (udt_sitl.harness.launcher.run). The bounds are the issue's
acceptance bounds: steady-state contact force within 2 % of f_E^d, thrust within 3 % of T_sum^d,
settle within 3 s, no lost contact, no slide over 2 cm.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import json_safe

pytestmark = [pytest.mark.integration, pytest.mark.slow]

FORCE_TOL = 0.02  # issue 6: steady-state contact force within 2 % of f_E^d
THRUST_TOL = 0.03  # issue 6: thrust within 3 % of T_sum^d
SETTLE_MAX_S = 3.0  # issue 6
SLIDE_MAX_M = 0.02  # issue 6


#: entities the recording's blueprint names (the 3-D view's arrows and trail, the phase strip,
#: the plots' series, the legend)
BLUEPRINT_ENTITIES = (
    "/world/surface",
    "/world/body",
    "/world/contact",
    "/world/trail",
    "/world/force/true",
    "/world/force/estimated",
    "/world/force/desired",
    "/mission/phase",
    "/legend",
    "/plant/truth/force_e/z",
    "/companion/force_est_n",
    "/companion/force_est_hybrid_n",
    "/companion/force_des_n",
    "/plant/truth/thrust_n",
    "/companion/thrust_sp_n",
    "/plant/truth/roll_deg",
    "/companion/roll_sp_deg",
    "/plant/truth/joint_deg",
    "/companion/alpha_sp_deg",
)


def check_interaction(sm: dict[str, Any]) -> None:
    assert sm["mission_ok"], (
        f"mission failed: final phase {sm['final_phase']}, codes {sm['returncodes']}"
    )
    fd, td = sm["force_desired_n"], sm["thrust_desired_n"]
    assert abs(sm["force_true_ss_n"] - fd) <= FORCE_TOL * fd, sm
    assert abs(sm["thrust_ss_n"] - td) <= THRUST_TOL * td, sm
    assert sm["settle_time_s"] is not None and sm["settle_time_s"] <= SETTLE_MAX_S, sm
    assert sm["contact_lost"] is False, sm
    assert sm["slide_m"] <= SLIDE_MAX_M, sm


@pytest.mark.parametrize("case", [1, 2, 3, 4, 5, 6])
def test_paper_case_closed_loop(case: int, tmp_path: Path) -> None:
    res = run(load_case(case), tmp_path / f"case{case}")
    sm = res.summary
    check_interaction(sm)
    # The observer feeding the force loop, against the plant's true contact force (issue 5):
    # steady state within 0.05 N, RMS over the contact phase within 0.1 N.
    assert abs(sm["force_est_ss_n"] - sm["force_true_ss_n"]) <= 0.05
    assert sm["observer_rms_n"] <= 0.1
    assert (tmp_path / f"case{case}" / "summary.json").is_file()
    rrd = tmp_path / f"case{case}" / "recording.rrd"
    assert rrd.stat().st_size > 10_000
    # what the blueprint shows is in a real run's recording, not only in a synthetic one
    import rerun.chunk as rc

    seen = {ch.entity_path for ch in rc.RrdReader(str(rrd)).store().stream()}
    missing = set(BLUEPRINT_ENTITIES) - seen
    assert not missing, f"the recording lacks {sorted(missing)}"


@pytest.mark.parametrize(
    ("beta", "roll", "force"),
    [
        (45.0, 12.0, None),  # positive beta (k_s = +1), not in the paper's table
        (-75.0, None, 2.2),  # a force request: roll and joint from the model's inverse
        (20.0, None, 1.0),  # a shallow ceiling-like surface, positive
    ],
)
def test_other_feasible_poses(
    beta: float, roll: float | None, force: float | None, tmp_path: Path
) -> None:
    s = apply_overrides(load_case(3), beta_deg=beta, roll_deg=roll, force_n=force)
    check_interaction(run(s, tmp_path / "run").summary)


def test_small_force_settles_on_the_compliant_tip(tmp_path: Path) -> None:
    # f_E^d 0.85 N: the 5 % settle band is +-0.042 N. PyBullet's rigid contact, pressed like this,
    # falls into a period-2 limit cycle of its solver (the normal impulse alternating by ~0.14 N
    # from one 1 ms step to the next) and a truth sampled at one step leaves the band again and
    # again (settle 6.6-8.1 s or never, seeds 1-3); the compliant tip (sim/README.md "Contact")
    # settles in 1.7-2.2 s. Seed 3: its accelerometer bias walks little between the observer's
    # hover calibration and the hold, so what this run sees is the contact (with seeds 1 and 2
    # the walk alone puts the steady force 1.5-1.9 % high, README "six paper cases").
    s = apply_overrides(load_case(3), beta_deg=-63.1, roll_deg=-5.5, seed=3)
    sm = run(s, tmp_path / "run", record=False).summary
    assert sm["force_desired_n"] == pytest.approx(0.846, abs=0.001)
    check_interaction(sm)


@pytest.mark.parametrize("lockstep", ["pipelined", "exact"])
def test_same_seed_same_run(tmp_path: Path, lockstep: str) -> None:
    # Both lockstep timings (docs/INTERFACES.md) are deterministic; the pinned and the unpinned
    # runs (CPU placement changes only the timing) must give the same run too.
    s = apply_overrides(load_case(4), seed=11)
    a = run(s, tmp_path / "a", record=False, lockstep=lockstep).summary
    b = run(s, tmp_path / "b", record=False, lockstep=lockstep, pin_cpus=False).summary
    assert a["lockstep"] == b["lockstep"] == lockstep
    skip = {
        *("wall_time_s", "rtf", "rtf_running", "wall_startup_s", "recording", "returncodes"),
        "cpus",
    }
    # Compared in their JSON form: NaN (a quantity a run did not reach) equals itself there.
    same_a = json.dumps(json_safe({k: v for k, v in a.items() if k not in skip}), sort_keys=True)
    same_b = json.dumps(json_safe({k: v for k, v in b.items() if k not in skip}), sort_keys=True)
    assert same_a == same_b
    assert a["mission_ok"] and a["force_true_ss_n"] is not None
    # The records too, byte for byte: in lockstep no traffic is timed by the wall clock (the
    # companion's keep-alive is off, its goodbye rides with its last setpoint)
    for name in ("plant.jsonl", "autopilot.jsonl", "companion.jsonl"):
        ra, rb = (tmp_path / d / name for d in ("a", "b"))
        assert ra.read_bytes() == rb.read_bytes(), name


def test_infeasible_pose_refused_before_flight(tmp_path: Path) -> None:
    # beta0 = 10 deg and 30 N need sin(beta0)/sin(alpha0) far above the 3.2 the rotors allow.
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "udt_sitl.harness.cli",
            "run",
            "--case",
            "3",
            "--beta-deg",
            "-10",
            "--force-n",
            "30",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 2
    assert "thrust" in p.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "x" / "plant.jsonl").exists()  # nothing was started


def test_pose_beyond_the_arm_refused_before_flight(tmp_path: Path) -> None:
    # Case 3 needs the joint at -50 deg (alpha = beta - phi with k_s); an arm that stops at
    # -40 deg cannot hold the pose: refused with the plan's message, nothing started.
    scen = tmp_path / "short_arm.toml"
    scen.write_text('base = "case3"\n[arm]\nalpha_min_deg = -40.0\n')
    argv = [sys.executable, "-m", "udt_sitl.harness.cli", "run", "--scenario", str(scen)]
    argv += ["--out", str(tmp_path / "x")]
    p = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 2, p.stderr
    assert "outside the arm's limits" in p.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "x" / "plant.jsonl").exists()  # nothing was started


def test_cli_json_summary_keys(tmp_path: Path) -> None:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "udt_sitl.harness.cli",
            "run",
            "--case",
            "5",
            "--seed",
            "3",
            "--out",
            str(tmp_path / "r"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    sm = json.loads(p.stdout.strip().splitlines()[-1])
    for key in (
        "case",
        "beta_deg",
        "roll_deg_desired",
        "alpha_deg_desired",
        "force_desired_n",
        "thrust_desired_n",
        "force_true_ss_n",
        "force_est_ss_n",
        "thrust_ss_n",
        "roll_ss_deg",
        "settle_time_s",
        "contact_lost",
        "slide_m",
        "observer_rms_n",
        "mission_ok",
        "sim_time_s",
        "wall_time_s",
        "rtf",
        "recording",
    ):
        assert key in sm, key
    assert sm["case"] == 5 and sm["mission_ok"] is True
    assert (
        json.loads((tmp_path / "r" / "summary.json").read_text())["force_true_ss_n"]
        == sm["force_true_ss_n"]
    )
    # progress on the terminal: the phase, sim time and real-time factor
    assert "phase" in p.stderr and "rtf" in p.stderr
    assert math.isfinite(sm["rtf"]) and sm["rtf"] > 0


def test_a_ground_station_on_the_gcs_port_sees_the_vehicle_go_offboard(tmp_path: Path) -> None:
    # issue 16 item 2 (part): `udt-sitl run --gcs udpout:HOST:PORT` sends the autopilot's GCS
    # link where the ground station listens; here a pymavlink one on a free port, the signed
    # frames read without the key (pymavlink accepts a signature it cannot check)
    import socket as _socket

    from pymavlink import mavutil

    from udt_sitl.harness.launcher import free_port

    port = free_port(_socket.SOCK_DGRAM)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    modes: list[str] = []
    lines: list[str] = []

    def during(st: Any) -> None:
        while (m := gcs.recv_msg()) is not None:  # every message read, the heartbeats kept
            if m.get_type() == "HEARTBEAT":
                modes.append(mavutil.mode_string_v10(m))

    try:
        res = run(
            load_case(3),
            tmp_path / "gcs",
            record=False,
            gcs=f"udpout:127.0.0.1:{port}",
            during=during,
            progress=lines.append,
        )
    finally:
        gcs.close()
    assert res.summary["mission_ok"]
    assert any(f"udpout:127.0.0.1:{port}" in ln for ln in lines), lines  # the port is named
    assert "OFFBOARD" in modes, modes
