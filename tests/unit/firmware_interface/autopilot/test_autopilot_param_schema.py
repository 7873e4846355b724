"""One schema for the simulated autopilot's parameters: the scenario's [autopilot] section.

The PARAM protocol table (PX4-style names, ranges, degrees, INT32) comes from the scenario
fields' ``px4=`` metadata; the run-time AutopilotParams has no defaults of its own.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.autopilot import params as prm
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.dialects import param_float_as_int32
from firmware_interface.mavlink import Link
from firmware_interface.scenario import AutopilotConfig, Scenario

# What MAVProxy and QGroundControl read from udt-autopilot (tests/system/...mavproxy.py).
NAMES = [
    *("MC_ROLL_KR", "MC_PITCH_KR", "MC_YAW_KR", "MC_ROLL_KW", "MC_PITCH_KW", "MC_YAW_KW"),
    *("MC_ROLL_KI", "MC_PITCH_KI", "MC_YAW_KI", "MC_ATT_I_LIM", "MC_RATE_MAX"),
    *("MPC_TILTMAX_AIR", "MPC_X_P", "MPC_Y_P", "MPC_Z_P"),
    *("MPC_X_VEL_P", "MPC_Y_VEL_P", "MPC_Z_VEL_P", "MPC_X_VEL_I", "MPC_Y_VEL_I", "MPC_Z_VEL_I"),
    *("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX", "MPC_THR_HOVER", "MPC_LAND_SPEED", "MIS_TAKEOFF_ALT"),
    *("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT", "ATT_W_ACC"),
    *("EKF_POS_GAIN", "EKF_VEL_GAIN", "EKF_ABIAS_GAIN"),
]
KI = ("MC_ROLL_KI", "MC_PITCH_KI", "MC_YAW_KI")
SPEC = {s.name: s for s in prm.PARAM_TABLE}


def px4_fields() -> list[dataclasses.Field[Any]]:
    """The [autopilot] fields that carry a PARAM protocol parameter."""
    return [f for f in dataclasses.fields(AutopilotConfig) if f.metadata["px4"]]


def wire_of(meta: Any, value: Any) -> list[float]:
    """A scenario value as the wire values of its parameters."""
    if meta["px4_enum"] is not None:
        return [float(meta["px4_enum"].index(value))]
    return [float(v) for v in value] if isinstance(value, tuple) else [float(value)]


def in_range(meta: Any, frac: float) -> Any:
    """A valid scenario value other than the default: ``frac`` of the way through the range."""
    if meta["px4_enum"] is not None:
        return "hold"
    lo, hi = meta["min"], meta["max"]
    if meta["length"] is None:
        return lo + frac * (hi - lo)
    return [lo + (frac + 0.1 * i) * (hi - lo) for i in range(meta["length"])]


def test_the_param_names_are_the_ground_stations_34() -> None:
    assert prm.param_names() == NAMES
    assert [n for n in NAMES if prm.param_is_integer(n)] == ["COM_OBL_RC_ACT"]


def test_every_param_is_a_scenario_field_with_its_range() -> None:
    covered: list[str] = []
    for f in px4_fields():
        meta = f.metadata
        assert len(meta["px4"]) == (meta["length"] or 1), f.name
        for name in meta["px4"]:
            s = SPEC[name]
            if meta["px4_enum"] is not None:
                assert (s.lo, s.hi, s.integer) == (0.0, len(meta["px4_enum"]) - 1, True)
                assert set(meta["px4_enum"]) == set(meta["choices"])
            else:
                assert (s.lo, s.hi, s.integer) == (meta["min"], meta["max"], False), name
            covered.append(name)
    # the values the [autopilot] section does not hold as such
    takeoff = prm.scenario_field("mission.takeoff_alt_m").metadata
    assert (SPEC["MIS_TAKEOFF_ALT"].lo, SPEC["MIS_TAKEOFF_ALT"].hi) == (
        takeoff["min"],
        takeoff["max"],
    )
    ratio, kw, kr = (
        prm.scenario_field(f"autopilot.{k}").metadata
        for k in ("att_k_i_ratio", "att_k_w", "att_k_r")
    )
    for name in KI:  # kI = ratio kW kR: any valid scenario's kI is in range
        assert (SPEC[name].lo, SPEC[name].hi) == (0.0, ratio["max"] * kw["max"] * kr["max"])
    assert sorted([*covered, "MIS_TAKEOFF_ALT", *KI]) == sorted(NAMES)


@pytest.mark.parametrize("frac", [None, 0.0, 0.37, 0.6])
def test_param_value_is_the_scenario_value(frac: float | None) -> None:
    """Every parameter's wire value is the scenario's, in its unit (degrees where PX4 has
    them), for the defaults and for overrides across the range."""
    over: dict[str, Any] = {}
    if frac is not None:
        over = {f"autopilot.{f.name}": in_range(f.metadata, frac) for f in px4_fields()}
        over["mission.takeoff_alt_m"] = in_range(
            prm.scenario_field("mission.takeoff_alt_m").metadata, frac
        )
        over["autopilot.att_k_i_ratio"] = frac
    sc = Scenario().override(over)
    p = prm.AutopilotParams.from_scenario(sc)
    for f in px4_fields():
        want = wire_of(f.metadata, getattr(sc.autopilot, f.name))
        got = [prm.get_param(p, n) for n in f.metadata["px4"]]
        assert got == pytest.approx(want, rel=1e-12), f.name
    assert prm.get_param(p, "MIS_TAKEOFF_ALT") == sc.mission.takeoff_alt_m
    a = sc.autopilot
    want_ki = [a.att_k_i_ratio * a.att_k_w[i] * a.att_k_r[i] for i in range(3)]
    assert [prm.get_param(p, n) for n in KI] == pytest.approx(want_ki, rel=1e-12)


def test_autopilot_params_have_no_defaults_of_their_own() -> None:
    for f in dataclasses.fields(prm.AutopilotParams):
        assert f.default is dataclasses.MISSING, f.name  # from the scenario only
    assert prm.AutopilotParams() == prm.AutopilotParams.from_scenario(Scenario())
    # the two schemas once disagreed here (80 / 16 against the scenario's 240 / 32)
    p = prm.AutopilotParams()
    assert p.k_r == list(AutopilotConfig().att_k_r) and p.k_w == list(AutopilotConfig().att_k_w)
    # mutable per instance: PARAM_SET on one autopilot leaves the next one's defaults
    prm.set_param(p, "MC_ROLL_KR", 1.0)
    assert prm.AutopilotParams().k_r[0] == AutopilotConfig().att_k_r[0]


def test_set_param_takes_the_scenario_range() -> None:
    p = prm.AutopilotParams()
    assert prm.set_param(p, "MPC_XY_VEL_MAX", 20.0) == 20.0
    with pytest.raises(prm.ParamError):
        prm.set_param(p, "MPC_XY_VEL_MAX", 20.5)
    with pytest.raises(prm.ParamError):
        prm.set_param(p, "MPC_TILTMAX_AIR", 90.0)  # the scenario's tilt_max_deg <= 89
    assert prm.set_param(p, "MPC_TILTMAX_AIR", 30.0) == pytest.approx(30.0, rel=1e-12)
    assert p.tilt_max_rad == pytest.approx(0.5235987755982988, rel=1e-12)  # radians inside


def test_param_value_reports_a_scenario_override() -> None:
    """PARAM_REQUEST_READ over a real loopback link answers with the scenario's values."""
    sc = Scenario().override(
        {
            "autopilot.att_k_r": [100.0, 110.0, 12.0],
            "autopilot.tilt_max_deg": 30.0,
            "autopilot.offboard_loss_action": "hold",
            "autopilot.vel_max_xy_m_s": 2.5,
        }
    )
    ap = Autopilot(sc)
    own = Link("udpin:127.0.0.1:0", name="offboard")
    srv = ap.attach(own, "offboard")
    peer = Link(f"udpout:127.0.0.1:{own.local_address[1]}", source_system=245, source_component=190)
    try:
        got: dict[str, float] = {}
        for name in ("MC_PITCH_KR", "MPC_TILTMAX_AIR", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX"):
            peer.send(mav.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
            for _ in range(100):
                srv.service(0.01)
                msgs = [m for m in peer.poll(0.01) if m.get_type() == "PARAM_VALUE"]
                if msgs:
                    got[msgs[0].param_id] = msgs[0].param_value
                    break
        assert got["MC_PITCH_KR"] == 110.0
        assert got["MPC_TILTMAX_AIR"] == pytest.approx(30.0, rel=1e-6)
        assert param_float_as_int32(got["COM_OBL_RC_ACT"]) == 0  # PX4's position hold
        assert got["MPC_XY_VEL_MAX"] == 2.5
    finally:
        ap.close()
        peer.close()
