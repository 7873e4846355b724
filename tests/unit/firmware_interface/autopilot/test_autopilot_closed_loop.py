"""The autopilot closed-loop in-process against the synthetic rigid-body plant (no sockets).

Estimator, commander, controllers and mixer together: arming checks, OFFBOARD entry rules,
attitude hold in a climb, the offboard-loss failsafe (hold and land), landing and auto-disarm.
The project's PyBullet plant is flown by tests/integration/test_autopilot_*.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface import frames
from firmware_interface.autopilot import commander as cmdr
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.synthetic import SyntheticPlant
from firmware_interface.px4_sim import FrameParser
from firmware_interface.scenario import Scenario, load_case


class Rig:
    def __init__(self, sc: Scenario, seed: int = 3) -> None:
        self.ap = Autopilot(sc)
        self.pl = SyntheticPlant(sc, seed=seed)
        self.fp = FrameParser()
        self.max_tilt_deg = 0.0

    def run(self, seconds: float, sp: object | None = None, every: int = 5) -> None:
        for k in range(round(seconds * 250)):
            for f in self.fp.feed(b"".join(self.pl.frames())):
                self.ap.handle_frame(f)
            if sp is not None and k % every == 0:
                self.ap.on_attitude_target(sp)
            self.pl.step(self.ap.controls)
            self.max_tilt_deg = max(self.max_tilt_deg, self.tilt_deg())

    def tilt_deg(self) -> float:
        return math.degrees(math.acos(max(-1.0, min(1.0, self.pl.R[2, 2]))))

    def run_until(
        self, cond: Callable[[], bool], timeout_s: float, sp: object | None = None
    ) -> float:
        t0 = self.pl.t_us
        while not cond():
            assert (self.pl.t_us - t0) * 1e-6 < timeout_s, "condition not reached in sim time"
            self.run(0.004, sp)
        return (self.pl.t_us - t0) * 1e-6


def att_sp(roll_deg: float, thrust: float) -> object:
    q = frames.rot_to_quat(frames.euler_to_rot(math.radians(roll_deg), 0.0, 0.0))
    return mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(q), 0.0, 0.0, 0.0, thrust)


@pytest.fixture
def rig() -> Rig:
    return Rig(load_case(3))


def test_arming_checks_then_offboard_climb_holds_attitude(rig: Rig) -> None:
    ap = rig.ap
    rig.run(0.5)
    ok, why = ap.cmd_arm(False)
    assert (
        not ok and "calibration" in why
    ) or "aligned" in why  # too early: sensors still settling
    rig.run(2.5)
    assert ap.arming_checks() == (True, "ok")
    assert ap.cmd_arm(False)[0]
    hover = ap.pos_ctl.hover_u
    # Armed and no setpoint yet: no offboard signal, OFFBOARD refused (offboardCheck.cpp).
    assert not ap.cmd_set_mode(cmdr.OFFBOARD)[0]
    climb = att_sp(5.0, hover * 1.2)
    rig.run(0.5, climb)
    assert ap.cmd_set_mode(cmdr.OFFBOARD)[0]
    rig.run(2.0, climb)
    assert rig.pl.p[2] < -1.0  # climbed (NED: up is negative)
    errs = []
    hold = att_sp(5.0, hover)
    for _ in range(40):
        rig.run(0.05, hold)
        roll, pitch, _ = frames.rot_to_euler(rig.pl.R)
        errs.append(math.hypot(math.degrees(roll) - 5.0, math.degrees(pitch)))
    # Truth within 2 deg of the command (issue 4); the estimator is good to a few tenths.
    assert max(errs) < 2.0, max(errs)
    a_rms, p_rms, n = ap.estimator_report()
    assert n > 0 and a_rms < 1.0 and p_rms < 0.5


@pytest.mark.parametrize("action", ["land", "hold"])
def test_offboard_loss_failsafe(action: str) -> None:
    sc = load_case(3).override({"autopilot.offboard_loss_action": action})
    rig = Rig(sc)
    ap = rig.ap
    rig.run(3.0)
    assert ap.cmd_arm(False)[0]
    hover = ap.pos_ctl.hover_u
    climb = att_sp(0.0, hover * 1.25)
    rig.run(0.5, climb)
    assert ap.cmd_set_mode(cmdr.OFFBOARD)[0]
    rig.run(1.5, climb)
    rig.run(1.0, att_sp(3.0, hover))
    rig.max_tilt_deg = 0.0
    # Stop the stream: the mode changes within the timeout plus one control period (4 ms)
    # (the last setpoint was sent up to 5 ticks before the stream stopped).
    t_last = ap.commander.last_setpoint_us
    assert t_last is not None
    rig.run_until(lambda: ap.commander.mode is not cmdr.OFFBOARD, 2.0)
    dt_s = (ap.t_us - t_last) * 1e-6
    assert dt_s <= sc.autopilot.offboard_loss_timeout_s + 0.004 + 1e-9
    want = cmdr.LAND if action == "land" else cmdr.LOITER
    assert ap.commander.mode is want and ap.commander.failsafe
    if action == "hold":
        z0 = rig.pl.p[2]
        rig.run(6.0)
        assert abs(rig.pl.p[2] - z0) < 1.5  # held its height (it was climbing when cut)
        assert np.linalg.norm(rig.pl.v) < 0.3  # and came to rest
    else:
        rig.run_until(lambda: not ap.commander.armed, 30.0)
        assert rig.pl.p[2] > -0.05  # on the ground
    assert rig.max_tilt_deg < 30.0, rig.max_tilt_deg


def test_position_target_hold(rig: Rig) -> None:
    """SET_POSITION_TARGET_LOCAL_NED: take off to 2 m and hold a point (PX4 type_mask)."""
    ap = rig.ap
    rig.run(3.0)
    assert ap.cmd_arm(False)[0]
    # position only: ignore velocity (8|16|32), acceleration (64|128|256), yaw rate (2048)
    tm = 8 | 16 | 32 | 64 | 128 | 256 | 2048
    sp = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, tm, 0.5, -0.3, -2.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0
    )
    for _ in range(3):
        ap.on_position_target(sp)
        rig.run(0.2)
    assert ap.cmd_set_mode(cmdr.OFFBOARD)[0]
    for _ in range(60):
        ap.on_position_target(sp)
        rig.run(0.1)
    # GPS-grade estimate (0.2 m noise filtered) and a PI velocity loop: within 0.3 m.
    np.testing.assert_allclose(rig.pl.p, [0.5, -0.3, -2.0], atol=0.3)
    assert np.linalg.norm(rig.pl.v) < 0.3


def test_actuator_frame_matches_px4_sim_packer() -> None:
    from firmware_interface.autopilot.sim_side import pack_actuator_controls
    from firmware_interface.px4_sim import MavlinkPacker

    a, b = MavlinkPacker(1, 1), MavlinkPacker(1, 1)
    for armed, c in [(True, [0.5, 0.4, 0.3, 0.2, -0.7, *([0.0] * 11)]), (False, [0.0] * 16)]:
        mode = 129 if armed else 1
        # byte for byte, including the sequence number
        assert pack_actuator_controls(a, 987654321, c, armed) == b.hil_actuator_controls(
            987654321, c, mode, 1
        )


def test_sim_side_split_matches_parser() -> None:
    """The autopilot's reads give the same frames as px4_sim.FrameParser fed the whole stream,
    across split reads and with garbage and a corrupted frame in between (counted)."""
    from firmware_interface.autopilot.sim_side import SimConnection

    pl = SyntheticPlant(load_case(3), seed=4)
    stream = b""
    for _ in range(60):
        stream += b"".join(pl.frames())
        pl.step([0.0] * 16)
    bad = bytearray(b"".join(pl.frames()))
    bad[20] ^= 0xFF  # CRC-corrupt the first frame of this tick
    data = stream[:3000] + b"\x01\x02garbage\xfd" + bytes(bad) + stream[3000:]
    want = FrameParser().feed(data)
    conn = SimConnection("tcp:127.0.0.1:1")
    got = []
    for k in range(0, len(data), 97):  # arbitrary TCP segmentation
        got += conn._split(data[k : k + 97])
    assert got == want
    assert conn.parser.bad_crc >= 1


def test_a_hil_sensor_that_jumps_in_time_or_is_not_finite_is_dropped_and_counted(rig: Rig) -> None:
    """Issue 13: no single packet is trusted. A HIL_SENSOR stamped 2^62, one that goes back in
    time, a duplicate and one with a NaN gyro do not tick the loop (no answer, no clock jump)."""
    from firmware_interface.px4_sim import Frame, MavlinkPacker

    rig.run(1.0)
    t0, ticks0 = rig.ap.t_us, rig.ap.ticks
    last = rig.ap.last_sensor
    assert last is not None
    packer, fp = MavlinkPacker(1, 1), FrameParser()

    def frame(**over: object) -> Frame:
        s = last._replace(**over)
        data = packer.hil_sensor(
            s.time_usec, s.acc_frd, s.gyro_frd, s.mag_frd_gauss, s.abs_pressure_hpa,
            s.diff_pressure_hpa, s.pressure_alt_m, s.temperature_c, s.fields_updated,
        )  # fmt: skip
        (f,) = fp.feed(data)
        return f

    forged = [
        frame(time_usec=2**62),  # far ahead
        frame(time_usec=t0 - 4000),  # back in time
        frame(time_usec=t0),  # a duplicate of the last one
        frame(time_usec=t0 + 4000, gyro_frd=(math.nan, 0.0, 0.0)),
        frame(time_usec=t0 + 4000, acc_frd=(math.inf, 0.0, -9.8)),
    ]
    for f in forged:
        assert rig.ap.handle_frame(f) is False
    assert (rig.ap.t_us, rig.ap.ticks, rig.ap.sensor_dropped) == (t0, ticks0, len(forged))
    rig.run(0.2)  # the plant's own samples go on ticking it
    assert rig.ap.ticks == ticks0 + 50 and rig.ap.sensor_dropped == len(forged)


def test_a_plant_that_closes_before_the_answer_still_gets_the_tick_finished(
    tmp_path: Path,
) -> None:
    """The plant ends a run right after its last sample: the answer to it may find the link
    closed. The tick is finished all the same (the frames after the HIL_SENSOR, the records),
    so the records do not depend on when the close came; the next read reports the end."""
    import socket

    from firmware_interface.autopilot.sim_side import SimClosedError, SimConnection

    MSG_HIL_SENSOR = mav.MAVLINK_MSG_ID_HIL_SENSOR
    sc = load_case(3)
    ap = Autopilot(sc, record_to=str(tmp_path / "autopilot.jsonl"))
    pl = SyntheticPlant(sc, seed=3)
    plant_end, ap_end = socket.socketpair()
    conn = SimConnection("tcp:127.0.0.1:1")
    ap_end.setblocking(False)
    conn.attach(ap_end)
    ap.start(conn)
    fp = FrameParser()
    for _ in range(20):  # the last packet holds truth: HIL_STATE_QUATERNION every 5 ms
        packet = fp.feed(b"".join(pl.frames()))
        pl.step(ap.controls)
    sensor = [f for f in packet if f.msgid == MSG_HIL_SENSOR]
    rest = [f for f in packet if f.msgid != MSG_HIL_SENSOR]
    assert sensor and rest
    ap.truth_q = None
    plant_end.close()  # gone before the answer: its send fails
    ap.process(sensor + rest)  # the real plant's order: the sample, then the packet's others
    assert conn.lost is not None and ap.truth_q is not None  # the truth after it was taken
    with pytest.raises(SimClosedError):
        conn.read()
    ap.close()
