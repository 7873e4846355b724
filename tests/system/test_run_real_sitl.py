"""Whole runs against real firmware: `udt-sitl run --autopilot px4|ardupilot` (issue 6).

Skipped unless ``PX4_SITL_BIN`` (the ``px4`` binary of a ``px4_sitl_default`` build) or
``ARDUPILOT_SITL_BIN`` (an ``arducopter`` SITL binary) is set. The real firmware has its own
estimator and gains, so the bounds are the issue's fault-tolerant ones (5 %) rather than the
simulated autopilot's 2 %: what is checked is that the plant, the protocol paths and the
companion's dialect work with the real thing end to end.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.launcher import apply_overrides, run

pytestmark = pytest.mark.system


def _bounds(sm: dict) -> None:
    assert sm["mission_ok"], sm
    assert abs(sm["force_true_ss_n"] - sm["force_desired_n"]) <= 0.05 * sm["force_desired_n"], sm
    assert abs(sm["thrust_ss_n"] - sm["thrust_desired_n"]) <= 0.05 * sm["thrust_desired_n"], sm
    assert sm["contact_lost"] is False


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_case3_with_real_px4(tmp_path: Path) -> None:
    # Real PX4 paces itself against the simulator clock; the run is paced at real time and
    # gets the boot and EKF alignment time PX4 needs (tens of seconds) on top.
    s = apply_overrides(load_case(3), duration_s=120.0)
    res = run(s, tmp_path / "px4", autopilot="px4", realtime=True, speed=1.0, wall_timeout_s=600.0)
    _bounds(res.summary)


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_case3_with_real_ardupilot(tmp_path: Path) -> None:
    s = apply_overrides(load_case(3), duration_s=120.0)
    res = run(
        s, tmp_path / "ap", autopilot="ardupilot", realtime=True, speed=1.0, wall_timeout_s=600.0
    )
    _bounds(res.summary)
