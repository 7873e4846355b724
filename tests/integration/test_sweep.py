"""``udt-sitl sweep`` with real runs (issue 15): a tiny sweep of case 3 on the local pool (its
Parquet's columns and statuses), its resume (only the missing runs run again), and the same
sweep on a real Dask cluster of this machine (a ``dask scheduler`` and two ``dask worker``
processes on 127.0.0.1), whose Parquet must match the local one row for row.

Each run is case 3 with a 4 s hold (the mission still completes: take-off, approach, contact,
hold, retreat, land, about 26 s of sim time and 10-25 s of wall time each on 2 CPUs).
"""

from __future__ import annotations

import json
import queue
import re
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from udt_sitl.harness.launcher import SUMMARY_LINE_KEYS, free_port
from udt_sitl.harness.sweep import WALL_COLUMNS

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SPEC = """\
base = "case3"
repeats = 1
[set]
"mission.hold_s" = 4.0
[axes]
"surface.beta_deg" = [-60.0, -90.0]
"run.seed" = [1, 2]
"""
AXES = ("surface.beta_deg", "run.seed")
#: the wall-clock start-up of three interpreters, PyBullet and a Dask worker, on a loaded machine
START_TIMEOUT_S = 60.0
SWEEP_TIMEOUT_S = 480.0  # 4 runs of 10-25 s each, two at a time, with generous headroom


def sweep(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "udt_sitl.harness.cli", "sweep", str(spec), "--out", str(out)]
    return subprocess.run(
        [*argv, *extra], capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S, check=False
    )


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("sweep")
    spec = d / "tiny.toml"
    spec.write_text(SPEC)
    p = sweep(spec, d / "local", "--workers", "2", "--keep-runs")
    assert p.returncode == 0, p.stderr
    return spec, d / "local"


def test_local_sweep_rows_columns_and_status(local: tuple[Path, Path]) -> None:
    _, out = local
    t = pq.read_table(out / "results.parquet")
    rows = t.to_pylist()
    assert len(rows) == 4
    cols = set(t.column_names)
    assert {*AXES, "repeat", "run_index", "seed", "status", "error", "wall_s"} <= cols
    assert t.column_names[:2] == list(AXES)  # every axis key under its own name, first
    # every summary.json key is a column under its own name
    for i in range(4):
        summary = json.loads((out / "runs" / f"run-{i:06d}" / "summary.json").read_text())
        assert set(summary) <= cols, set(summary) - cols
        assert not (out / "runs" / f"run-{i:06d}" / "recording.rrd").exists()  # no --record
    assert set(SUMMARY_LINE_KEYS) <= cols
    assert [r["status"] for r in rows] == ["ok"] * 4, [r["error"] for r in rows]
    assert [(r["surface.beta_deg"], r["run.seed"]) for r in rows] == [
        (-60.0, 1),
        (-60.0, 2),
        (-90.0, 1),
        (-90.0, 2),
    ]
    assert [r["seed"] for r in rows] == [1, 2, 1, 2]
    assert all(r["beta_deg"] == r["surface.beta_deg"] for r in rows)
    # the case's roll magnitude in beta's sign (as --beta-deg): -10 deg at both betas
    assert all(r["roll_deg_desired"] == pytest.approx(-10.0) for r in rows)
    assert all(r["error"] == "" and r["mission_ok"] is True for r in rows)
    assert json.loads(rows[0]["returncodes"]) == {"autopilot": 0, "companion": 0, "plant": 0}


def test_resume_runs_only_the_missing_runs(local: tuple[Path, Path], tmp_path: Path) -> None:
    spec, out = local
    before = pq.read_table(out / "results.parquet").to_pylist()
    rows = sorted((out / "rows").glob("*.parquet"))
    kept = {p: p.stat().st_mtime_ns for p in rows[::2]}
    for p in rows[1::2]:  # as if the sweep had been killed before runs 1 and 3 finished
        p.unlink()
    (out / "results.parquet").unlink()
    p = sweep(spec, out, "--workers", "2")
    assert p.returncode == 0, p.stderr
    assert "ran 2:" in p.stdout and "2 from before" in p.stdout, p.stdout
    assert {q: q.stat().st_mtime_ns for q in kept} == kept  # the finished rows were not redone
    after = pq.read_table(out / "results.parquet").to_pylist()
    assert strip(after) == strip(before)  # and the rerun runs gave the same numbers
    # a different spec on the same folder: one line, exit 2, nothing run
    other = tmp_path / "other.toml"
    other.write_text(SPEC.replace("[1, 2]", "[1, 3]"))
    p = sweep(other, out)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "different spec" in lines[0], p.stderr


def strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without their wall-clock columns (the only ones two runs of a seed differ in)."""
    return [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in rows]


class Proc:
    """A dask program with its output read line by line into a queue."""

    def __init__(self, argv: list[str]) -> None:
        self.p = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout_s: float = START_TIMEOUT_S) -> re.Match[str]:
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {pattern!r} within {timeout_s} s: {self.seen[-20:]}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m

    def stop(self) -> None:
        self.p.terminate()
        try:
            self.p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


def test_dask_cluster_gives_the_local_rows(local: tuple[Path, Path], tmp_path: Path) -> None:
    spec, out = local
    dask = str(Path(sys.executable).parent / "dask")
    port = free_port()
    procs: list[Proc] = []
    try:
        sched = Proc(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]
        )
        procs.append(sched)
        addr = sched.wait_for(r"Scheduler at:\s+(tcp://\S+)").group(1)
        for i in range(2):
            opts = ["--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--name", f"w{i}"]
            w = Proc([dask, "worker", addr, *opts, "--host", "127.0.0.1"])
            procs.append(w)
            w.wait_for(r"Start worker at")
        p = sweep(spec, tmp_path / "dask", "--scheduler", addr)
        assert p.returncode == 0, p.stderr
    finally:
        for pr in reversed(procs):
            pr.stop()
    local_rows = pq.read_table(out / "results.parquet").to_pylist()
    dask_rows = pq.read_table(tmp_path / "dask" / "results.parquet").to_pylist()
    assert (
        pq.read_table(out / "results.parquet").column_names
        == pq.read_table(tmp_path / "dask" / "results.parquet").column_names
    )
    # Exact equality, no tolerance: runs in the exact lockstep are deterministic (one seed, one
    # run, byte for byte: tests/integration/test_run_e2e.py::test_same_seed_same_run); only
    # the wall-clock columns differ.
    for a, b in zip(strip(local_rows), strip(dask_rows), strict=True):
        assert a == b
    assert [r["status"] for r in dask_rows] == ["ok"] * 4
