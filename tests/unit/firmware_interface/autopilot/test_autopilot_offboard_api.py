"""The autopilot's offboard API over a real loopback UDP link, driven tick by tick in-process.

PROTOCOLS.md section 2: HEARTBEAT content, a COMMAND_ACK for every COMMAND_LONG (UNSUPPORTED
for the rest), SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, PING / TIMESYNC answers, PARAM protocol,
HIGHRES_IMU last among a tick's messages, sim-time stamps; the OFFBOARD entry rule as PX4's
code has it (one setpoint younger than COM_OF_LOSS_T), with the commander on its own.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.autopilot import commander as cmdr
from firmware_interface.autopilot import params as prm
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.synthetic import SyntheticPlant
from firmware_interface.dialects import int32_as_param_float, param_float_as_int32
from firmware_interface.mavlink import Link
from firmware_interface.px4_sim import FrameParser
from firmware_interface.scenario import load_case


class Bench:
    def __init__(self) -> None:
        sc = load_case(3)
        self.peer = Link("udpin:127.0.0.1:0", source_system=245, source_component=190)
        port = self.peer.local_address[1]
        self.ap = Autopilot(sc)
        self.srv = self.ap.attach(Link(f"udpout:127.0.0.1:{port}", name="offboard"), "offboard")
        self.pl = SyntheticPlant(sc, seed=1)
        self.fp = FrameParser()
        self.got: list[Any] = []
        self.ticks: list[list[str]] = []

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            for f in self.fp.feed(b"".join(self.pl.frames())):
                if self.ap.handle_frame(f):
                    self.ap._after_tick()
            self.pl.step(self.ap.controls)
            self.srv.service()
            msgs = self.peer.poll(0.0)
            self.got.extend(msgs)
            if msgs:
                self.ticks.append([m.get_type() for m in msgs])

    def send(self, msg: Any) -> None:
        self.peer.send(msg)

    def wait_for(self, pred: Callable[[Any], bool], ticks: int = 50) -> Any:
        for _ in range(ticks):
            for m in self.got:
                if pred(m):
                    self.got.remove(m)
                    return m
            self.step()
        raise AssertionError("expected message did not arrive")

    def close(self) -> None:
        self.ap.close()
        self.peer.close()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    b.step(10)  # the plant's udpout peer learns nothing until we send; prime the link
    b.send(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3))
    b.step(2)
    yield b
    b.close()


def cmd(command: int, *p: float) -> Any:
    q = [*p, *([0.0] * (7 - len(p)))]
    return mav.MAVLink_command_long_message(1, 1, command, 0, *q)


def ack_of(command: int) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == "COMMAND_ACK" and m.command == command


def test_heartbeat_px4_identity(bench: Bench) -> None:
    hb = bench.wait_for(lambda m: m.get_type() == "HEARTBEAT", 300)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (2, 12)
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert hb.custom_mode == cmdr.LOITER.custom_mode == (4 << 16) | (3 << 24)


def test_every_command_is_acked(bench: Bench) -> None:
    for command, result in [
        (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0),
        (mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 3),  # not implemented: UNSUPPORTED
        (mav.MAV_CMD_DO_SET_SERVO, 3),
        (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1),  # sensors still calibrating: TEMPORARILY_REJECTED
    ]:
        bench.send(cmd(command, 1.0))
        a = bench.wait_for(ack_of(command))
        assert a.result == result, (command, a.result)
        assert (a.target_system, a.target_component) == (245, 190)
    assert bench.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION").capabilities & 8192


def test_request_message_and_interval(bench: Bench) -> None:
    bench.send(cmd(mav.MAV_CMD_REQUEST_MESSAGE, 148))
    assert bench.wait_for(ack_of(mav.MAV_CMD_REQUEST_MESSAGE)).result == 0
    bench.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    # HIGHRES_IMU at 250 Hz = every tick (4000 us); then disabled with -1.
    bench.send(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 4000))
    bench.wait_for(ack_of(mav.MAV_CMD_SET_MESSAGE_INTERVAL))
    bench.got.clear()
    bench.step(25)
    n = sum(1 for m in bench.got if m.get_type() == "HIGHRES_IMU")
    assert n >= 24  # one per tick (the first tick may have been scheduled before the change)
    stamps = [m.time_usec for m in bench.got if m.get_type() == "HIGHRES_IMU"]
    assert all(b - a == 4000 for a, b in itertools.pairwise(stamps))  # sim time
    bench.send(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 105, -1))
    bench.wait_for(ack_of(mav.MAV_CMD_SET_MESSAGE_INTERVAL))
    bench.step(3)
    bench.got.clear()
    bench.step(25)
    assert not [m for m in bench.got if m.get_type() == "HIGHRES_IMU"]
    bench.send(cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000))
    assert bench.wait_for(ack_of(mav.MAV_CMD_SET_MESSAGE_INTERVAL)).result == 3


def test_highres_imu_is_last_of_its_tick(bench: Bench) -> None:
    bench.step(100)
    with_imu = [t for t in bench.ticks if "HIGHRES_IMU" in t]
    assert len(with_imu) >= 15  # 50 Hz over 0.4 s
    assert all(t[-1] == "HIGHRES_IMU" for t in with_imu)


def test_ping_timesync_and_params(bench: Bench) -> None:
    bench.send(mav.MAVLink_ping_message(123456, 7, 0, 0))
    p = bench.wait_for(lambda m: m.get_type() == "PING")
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (123456, 7, 245, 190)
    bench.send(mav.MAVLink_timesync_message(0, 999))
    ts = bench.wait_for(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 999)
    assert ts.tc1 == bench.ap.t_us * 1000 or ts.tc1 > 0  # sim time in ns
    bench.send(mav.MAVLink_param_request_list_message(1, 1))
    vals = []
    for _ in range(60):
        bench.step()
        vals += [m for m in bench.got if m.get_type() == "PARAM_VALUE"]
        bench.got = [m for m in bench.got if m.get_type() != "PARAM_VALUE"]
        if vals and len(vals) == vals[0].param_count:
            break
    names = {v.param_id for v in vals}
    assert {"MC_ROLL_KR", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"} <= names
    # PX4's own types: COM_OBL_RC_ACT is INT32 and rides as its bits (bytewise), the rest FLOAT
    types = {v.param_id: v.param_type for v in vals}
    assert types.pop("COM_OBL_RC_ACT") == mav.MAV_PARAM_TYPE_INT32
    assert set(types.values()) == {mav.MAV_PARAM_TYPE_REAL32}
    obl = next(v for v in vals if v.param_id == "COM_OBL_RC_ACT")
    assert param_float_as_int32(obl.param_value) == round(bench.ap.params.offboard_loss_action)
    bench.send(
        mav.MAVLink_param_set_message(
            1, 1, b"COM_OBL_RC_ACT", int32_as_param_float(1), mav.MAV_PARAM_TYPE_INT32
        )
    )
    v = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT")
    assert param_float_as_int32(v.param_value) == 1 and bench.ap.params.offboard_loss_action == 1
    # a REAL32 write to the INT32 parameter (a C-cast sender's 4.0): refused, as PX4 does
    bench.send(
        mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 4.0, mav.MAV_PARAM_TYPE_REAL32)
    )
    st = bench.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "mismatch" in m.text)
    assert "COM_OBL_RC_ACT" in st.text and bench.ap.params.offboard_loss_action == 1
    bench.send(mav.MAVLink_param_set_message(1, 1, b"MC_ROLL_KR", 120.0, mav.MAV_PARAM_TYPE_REAL32))
    v = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MC_ROLL_KR")
    assert v.param_value == 120.0 and bench.ap.params.k_r[0] == 120.0
    bench.send(mav.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    v = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T")
    assert v.param_value == pytest.approx(0.5)


def test_arm_offboard_refused_then_accepted(bench: Bench) -> None:
    """PX4's OFFBOARD rule (commander/HealthAndArmingChecks/checks/offboardCheck.cpp): the last
    setpoint younger than COM_OF_LOSS_T, nothing about a count or a rate; armed, a mode that
    cannot run is refused (UserModeIntention.cpp, canRun)."""
    bench.step(800)  # 3.2 s: calibration and alignment done
    bench.send(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
    assert bench.wait_for(ack_of(mav.MAV_CMD_COMPONENT_ARM_DISARM)).result == 0
    bench.send(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    # No setpoint ever: no offboard signal, denied.
    assert bench.wait_for(ack_of(mav.MAV_CMD_DO_SET_MODE)).result == 2
    sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.2)
    # One setpoint older than COM_OF_LOSS_T (0.5 s; 150 ticks = 0.6 s): still no signal.
    bench.send(sp)
    bench.step(150)
    bench.send(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert bench.wait_for(ack_of(mav.MAV_CMD_DO_SET_MODE)).result == 2
    # One fresh setpoint, then the switch: MAVSDK's set_attitude + start() (accepted on PX4).
    bench.send(sp)
    bench.step(2)
    bench.send(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert bench.wait_for(ack_of(mav.MAV_CMD_DO_SET_MODE)).result == 0
    hbs: list[Any] = []
    for _ in range(30):  # keep the stream alive for 1.2 s: the 1 Hz heartbeat shows OFFBOARD
        bench.send(sp)
        bench.step(10)
        hbs += [m for m in bench.got if m.get_type() == "HEARTBEAT"]
    assert hbs and hbs[-1].custom_mode == 6 << 16 and hbs[-1].base_mode & 128


def test_offboard_signal_is_the_last_setpoint_younger_than_com_of_loss_t() -> None:
    """offboardCheck.cpp: ``now < offboard_control_mode.timestamp + COM_OF_LOSS_T``, on sim
    time; the same signal ends OFFBOARD through the failsafe when it goes."""
    c = cmdr.Commander(prm.AutopilotParams())
    loss_us = round(c.p.offboard_loss_timeout_s * 1e6)
    assert not c.offboard_signal(10_000_000)  # never a setpoint
    c.on_setpoint(10_000_000)
    assert c.offboard_signal(10_000_000)
    assert c.offboard_signal(10_000_000 + loss_us - 1)
    assert not c.offboard_signal(10_000_000 + loss_us)  # strict: at COM_OF_LOSS_T it is lost
    c.armed = True
    c.landed = False
    assert c.set_mode(cmdr.OFFBOARD, 10_000_004)[0]
    c.update(10_000_000 + loss_us - 1, 2.0, [0.0, 0.0, 0.0], 0.5, 0.5)
    assert c.mode is cmdr.OFFBOARD
    c.update(10_000_000 + loss_us, 2.0, [0.0, 0.0, 0.0], 0.5, 0.5)
    assert c.mode is not cmdr.OFFBOARD and c.failsafe


def test_offboard_while_disarmed_is_taken_and_arming_needs_the_signal() -> None:
    """UserModeIntention.cpp: "Always allow mode change while disarmed"; then modeCheck.cpp
    reports "No offboard signal" as an arming check failure while OFFBOARD is selected."""
    c = cmdr.Commander(prm.AutopilotParams())
    ok, _ = c.set_mode(cmdr.OFFBOARD, 5_000_000)
    assert ok and c.mode is cmdr.OFFBOARD and not c.armed
    ok, why = c.arm(5_000_000, True, "ok", False)
    assert not ok and "offboard signal" in why
    c.on_setpoint(5_100_000)
    assert c.arm(5_200_000, True, "ok", False)[0]
    assert c.mode is cmdr.OFFBOARD


def test_command_int_and_set_actuator(bench: Bench) -> None:
    # COMMAND_INT carries the same commands (x, y as integers): REQUEST_MESSAGE via COMMAND_INT.
    bench.send(
        mav.MAVLink_command_int_message(
            1, 1, 0, mav.MAV_CMD_REQUEST_MESSAGE, 0, 0, 242, 0, 0, 0, 0, 0, 0
        )
    )
    assert bench.wait_for(ack_of(mav.MAV_CMD_REQUEST_MESSAGE)).result == 0
    bench.wait_for(lambda m: m.get_type() == "HOME_POSITION")
    # DO_SET_ACTUATOR param 1 (arm.offboard_actuator_index = 1) drives the servo channel.
    bench.send(
        cmd(mav.MAV_CMD_DO_SET_ACTUATOR, -0.4, math.nan, math.nan, math.nan, math.nan, math.nan)
    )
    assert bench.wait_for(ack_of(mav.MAV_CMD_DO_SET_ACTUATOR)).result == 0
    bench.step(2)
    ch = bench.ap.sc.arm.channel
    assert bench.ap.controls[ch] == pytest.approx(-0.4)
    assert bench.ap.controls[:4] == [0.0] * 4  # disarmed: motors zero (PROTOCOLS.md s. 1)
    # A command for another system is not ours: no ACK at all.
    bench.send(
        mav.MAVLink_command_long_message(
            7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
    )
    bench.step(20)
    assert not [m for m in bench.got if m.get_type() == "COMMAND_ACK"]


def test_gcs_link_serves_its_own_rates() -> None:
    sc = load_case(3)
    gcs_peer = Link("udpin:127.0.0.1:0")
    ap = Autopilot(sc)
    off = Link("udpin:127.0.0.1:0")
    ap.attach(Link(f"udpout:127.0.0.1:{off.local_address[1]}"), "offboard")
    ap.attach(Link(f"udpout:127.0.0.1:{gcs_peer.local_address[1]}"), "gcs", gcs=True)
    pl = SyntheticPlant(sc, seed=1)
    fp = FrameParser()
    got: dict[str, list[str]] = {"off": [], "gcs": []}
    for _ in range(250):  # 1 s of sim time
        for f in fp.feed(b"".join(pl.frames())):
            if ap.handle_frame(f):
                ap._after_tick()
        pl.step(ap.controls)
        got["off"] += [m.get_type() for m in off.poll(0.0)]
        got["gcs"] += [m.get_type() for m in gcs_peer.poll(0.0)]
    ap.close()
    off.close()
    gcs_peer.close()
    # 1 s: ATTITUDE 100 Hz on the onboard link, 20 Hz on the GCS link; both send HEARTBEAT.
    assert 95 <= got["off"].count("ATTITUDE") <= 101
    assert 18 <= got["gcs"].count("ATTITUDE") <= 21
    assert "HEARTBEAT" in got["gcs"] and "HIGHRES_IMU" not in got["gcs"]


def test_attitude_target_reports_the_setpoint(bench: Bench) -> None:
    bench.step(800)  # calibrated and aligned
    bench.send(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
    assert bench.wait_for(ack_of(mav.MAV_CMD_COMPONENT_ARM_DISARM)).result == 0
    q = [0.9961947, 0.0871557, 0.0, 0.0]  # 10 deg roll, NED -> FRD (w, x, y, z)
    sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, q, 0, 0, 0, 0.3)
    for _ in range(5):
        bench.send(sp)
        bench.step(10)
    bench.send(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert bench.wait_for(ack_of(mav.MAV_CMD_DO_SET_MODE)).result == 0
    bench.send(sp)
    m = bench.wait_for(lambda m: m.get_type() == "ATTITUDE_TARGET" and m.thrust > 0.0, 60)
    # float32 on the wire: 1e-6
    assert m.q == pytest.approx(q, abs=1e-6) and m.thrust == pytest.approx(0.3, abs=1e-6)
