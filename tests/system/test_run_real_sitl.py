"""Whole runs against real firmware: `udt-sitl run --autopilot px4|ardupilot` (issues 6, 12).

Skipped unless ``PX4_SITL_BIN`` (the ``px4`` binary of a ``px4_sitl_default`` build) or
``ARDUPILOT_SITL_BIN`` (an ``arducopter`` SITL binary) is set; CI sets both when the shared
builds are there. Each of the paper's six cases must end DONE within the real-firmware bounds
(udt_sitl.summary.BOUNDS: force and thrust within 3 % of the model's, settle within 5 s, no
lost contact, slide under 2 cm), with the SITL parameters the launcher set read back by the
companion before it armed, and the firmware's own log kept in the run folder.

PX4 runs in full lockstep (unpaced: its lockstep scheduler follows HIL_SENSOR's clock);
ArduPilot at 4x real time (its JSON backend is paced by the plant, ``--speedup 4``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from udt_sitl import sitl
from udt_sitl.launcher import apply_overrides, run
from udt_sitl.summary import bound_failures

pytestmark = pytest.mark.system

PX4 = pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
ARDUPILOT = pytest.mark.skipif(
    not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set"
)
#: sim time a run may take: boot, EKF alignment, ArduPilot's GPS lock (~40 s), the mission (~40 s)
DURATION_S = 150.0
ARDUPILOT_SPEED = 4.0


def _check(res_dir: Path, sm: dict, autopilot: str, expected: dict[str, float]) -> None:
    assert bound_failures(sm, autopilot) == [], sm
    comp = json.loads((res_dir / "companion.json").read_text())
    assert comp["params_read_back"] == pytest.approx(expected, rel=1e-6), comp
    assert comp["motor_messages"] > 0  # the observer ran on the reported motor outputs
    logs = (
        list((res_dir / "px4").glob("log/*/*.ulg"))
        if autopilot == "px4"
        else list((res_dir / "ardupilot").glob("logs/*.BIN"))
    )
    assert logs and all(p.stat().st_size > 0 for p in logs)


@PX4
@pytest.mark.parametrize("case", [1, 2, 3, 4, 5, 6])
def test_paper_case_with_real_px4(case: int, tmp_path: Path) -> None:
    s = apply_overrides(load_case(case), duration_s=DURATION_S)
    res = run(s, tmp_path / "px4run", autopilot="px4", record=False, wall_timeout_s=600.0)
    _check(res.out_dir, res.summary, "px4", sitl.px4_sitl_params(s.vehicle))


#: Open (issue 12): on the vertical wall (beta -90) ArduPilot's force settles in 19-24 s, not
#: 5 s (force and thrust within bounds); strict, so a fix shows as an unexpected pass.
SLOW_SETTLE = pytest.mark.xfail(
    strict=True, reason="ArduPilot on beta -90: settle 19-24 s against the 5 s bound (issue 12)"
)


@ARDUPILOT
@pytest.mark.parametrize(
    "case", [1, 2, 3, 4, pytest.param(5, marks=SLOW_SETTLE), pytest.param(6, marks=SLOW_SETTLE)]
)
def test_paper_case_with_real_ardupilot(case: int, tmp_path: Path) -> None:
    s = apply_overrides(load_case(case), duration_s=DURATION_S)
    res = run(
        s,
        tmp_path / "aprun",
        autopilot="ardupilot",
        realtime=True,
        speed=ARDUPILOT_SPEED,
        record=False,
        wall_timeout_s=600.0,
    )
    _check(res.out_dir, res.summary, "ardupilot", sitl.ardupilot_sitl_params(s.arm.ardupilot_servo))


@PX4
def test_a_parameter_px4_never_confirms_stops_the_run_before_flight(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A parameter this PX4 lacks: px4-rc.params' `param set` of it fails, PX4 answers no
    # PARAM_REQUEST_READ for it, and the companion stops before arming, naming it.
    s = apply_overrides(load_case(3), duration_s=60.0)
    known = sitl.px4_sitl_params(s.vehicle)
    monkeypatch.setattr(sitl, "PX4_SITL_PARAMS", {**sitl.PX4_SITL_PARAMS, "UDT_NO_SUCH": 1.0})
    res = run(s, tmp_path / "px4run", autopilot="px4", record=False, wall_timeout_s=300.0)
    sm = res.summary
    assert not sm["mission_ok"]
    comp = json.loads((res.out_dir / "companion.json").read_text())
    assert "UDT_NO_SUCH not read back" in comp["abort_reason"], comp
    assert comp["params_read_back"] == pytest.approx(known, rel=1e-6)  # the rest did come
    assert "TAKEOFF" not in [t["phase"] for t in comp["transitions"]]
