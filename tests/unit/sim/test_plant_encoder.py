"""The PX4 tick encoder of the bridge (sim.bridge.Px4Encoder): which messages go in a tick,
decoded with pymavlink (PROTOCOLS.md section 1, docs/INTERFACES.md)."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mav

from firmware_interface.px4_sim import MavlinkPacker
from firmware_interface.scenario import load_case
from sim.bridge import Px4Encoder
from sim.plant import Plant


def _decode(data: bytes) -> list[mav.MAVLink_message]:
    rx = mav.MAVLink(None)
    out = rx.parse_buffer(data) or []
    assert all(m.get_type() != "BAD_DATA" for m in out)
    return out


def test_tick_contents_over_one_second_with_mocap_on() -> None:
    sc = load_case(3).override({"sensors.mocap_rate_hz": 50.0})
    plant = Plant(sc, np.random.default_rng(2))
    try:
        enc = Px4Encoder(plant, MavlinkPacker(1, 200))
        enc.set_state_interval(0)  # 0 = the default interval (5000 us)
        counts: dict[str, int] = {}
        for _ in range(250):
            plant.step([0.0] * 4, 0.0)
            msgs = _decode(enc.tick())
            assert msgs[0].get_type() == "HIL_SENSOR"  # the tick starts with its sensors
            assert msgs[0].time_usec == plant.time_us
            for m in msgs:
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        # rates: IMU 250, GPS 10, state at 5000 us over 4000 us ticks (200 Hz), joint 50; the
        # mocap pose goes to the companion (sim/mocap.py), never over the simulator link
        assert counts["HIL_SENSOR"] == 250 and abs(counts["HIL_GPS"] - 10) <= 1
        assert abs(counts["HIL_STATE_QUATERNION"] - 200) <= 2
        assert abs(counts["NAMED_VALUE_FLOAT"] - 50) <= 1 and "ODOMETRY" not in counts
        enc.set_state_interval(-1)  # -1 switches it off
        for _ in range(10):
            plant.step([0.0] * 4, 0.0)
            assert not [m for m in _decode(enc.tick()) if m.get_type() == "HIL_STATE_QUATERNION"]
    finally:
        plant.close()


def test_fast_geodetic_matches_frames() -> None:
    from firmware_interface import frames
    from sim.bridge import ned_to_geodetic_fast

    rng = np.random.default_rng(0)
    for ned in [(0.0, 0.0, 0.0), *rng.uniform(-500.0, 500.0, (20, 3)).tolist()]:
        ref = frames.ned_to_geodetic(ned, 47.397742, 8.545594, 488.0)
        # the same formulas in floats instead of numpy: equal to rounding (1e-12 deg ~ 0.1 um)
        np.testing.assert_allclose(
            ned_to_geodetic_fast(*ned, 47.397742, 8.545594, 488.0), ref, atol=1e-12
        )
