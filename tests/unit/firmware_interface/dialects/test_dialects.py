"""PX4 and ArduPilot offboard dialects (PROTOCOLS.md sections 2 and 4; issue 5).

Every builder is sent through the link codec and decoded again, so the numbers are checked as
they are on the wire (float32 params, uint32 custom_mode)."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from firmware_interface.dialects import (
    ArduPilotDialect,
    DialectError,
    Px4Dialect,
    UnsupportedModeError,
    dialect_for_heartbeat,
    get_dialect,
    motor_outputs,
)
from firmware_interface.mavlink import Link, mavlink2
from firmware_interface.scenario import ArmConfig


@pytest.fixture
def wire() -> Iterator[Link]:
    link = Link("udpout:127.0.0.1:9", source_system=255, source_component=190)
    yield link
    link.close()


def roundtrip(wire: Link, msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    (got,) = wire.feed(wire.encode(msg))
    return got


PX4 = Px4Dialect()
APM = ArduPilotDialect()


# -- modes -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "custom_mode"),
    [
        # PROTOCOLS.md section 2: custom_mode = (main << 16) | (sub << 24)
        ("MANUAL", 1 << 16),
        ("ALTCTL", 2 << 16),
        ("POSCTL", 3 << 16),
        ("AUTO.LOITER", (4 << 16) | (3 << 24)),
        ("AUTO.LAND", (4 << 16) | (6 << 24)),
        ("ACRO", 5 << 16),
        ("OFFBOARD", 0x00060000),
        ("STABILIZED", 7 << 16),
    ],
)
def test_px4_custom_mode_numbers(wire: Link, name: str, custom_mode: int) -> None:
    assert PX4.encode_custom_mode(name) == custom_mode
    hb = roundtrip(wire, PX4.heartbeat(name, armed=True))
    assert hb.autopilot == 12 and hb.custom_mode == custom_mode
    assert hb.base_mode == 1 | 128
    assert PX4.decode_mode(hb) == name
    assert PX4.is_armed(hb)
    cmd = roundtrip(wire, PX4.set_mode(name))
    assert cmd.command == 176
    assert (cmd.param1, cmd.param2, cmd.param3) == (
        1.0,
        float((custom_mode >> 16) & 0xFF),
        float(custom_mode >> 24),
    )
    assert PX4.mode_from_set_mode(cmd.param1, cmd.param2, cmd.param3) == name


@pytest.mark.parametrize(
    ("name", "number"),
    # PROTOCOLS.md section 4 (ArduCopter mode numbers)
    [
        ("STABILIZE", 0),
        ("ALT_HOLD", 2),
        ("GUIDED", 4),
        ("LOITER", 5),
        ("LAND", 9),
        ("GUIDED_NOGPS", 20),
    ],
)
def test_ardupilot_mode_numbers(wire: Link, name: str, number: int) -> None:
    assert APM.encode_custom_mode(name) == number
    hb = roundtrip(wire, APM.heartbeat(name, armed=False))
    assert hb.autopilot == 3 and hb.custom_mode == number
    assert APM.decode_mode(hb) == name
    assert not APM.is_armed(hb)
    cmd = roundtrip(wire, APM.set_mode(name))
    assert (cmd.command, cmd.param1, cmd.param2) == (176, 1.0, float(number))
    assert APM.mode_from_set_mode(cmd.param1, cmd.param2, cmd.param3) == name


def test_offboard_mode_names() -> None:
    assert PX4.offboard_mode == "OFFBOARD"
    assert APM.offboard_mode == "GUIDED_NOGPS"
    assert (PX4.autopilot_id, APM.autopilot_id) == (12, 3)


def test_custom_mode_ignored_without_custom_mode_flag(wire: Link) -> None:
    """MAVSDK decodes custom_mode only when base_mode bit 0 is set (PROTOCOLS.md section 2)."""
    hb = roundtrip(wire, wire.mav.heartbeat_encode(2, 12, 128, 0x00060000, 4))
    assert PX4.decode_mode(hb) == "UNKNOWN"
    assert PX4.is_armed(hb)


def test_unknown_modes_are_typed_errors() -> None:
    with pytest.raises(UnsupportedModeError, match="OFFBOARD"):
        APM.set_mode("OFFBOARD")
    with pytest.raises(UnsupportedModeError):
        PX4.set_mode("GUIDED_NOGPS")
    with pytest.raises(UnsupportedModeError):
        PX4.mode_from_set_mode(1, 99, 0)
    assert PX4.decode_custom_mode(99 << 16).startswith("UNKNOWN")


def test_get_dialect_and_heartbeat_detection(wire: Link) -> None:
    assert isinstance(get_dialect("PX4"), Px4Dialect)
    assert isinstance(get_dialect("ardupilot"), ArduPilotDialect)
    with pytest.raises(DialectError, match="unsupported autopilot"):
        get_dialect("betaflight")
    hb = roundtrip(wire, APM.heartbeat("GUIDED", armed=True))
    d = dialect_for_heartbeat(hb)
    assert isinstance(d, ArduPilotDialect)
    assert tuple(d.target) == (255, 190)  # the sender of that heartbeat


# -- arming, streams -----------------------------------------------------------------------


@pytest.mark.parametrize("dialect", [PX4, APM], ids=["px4", "ardupilot"])
def test_arm_disarm(wire: Link, dialect: Px4Dialect | ArduPilotDialect) -> None:
    arm = roundtrip(wire, dialect.arm((1, 1)))
    assert (arm.command, arm.param1, arm.param2) == (400, 1.0, 0.0)
    forced = roundtrip(wire, dialect.arm(force=True))
    assert forced.param2 == 21196.0  # PROTOCOLS.md section 2 force-arm magic
    dis = roundtrip(wire, dialect.disarm(target=(3, 7)))
    assert (dis.param1, dis.target_system, dis.target_component) == (0.0, 3, 7)


@pytest.mark.parametrize("dialect", [PX4, APM], ids=["px4", "ardupilot"])
def test_message_interval_and_request(wire: Link, dialect: Px4Dialect | ArduPilotDialect) -> None:
    m = roundtrip(wire, dialect.set_message_interval(105, 250.0))
    assert (m.command, m.param1, m.param2) == (511, 105.0, 4000.0)
    assert roundtrip(wire, dialect.set_message_interval(105, 0)).param2 == -1.0  # stop
    assert roundtrip(wire, dialect.set_message_interval(105, None)).param2 == 0.0  # default
    with pytest.raises(DialectError):
        dialect.set_message_interval(105, -1.0)
    r = roundtrip(wire, dialect.request_message(148))
    assert (r.command, r.param1) == (512, 148.0)


# -- attitude setpoints --------------------------------------------------------------------

Q_TILT = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)  # 0.2 rad roll, NED -> FRD


@pytest.mark.parametrize("dialect", [PX4, APM], ids=["px4", "ardupilot"])
def test_attitude_target_type_mask_and_values(
    wire: Link, dialect: Px4Dialect | ArduPilotDialect
) -> None:
    m = roundtrip(wire, dialect.attitude_target(123_456, Q_TILT, 0.62))
    assert m.get_type() == "SET_ATTITUDE_TARGET"
    assert m.type_mask == 7  # ignore the three body rates, use attitude and thrust
    assert not m.type_mask & 64  # THROTTLE_IGNORE would be rejected by ArduPilot
    # float32 on the wire: 1e-7 relative
    assert m.q == pytest.approx(list(Q_TILT), abs=1e-7)
    assert m.thrust == pytest.approx(0.62, abs=1e-7)
    assert m.time_boot_ms == 123_456
    with_rates = roundtrip(wire, dialect.attitude_target(1, Q_TILT, 0.5, (0.1, -0.2, 0.3)))
    assert with_rates.type_mask == 0  # all rates used
    assert (with_rates.body_roll_rate, with_rates.body_yaw_rate) == pytest.approx((0.1, 0.3))


@pytest.mark.parametrize("dialect", [PX4, APM], ids=["px4", "ardupilot"])
@pytest.mark.parametrize("thrust", [-0.01, 1.01, math.nan, math.inf])
def test_thrust_out_of_range_is_refused(dialect: Px4Dialect, thrust: float) -> None:
    with pytest.raises(DialectError, match="thrust"):
        dialect.attitude_target(0, (1, 0, 0, 0), thrust)


def test_quaternion_must_be_unit_within_1e3(wire: Link) -> None:
    # PROTOCOLS.md section 4: ArduPilot requires |q| = 1 within 1e-3
    nearly = (1.0 + 0.9e-3, 0.0, 0.0, 0.0)
    m = roundtrip(wire, APM.attitude_target(0, nearly, 0.5))
    assert math.sqrt(sum(c * c for c in m.q)) == pytest.approx(1.0, abs=1e-6)  # normalized
    for bad in ((1.0 + 1.1e-3, 0, 0, 0), (0, 0, 0, 0), (1, 0, 0), (math.nan, 0, 0, 1)):
        with pytest.raises(DialectError):
            APM.attitude_target(0, bad, 0.5)
    with pytest.raises(DialectError, match="3 components"):
        PX4.attitude_target(0, (1, 0, 0, 0), 0.5, body_rates=(0.0, 0.0))


def test_ardupilot_thrust_param(wire: Link) -> None:
    p = roundtrip(wire, APM.ardupilot_thrust_params())
    assert p.get_type() == "PARAM_SET"
    assert p.param_id == "GUID_OPTIONS"
    assert p.param_value == 8.0  # bit 3: thrust is thrust (PROTOCOLS.md section 4)
    setup = APM.offboard_setup()
    assert [roundtrip(wire, m).param_id for m in setup] == ["GUID_OPTIONS", "ATC_ANGLE_BOOST"]
    # PX4 without an arm config: only the no-RC parameters (see test_offboard_setup_parameters).
    assert [m.param_id for m in PX4.offboard_setup()] == ["COM_RC_IN_MODE", "COM_RCL_EXCEPT"]


# -- arm servo -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Arm:
    offboard_actuator_index: int = 3
    ardupilot_servo: int = 9


@pytest.mark.parametrize("value", [-1.0, -0.25, 0.0, 0.6, 1.0])
def test_px4_arm_servo_do_set_actuator(wire: Link, value: float) -> None:
    m = roundtrip(wire, PX4.arm_servo(value, _Arm()))
    assert m.command == 187
    params = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6]
    assert params[2] == pytest.approx(value, abs=1e-7)  # index 3 -> param3
    assert all(math.isnan(p) for k, p in enumerate(params) if k != 2)
    assert m.param7 == 0.0


@pytest.mark.parametrize(("value", "pwm"), [(-1.0, 1000), (0.0, 1500), (0.5, 1750), (1.0, 2000)])
def test_ardupilot_arm_servo_pwm(wire: Link, value: float, pwm: int) -> None:
    m = roundtrip(wire, APM.arm_servo(value, _Arm()))
    assert (m.command, m.param1, m.param2) == (183, 9.0, float(pwm))


def test_arm_servo_uses_scenario_arm_config(wire: Link) -> None:
    cfg = ArmConfig()
    m = roundtrip(wire, APM.arm_servo(0.0, cfg))
    assert m.param1 == float(cfg.ardupilot_servo)
    m = roundtrip(wire, PX4.arm_servo(0.0, cfg))
    assert [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6][
        cfg.offboard_actuator_index - 1
    ] == 0.0


@pytest.mark.parametrize("value", [-1.001, 1.5, math.nan])
def test_arm_servo_range(value: float) -> None:
    for d in (PX4, APM):
        with pytest.raises(DialectError, match="servo"):
            d.arm_servo(value, _Arm())


# -- telemetry -----------------------------------------------------------------------------


def test_motor_outputs_unit_and_pwm(wire: Link) -> None:
    unit = [0.0, 0.25, 0.5, 1.0] + [0.0] * 28
    m = roundtrip(wire, wire.mav.actuator_output_status_encode(1, 0xF, unit))
    assert motor_outputs(m) == pytest.approx([0.0, 0.25, 0.5, 1.0])
    pwm = [1000.0, 1250.0, 1500.0, 2100.0] + [0.0] * 28  # > 2 means PWM us; 2100 clips to 1
    m = roundtrip(wire, wire.mav.actuator_output_status_encode(1, 0xF, pwm))
    assert PX4.motor_outputs(m) == pytest.approx([0.0, 0.25, 0.5, 1.0])
    raw = roundtrip(
        wire, wire.mav.servo_output_raw_encode(1, 0, 1100, 1200, 1300, 1900, 1500, 0, 0, 0)
    )
    assert APM.motor_outputs(raw) == pytest.approx([0.1, 0.2, 0.3, 0.9])
    with pytest.raises(DialectError):
        motor_outputs(roundtrip(wire, PX4.heartbeat("MANUAL", False)))


def test_imu_attitude_position_decoding(wire: Link) -> None:
    hr = roundtrip(
        wire,
        wire.mav.highres_imu_encode(
            5, 0.5, -0.25, -9.75, 0.125, -0.5, 1.0, 0, 0, 0, 0, 0, 0, 0, 0x3F
        ),
    )
    acc, gyro = PX4.imu(hr)
    assert acc == (0.5, -0.25, -9.75) and gyro == (0.125, -0.5, 1.0)
    sc = roundtrip(wire, wire.mav.scaled_imu_encode(5, 100, -200, -1000, 10, -20, 30, 0, 0, 0))
    acc, gyro = APM.imu(sc)
    # mG and mrad/s; 1 mG = 9.80665e-3 m/s^2
    assert acc == pytest.approx((0.980665, -1.96133, -9.80665))
    assert gyro == pytest.approx((0.010, -0.020, 0.030))
    aq = roundtrip(wire, wire.mav.attitude_quaternion_encode(5, *Q_TILT, 0, 0, 0, [0.0] * 4))
    assert PX4.attitude_quaternion(aq) == pytest.approx(Q_TILT, abs=1e-7)
    lp = roundtrip(wire, wire.mav.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.5, -0.5, 0.25))
    assert APM.local_position_ned(lp) == ((1.0, 2.0, -3.0), (0.5, -0.5, 0.25))


def test_debug_vect_and_telemetry_rates(wire: Link) -> None:
    m = roundtrip(wire, PX4.debug_vect("F_EXT", 77, (1.0, -2.0, 0.5)))
    assert (m.name, m.time_usec, m.x, m.y, m.z) == ("F_EXT", 77, 1.0, -2.0, 0.5)
    with pytest.raises(DialectError):
        PX4.debug_vect("TOO_LONG_NAME", 0, (0, 0, 0))
    assert mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS in PX4.telemetry_rates()
    assert mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW in APM.telemetry_rates()


def test_offboard_setup_parameters() -> None:
    """The parameters each firmware needs before the mission (PX4: no RC, the arm output on
    "Offboard Actuator Set N" = function 300 + N; ArduPilot: thrust setpoints, a free servo)."""
    from firmware_interface.dialects.ardupilot import ArduPilotDialect
    from firmware_interface.dialects.px4 import Px4Dialect
    from firmware_interface.scenario import load_case

    arm = load_case(3).arm
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    px4_msgs = Px4Dialect(mav).offboard_setup(arm_cfg=arm)
    assert all(m.param_type == 6 for m in px4_msgs)  # MAV_PARAM_TYPE_INT32: PX4's own types
    # PX4 copies PARAM_SET.param_value's four bytes into an INT32 parameter
    # (mavlink_parameters.cpp): on the wire the float's bits are the integer's (bytewise).
    px4 = {
        m.param_id: struct.unpack("<i", bytes(m.pack(mav))[10:14])[0] for m in px4_msgs
    }  # MAVLink 2 header 10 bytes, then param_value (float, offset 0 of PARAM_SET)
    assert px4 == {
        "COM_RC_IN_MODE": 4,
        "COM_RCL_EXCEPT": 4,
        f"PWM_MAIN_FUNC{arm.channel + 1}": 300 + arm.offboard_actuator_index,
    }
    # ArduPilot takes the number itself (C-cast encoding): 8.0 is GUID_OPTIONS 8.
    ap = {m.param_id: m.param_value for m in ArduPilotDialect(mav).offboard_setup(arm_cfg=arm)}
    assert ap == {
        "GUID_OPTIONS": 8.0,
        "ATC_ANGLE_BOOST": 0.0,  # GUIDED thrust is boosted by 1 / cos(tilt) unless it is off
        f"SERVO{arm.ardupilot_servo}_FUNCTION": 0.0,
    }


def test_int32_parameter_encodings() -> None:
    from firmware_interface.dialects import int32_as_param_float, param_float_as_int32

    for v in (0, 1, 4, 301, -1, -2, 2**31 - 1, -(2**31), 12345678):
        f = int32_as_param_float(v)
        assert struct.pack("<f", f) == struct.pack("<i", v)
        assert param_float_as_int32(f) == v
    px4, ap = Px4Dialect(), ArduPilotDialect()
    assert px4.param_value(int32_as_param_float(301), 6) == 301.0
    assert px4.param_value(2.5, 9) == 2.5  # REAL32 is the number in both encodings
    assert ap.param_value(301.0, 6) == 301.0
    m = px4.param_set("COM_OBL_RC_ACT", -1)
    assert m.param_type == 6 and param_float_as_int32(m.param_value) == -1
    assert px4.param_set("MPC_THR_HOVER", 0.5, integer=False).param_value == 0.5
    with pytest.raises(DialectError, match="must be an integer"):
        px4.param_set("COM_RC_IN_MODE", 4.5)
    with pytest.raises(DialectError, match="32-bit integer"):
        int32_as_param_float(2**31)
    with pytest.raises(DialectError, match="finite"):
        ap.param_set("MOT_THST_EXPO", math.nan, integer=False)


@pytest.mark.parametrize("dialect", [Px4Dialect(), ArduPilotDialect()])
def test_step_payloads_are_pymavlink_bytes(dialect: Px4Dialect | ArduPilotDialect) -> None:
    # The companion packs DEBUG_VECT and SET_ATTITUDE_TARGET without message objects: the
    # payloads must be the bytes pymavlink's own packer writes (then framed by the node).
    q = [math.cos(0.2), math.sin(0.2), 0.0, -0.0]
    fields = dialect.attitude_target_fields(123456, q, 0.4321)
    msg = dialect.attitude_target(123456, q, 0.4321)
    ref = mavlink2.MAVLink_set_attitude_target_message.unpacker.pack(
        msg.time_boot_ms, *msg.q, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate,
        msg.thrust, msg.target_system, msg.target_component, msg.type_mask,
    )  # fmt: skip
    assert dialect.pack_attitude_target(fields) == ref
    dv = dialect.debug_vect("F_EXT", 987654321, [0.1, -2.5, 3e-7])
    ref = mavlink2.MAVLink_debug_vect_message.unpacker.pack(
        dv.time_usec, dv.x, dv.y, dv.z, b"F_EXT"
    )
    assert dialect.debug_vect_payload(b"F_EXT", 987654321, 0.1, -2.5, 3e-7) == ref
    with pytest.raises(DialectError):
        dialect.pack_attitude_target(dialect.attitude_target_fields(0, [2.0, 0, 0, 0], 0.5))
