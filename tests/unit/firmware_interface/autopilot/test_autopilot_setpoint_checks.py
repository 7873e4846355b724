"""udt-autopilot refuses and counts a setpoint with a non-finite field it would use (issue 13
item 2): NaN body rates had become full-rate demands through the rate limit's min / max. A NaN
in a field the type_mask ignores is no demand and passes, as common.xml's masks mean."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.autopilot import offboard_api as oa
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case

NAN = math.nan
ATT_IGNORE = mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
RATES_IGNORE = 7  # roll, pitch and yaw rate ignore bits


@pytest.fixture
def server() -> Iterator[oa.OffboardServer]:
    ap = Autopilot(load_case(3))
    link = Link("udpout:127.0.0.1:9", source_system=1, source_component=1)
    srv = oa.OffboardServer(ap, link, {}, "offboard")
    yield srv
    link.close()
    ap.close()


def _att(mask: int, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust=0.5):
    return mav.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), *rates, thrust)


@pytest.mark.parametrize(
    "msg",
    [
        _att(ATT_IGNORE, rates=(NAN, 0.0, 0.0)),  # the attack: NaN body rates in use
        _att(RATES_IGNORE, q=(NAN, 0.0, 0.0, 0.0)),
        _att(RATES_IGNORE, thrust=math.inf),
    ],
)
def test_a_used_non_finite_field_is_refused_and_counted(server: oa.OffboardServer, msg) -> None:
    before = server.ap.sp.thrust, server.ap.sp.rates
    server._on_attitude_target(msg)
    assert server.setpoints_rejected == 1
    assert (server.ap.sp.thrust, server.ap.sp.rates) == before  # nothing of it was taken


def test_nan_in_an_ignored_field_is_no_demand(server: oa.OffboardServer) -> None:
    server._on_attitude_target(_att(RATES_IGNORE, rates=(NAN, NAN, NAN), thrust=0.42))
    assert server.setpoints_rejected == 0
    assert server.ap.sp.thrust == pytest.approx(0.42)


def test_a_position_target_with_nan_in_use_is_refused(server: oa.OffboardServer) -> None:
    # type_mask 0b110111111000: position only
    pos_only = 0b110111111000
    bad = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, pos_only, 0.0, NAN, -1.0, *([NAN] * 8)
    )
    good = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, pos_only, 0.0, 0.5, -1.0, *([NAN] * 8)
    )
    server._on_position_target(bad)
    assert server.setpoints_rejected == 1
    server._on_position_target(good)
    assert server.setpoints_rejected == 1 and server.ap.sp.pos == (0.0, 0.5, -1.0)
