"""``udt-sitl sweep --autopilot px4`` (issue 15 item 6): the same sweep on the real PX4 SITL
build, two runs at once, each on its own PX4 instance (the launcher claims the lowest free one:
simulator port 4560 + N, offboard 14540 + N). Skipped unless ``PX4_SITL_BIN`` is set."""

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
#: two PX4 stacks at once on 2 CPUs, in PX4's lockstep: ~40-60 s of wall time each
SWEEP_TIMEOUT_S = 600.0


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_a_px4_sweep_runs_each_run_on_its_own_instance(tmp_path: Path) -> None:
    spec = tmp_path / "px4.toml"
    spec.write_text(SPEC)
    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "udt_sitl.harness.cli", "sweep", str(spec), "--out", str(out)]
    argv += ["--autopilot", "px4", "--workers", "2", "--keep-runs"]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S)
    assert p.returncode == 0, p.stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["ok", "ok"], [r["error"] for r in rows]
    assert all(r["mission_ok"] for r in rows)
    # two runs at once on two PX4 instances (their ports 4560 + N, 14540 + N do not collide)
    assert sorted(r["sitl_instance"] for r in rows) == [0, 1], rows
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["autopilot"] == "px4"
