"""A failed run says why (issue 12: "it ended mission_ok: false, and no line said why")."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.harness import launcher


def test_a_failed_run_names_the_abort_and_each_program_that_stopped(tmp_path: Path) -> None:
    st = launcher.Stack(load_case(3), tmp_path, autopilot="sim")
    (tmp_path / "companion.json").write_text(
        json.dumps({"aborted": True, "abort_reason": "no contact within 12 s of approach"})
    )
    st.programs["plant"] = launcher.Program("plant", [])
    st.programs["plant"].lines = [
        "udt-sim: listening on tcp:127.0.0.1:4560 (px4)",
        "udt-sim: stopped: lockstep timeout: no HIL_ACTUATOR_CONTROLS within 3 s",
        "udt-sim: link: frames_in=10",
    ]
    st.programs["companion"] = launcher.Program("companion", [])
    st.programs["autopilot"] = launcher.Program("autopilot", [])
    why = launcher.why_not_ok(st, {"plant": 3, "companion": -15, "autopilot": 0}, {})
    assert why == [
        "companion aborted: no contact within 12 s of approach",
        "plant exited 3: udt-sim: stopped: lockstep timeout: no HIL_ACTUATOR_CONTROLS within 3 s",
        "companion killed by signal 15: (no output)",
    ]


def test_a_run_that_reaches_its_sim_time_limit_says_so(tmp_path: Path) -> None:
    st = launcher.Stack(load_case(3), tmp_path, autopilot="sim")
    limit = st.scenario.run.duration_for("sim")
    st.programs["companion"] = launcher.Program("companion", [])
    summary = {"final_phase": "DISARM", "sim_time_s": limit}
    why = launcher.why_not_ok(st, {"plant": 0, "companion": 143}, summary)
    assert why[0] == (
        f"the run reached its sim-time limit (run.duration_s = {limit:g} s, --duration) "
        "in phase DISARM"
    )
    assert why[1] == "companion exited 143: (no output)"


@pytest.mark.parametrize(
    ("autopilot", "limit"), [("sim", 40.0), ("px4", 90.0), ("ardupilot", 150.0)]
)
def test_an_unset_limit_is_the_autopilots(tmp_path: Path, autopilot: str, limit: float) -> None:
    # a scenario without run.duration_s gets its autopilot's limit (DEFAULT_DURATION_S): the
    # real firmware's start-up in sim time (ArduPilot's GPS and EKF3 about 40 s) fits in it
    s = load_case(3)
    assert s.run.duration_s is None
    summary = {"final_phase": "ARM", "sim_time_s": limit}
    why = launcher.why_not_ok_of(s, tmp_path, {}, {}, summary, autopilot)
    assert why == [
        f"the run reached its sim-time limit (run.duration_s = {limit:g} s, --duration) "
        "in phase ARM"
    ]
    early = launcher.why_not_ok_of(s, tmp_path, {}, {}, {**summary, "sim_time_s": 39.0}, autopilot)
    assert early == []
    assert s.override({"run.duration_s": 25.0}).run.duration_for(autopilot) == 25.0
