"""The indoor lab loop with the simulated autopilot (issue 12 item 4): the plant's mocap pose
goes to the companion's mocap port, the companion forwards it (ODOMETRY, estimator VISION) and
udt-autopilot's estimator flies on it instead of the GPS. The real-firmware counterparts are in
tests/system/test_run_real_sitl.py."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import bound_failures, position_failures

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: the scenario keys of a lab run: a 50 Hz mocap stream, and the estimator on it
MOCAP = {"sensors.mocap_rate_hz": 50.0, "sensors.position_source": "mocap"}


def check_mocap_run(res_dir: Path, sm: dict, autopilot: str) -> None:
    """The mission within its bounds, flown on the forwarded pose, the estimate within 2 cm
    (95th percentile of |dz| and |dxy|) resting armed, in the calibration hover and in contact.
    On GPS the same windows are several cm off (hover |dxy| ~8 cm with udt-autopilot)."""
    assert bound_failures(sm, autopilot) == [], sm
    comp = json.loads((res_dir / "companion.json").read_text())
    assert comp["mocap_forwarded"] > 0 and comp["mocap_dropped"] == 0, comp
    assert position_failures(sm) == [], sm["position_error_p95_m"]


def test_the_mission_flies_on_the_forwarded_mocap_pose(tmp_path: Path) -> None:
    s = load_case(3).override(MOCAP)
    res = run(s, tmp_path / "run", record=False)
    check_mocap_run(res.out_dir, res.summary, "sim")


def test_the_gps_run_is_the_default_and_forwards_nothing(tmp_path: Path) -> None:
    s = apply_overrides(load_case(3), duration_s=40.0)
    res = run(s, tmp_path / "run", record=False)
    comp = json.loads((res.out_dir / "companion.json").read_text())
    assert res.summary["mission_ok"] and comp["mocap_forwarded"] == 0
