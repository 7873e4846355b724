"""The real firmware's own position estimate against the plant's truth (issue 12 item 3).

Skipped unless ``PX4_SITL_BIN`` / ``ARDUPILOT_SITL_BIN`` is set. Each run goes only as far as
take-off and hover (``until="plant"``, a short duration) and is read back from the firmware's own
log (PX4 ULog, ArduPilot dataflash) by ``tools/estimator_accuracy.py`` in one geodetic frame
with ``plant/truth/pos_w``: after convergence, on the ground and in hover, the estimate must be
within 10 cm of the truth vertically and 20 cm horizontally (95th percentile), with GPS.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from firmware_interface.scenario import load_case
from udt_sitl.harness.launcher import apply_overrides, run

pytestmark = pytest.mark.system

DZ_MAX_M = 0.10
DXY_MAX_M = 0.20


def _assert_bounds(res: dict[str, Any]) -> None:
    # both clocks are the plant's sim time (PX4 lockstep, ArduPilot's JSON timestamp): what
    # the climb's fit finds is the estimator's lag, a few ms
    assert abs(res["clock_offset_fit_us"]) < 50_000, res
    for regime in ("ground", "hover"):
        r = res[regime]
        assert r["samples"] > 0, res
        assert r["dz_p95_m"] <= DZ_MAX_M, (regime, res)
        assert r["dxy_p95_m"] <= DXY_MAX_M, (regime, res)


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_px4_ekf2_within_10_cm_vertically_20_cm_horizontally(
    tmp_path: Path, tool: Callable[[str], ModuleType]
) -> None:
    # lockstep: origin at ~1 s, converged from ~11 s. When the companion's heartbeat comes (in
    # sim time) depends on how fast PX4 boots in wall time, so ARM waits for 22 s: the ground
    # regime is then at least 11 s long, and the hover (take-off ~23 s, SET_JOINT) ends ~35 s.
    s = apply_overrides(load_case(3).override({"mission.arm_not_before_s": 22.0}), duration_s=36.0)
    out = tmp_path / "px4"
    run(s, out, autopilot="px4", record=False, until="plant", wall_timeout_s=110.0)
    res = tool("estimator_accuracy").firmware_accuracy(out)
    assert res["firmware"] == "px4"
    _assert_bounds(res)


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_ardupilot_ekf3_within_10_cm_vertically_20_cm_horizontally(
    tmp_path: Path, tool: Callable[[str], ModuleType]
) -> None:
    # paced at 2x real time: ArduPilot arms (and starts its log) at ~41 s, hovers until ~54 s
    s = apply_overrides(load_case(3), duration_s=56.0)
    out = tmp_path / "ap"
    run(
        s,
        out,
        autopilot="ardupilot",
        realtime=True,
        speed=2.0,
        record=False,
        until="plant",
        wall_timeout_s=110.0,
    )
    res = tool("estimator_accuracy").firmware_accuracy(out)
    assert res["firmware"] == "ardupilot"
    _assert_bounds(res)
