"""``udt-sitl run --in-process`` (issue 14 item 3): the three programs in one interpreter over
in-memory links give the records of ``--lockstep exact`` over loopback sockets, byte for byte,
for the paper's six cases; and the run is refused where it cannot be that."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import LaunchError, RunOptions, run

RECORDS = ("plant.jsonl", "autopilot.jsonl", "companion.jsonl")


@pytest.mark.parametrize("case", [1, 2, 3, 4, 5, 6])
def test_in_process_records_are_the_exact_lockstep_s(case: int, tmp_path: Path) -> None:
    s = load_case(case)
    mem = run(s, tmp_path / "mem", record=False, in_process=True).summary
    sock = run(s, tmp_path / "sock", record=False, lockstep="exact").summary
    assert mem["in_process"] and not sock["in_process"]
    assert mem["mission_ok"], mem["why_not_ok"]
    for name in RECORDS:
        a, b = (tmp_path / d / name for d in ("mem", "sock"))
        assert a.read_bytes() == b.read_bytes(), name
    # the summary of the same records is the same, apart from the wall-clock figures
    wall = {"wall_time_s", "rtf", "rtf_running", "wall_startup_s", "recording", "in_process"}
    assert {k: v for k, v in mem.items() if k not in wall} == {
        k: v for k, v in sock.items() if k not in wall | {"cpus"}
    } | {"cpus": {}}


def test_in_process_recording_and_companion_summary(tmp_path: Path) -> None:
    res = run(load_case(3), tmp_path / "run", in_process=True)
    assert res.summary["mission_ok"]
    assert (tmp_path / "run" / "recording.rrd").stat().st_size > 0
    assert (tmp_path / "run" / "companion.json").read_text().startswith("{")


@pytest.mark.parametrize(
    "changes", [{"autopilot": "px4"}, {"autopilot": "ardupilot"}, {"realtime": True}]
)
def test_in_process_is_refused_where_it_cannot_be_the_exact_lockstep(changes: dict) -> None:
    with pytest.raises(LaunchError, match="--in-process"):
        RunOptions(in_process=True, **changes)


def test_cli_in_process_refusal_is_one_line_and_exit_2(tmp_path: Path) -> None:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "udt_sitl.harness.cli",
            "run",
            "--in-process",
            "--realtime",
            "--out",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "--in-process" in p.stderr
