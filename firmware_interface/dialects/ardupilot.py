"""ArduCopter offboard dialect (PROTOCOLS.md section 4; ArduPilot `ArduCopter/mode.h`,
`GCS_Mavlink.cpp` handle_set_attitude_target, `mode_guided.cpp`).

HEARTBEAT.custom_mode is the Copter mode number; DO_SET_MODE param1 1, param2 the number.
Attitude setpoints fly in GUIDED_NOGPS (or GUIDED): ArduPilot rejects THROTTLE_IGNORE, wants the
quaternion unit within 1e-3 and the body rates all used or all ignored.

Thrust. **By default ArduPilot reads SET_ATTITUDE_TARGET.thrust as a climb-rate command: 0.5
holds altitude, above climbs, below descends.** Only with GUID_OPTIONS bit 3 (value 8, "SetAttitude
Target interprets Thrust As Thrust") is it a thrust in [0, 1] (ArduPilot's throttle after its
MOT_THST_EXPO linearization, so close to, not exactly, T / T_max). The companion's force control
needs real thrust: send `ardupilot_thrust_params()` before entering GUIDED_NOGPS.

Arm servo: MAV_CMD_DO_SET_SERVO (183), param1 the SERVOn output, param2 PWM 1000..2000 us.
Telemetry: ArduPilot reports motors in SERVO_OUTPUT_RAW (PWM us), not ACTUATOR_OUTPUT_STATUS.
"""

from __future__ import annotations

from firmware_interface.dialects.base import (
    MAV_CMD_DO_SET_SERVO,
    PWM_MAX_US,
    PWM_MIN_US,
    ArmServoConfig,
    Dialect,
    DialectError,
    Msg,
    TargetLike,
    UnsupportedModeError,
)

__all__ = ["COPTER_MODES", "GUID_OPTIONS_THRUST_AS_THRUST", "ArduPilotDialect"]

COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
    "FLOWHOLD": 22,
    "FOLLOW": 23,
    "ZIGZAG": 24,
    "SYSTEMID": 25,
    "AUTOROTATE": 26,
    "AUTO_RTL": 27,
}
"""ArduCopter Mode::Number (ArduCopter/mode.h)."""

GUID_OPTIONS_THRUST_AS_THRUST = 8
"""GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is thrust, not a climb rate."""


class ArduPilotDialect(Dialect):
    """ArduCopter (HEARTBEAT.autopilot 3)."""

    name = "ardupilot"
    autopilot_id = 3
    offboard_mode = "GUIDED_NOGPS"
    # HIGHRES_IMU: ArduPilot builds it where HAL_PROGRAM_SIZE_LIMIT_KB > 1024 (SITL, H7-class
    # boards); the node steps on it. (Dialect.imu also decodes SCALED_IMU, the node does not
    # subscribe to it: a board without HIGHRES_IMU is not supported.)
    imu_message = "HIGHRES_IMU"
    motor_message = "SERVO_OUTPUT_RAW"
    #: GCS_MAVLINK::handle_odometry drops any ODOMETRY but frame_id MAV_FRAME_LOCAL_FRD (20)
    #: with child MAV_FRAME_BODY_FRD, and fuses its position as NED all the same
    odometry_frame = 20
    external_pose_needs_origin = True

    @property
    def modes(self) -> dict[str, int]:
        return COPTER_MODES

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        return (1.0, float(self.encode_custom_mode(name)), 0.0)

    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str:
        name = self.decode_custom_mode(int(param2))
        if not int(param1) & 1 or name.startswith("UNKNOWN"):
            raise UnsupportedModeError(
                f"ardupilot: DO_SET_MODE ({param1:g}, {param2:g}) is not a known Copter mode"
            )
        return name

    def ardupilot_thrust_params(self, target: TargetLike = None) -> Msg:
        """PARAM_SET GUID_OPTIONS = 8 so that SET_ATTITUDE_TARGET.thrust means thrust (see the
        module docstring: without it thrust 0.5 means "hold altitude"). Note it replaces any
        other GUID_OPTIONS bits the vehicle had."""
        return self.param_set("GUID_OPTIONS", GUID_OPTIONS_THRUST_AS_THRUST, target)

    def offboard_setup(
        self, target: TargetLike = None, arm_cfg: ArmServoConfig | None = None
    ) -> list[Msg]:
        """GUID_OPTIONS thrust; ATC_ANGLE_BOOST 0; the arm's SERVOn_FUNCTION 0 so
        MAV_CMD_DO_SET_SERVO may drive it.

        ATC_ANGLE_BOOST: GUIDED's thrust path calls ``set_throttle_out(thrust, true, ...)``
        (mode_guided.cpp ``angle_control_run``), whose angle boost divides the thrust by the
        cosine of the target tilt (AC_AttitudeControl ``get_throttle_boosted``, on by default).
        The companion's thrust is already the collective thrust the pose needs (the paper's
        T_sum, tilt included): boosted, the push would come out 1 / cos(phi) too strong
        (+1.5 % at 10 deg, +6.4 % at 20 deg)."""
        msgs = [self.ardupilot_thrust_params(target), self.param_set("ATC_ANGLE_BOOST", 0, target)]
        if arm_cfg is not None:
            msgs.append(self.param_set(f"SERVO{int(arm_cfg.ardupilot_servo)}_FUNCTION", 0, target))
        return msgs

    def arm_servo(
        self, value_m1_p1: float, arm_cfg: ArmServoConfig, target: TargetLike = None
    ) -> Msg:
        """MAV_CMD_DO_SET_SERVO: output `ardupilot_servo`, PWM 1500 + 500 * value us."""
        v = self._servo_value(value_m1_p1)
        servo = int(arm_cfg.ardupilot_servo)
        if not 1 <= servo <= 32:
            raise DialectError(f"ardupilot: ardupilot_servo must be 1..32, got {servo}")
        pwm = PWM_MIN_US + (v + 1.0) * 0.5 * (PWM_MAX_US - PWM_MIN_US)
        return self.command_long(MAV_CMD_DO_SET_SERVO, [float(servo), round(pwm)], target)
