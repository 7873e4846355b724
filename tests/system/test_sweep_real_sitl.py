"""``udt-sitl sweep --autopilot px4|ardupilot`` (issue 15 item 6): the same sweep on the real
SITL builds, two runs at once, each on its own instance (the launcher claims the lowest free
one: PX4's simulator port 4560 + N and offboard 14540 + N, ArduPilot's ``-I N`` with its JSON
port 9002 + 10 N and MAVLink 5760 + 10 N). Skipped unless ``PX4_SITL_BIN`` /
``ARDUPILOT_SITL_BIN`` is set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.system

SPEC = """\
base = "case3"
[set]
"mission.hold_s" = 3.0
"run.duration_s" = 150.0  # as the PX4 system tests: PX4 boots and arms in sim time first
[axes]
"run.seed" = [1, 2]
"""
#: two SITL stacks at once on 2 CPUs (PX4 in its lockstep, ArduPilot paced at 4x: ~75 s of sim
#: in ~25 s): well under a minute each here, ten times that on a busy host
SWEEP_TIMEOUT_S = 600.0


def _sweep(tmp_path: Path, autopilot_key: str, *options: str) -> Path:
    """The two-run sweep with ``options``, checked as every real-firmware sweep must be: both
    runs ok and DONE, on two distinct instances (which two depends on what else holds SITL ports
    on the host: their ports 4560 + N, 14540 + N / 9002 + 10 N do not collide), and the sweep
    recorded as ``autopilot_key``; the sweep folder."""
    spec = tmp_path / "sweep.toml"
    spec.write_text(SPEC)
    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "udt_sitl.harness.cli", "sweep", str(spec), "--out", str(out)]
    argv += [*options, "--workers", "2", "--keep-runs"]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["ok", "ok"], [r["error"] for r in rows]
    assert all(r["mission_ok"] for r in rows)
    assert len({r["sitl_instance"] for r in rows}) == 2, rows
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["autopilot"] == autopilot_key
    return out


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_a_px4_sweep_runs_each_run_on_its_own_instance(tmp_path: Path) -> None:
    _sweep(tmp_path, "px4", "--autopilot", "px4")


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_an_ardupilot_sweep_runs_paced_each_run_on_its_own_instance(tmp_path: Path) -> None:
    # a paced sweep is another sweep than 1x: its key carries the speed
    out = _sweep(tmp_path, "ardupilot@4x", "--autopilot", "ardupilot", "--speed", "4")
    # each kept run folder holds ArduPilot's own dataflash log
    logs = sorted((out / "runs").glob("run-*/ardupilot/logs/*.BIN"))
    assert len(logs) >= 2 and all(f.stat().st_size > 0 for f in logs), logs
