"""What every offboard dialect shares (``firmware_interface.dialects``): the `Dialect` base
class, the decoders of what an autopilot reports and the MAVLink constants they use."""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "ArmServoConfig",
    "Dialect",
    "DialectError",
    "Target",
    "UnsupportedModeError",
    "attitude_quaternion",
    "highres_imu",
    "int32_as_param_float",
    "local_position_ned",
    "motor_outputs",
    "param_float_as_int32",
    "pwm_to_unit",
    "scaled_imu",
]

Msg = Any  # a pymavlink MAVLink_message (the generated classes are not useful as types)

# MAVLink common.xml constants used below: pymavlink's own (issue 13: no hand-copied values).
_m = mavlink2
MAV_CMD_DO_SET_MODE = _m.MAV_CMD_DO_SET_MODE
MAV_CMD_DO_SET_SERVO = _m.MAV_CMD_DO_SET_SERVO
MAV_CMD_DO_SET_ACTUATOR = _m.MAV_CMD_DO_SET_ACTUATOR
MAV_CMD_COMPONENT_ARM_DISARM = _m.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL = _m.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE = _m.MAV_CMD_REQUEST_MESSAGE
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = _m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = _m.MAV_MODE_FLAG_SAFETY_ARMED
MAV_TYPE_QUADROTOR = _m.MAV_TYPE_QUADROTOR
MAV_STATE_STANDBY = _m.MAV_STATE_STANDBY
MAV_STATE_ACTIVE = _m.MAV_STATE_ACTIVE
MAV_PARAM_TYPE_INT32 = _m.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = _m.MAV_PARAM_TYPE_REAL32
MAV_ESTIMATOR_TYPE_VISION = _m.MAV_ESTIMATOR_TYPE_VISION  # an external pose: what EKF2 fuses
MAV_FRAME_BODY_FRD = _m.MAV_FRAME_BODY_FRD
FORCE_ARM_MAGIC = 21196.0  # param2 of ARM_DISARM that skips the pre-arm checks (PX4, ArduPilot)

# SET_ATTITUDE_TARGET type_mask bits (PROTOCOLS.md section 2); THRUST_BODY_SET (bit 5) is newer
# than the pinned pymavlink.
ATT_IGNORE_ROLL_RATE = _m.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
ATT_IGNORE_PITCH_RATE = _m.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
ATT_IGNORE_YAW_RATE = _m.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
ATT_USE_THRUST_BODY = 32
ATT_IGNORE_THRUST = _m.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATT_IGNORE_ATTITUDE = _m.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
ATT_IGNORE_BODY_RATES = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE | ATT_IGNORE_YAW_RATE

Q_UNIT_TOL = 1e-3
"""ArduPilot rejects SET_ATTITUDE_TARGET whose quaternion norm is off by more than 1e-3
(PROTOCOLS.md section 4); the same check guards PX4 against a broken setpoint."""

PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0

_G0 = 9.80665  # standard gravity: SCALED_IMU reports accelerations in mG


class DialectError(ValueError):
    """A setpoint or command that the autopilot would refuse or misread (out of range, NaN,
    non-unit quaternion)."""


class UnsupportedModeError(DialectError):
    """A flight mode name this autopilot does not have."""


class Target(NamedTuple):
    """The autopilot a command is for: MAVLink system and component id."""

    system: int = 1
    component: int = 1


class ArmServoConfig(Protocol):
    """What `arm_servo` needs from the scenario's ArmConfig (firmware_interface.scenario)."""

    @property
    def offboard_actuator_index(self) -> int: ...

    @property
    def ardupilot_servo(self) -> int: ...

    @property
    def channel(self) -> int: ...


TargetLike = Target | tuple[int, int] | None

# A builder: xxx_encode does not depend on the MAVLink object's state, so one shared instance
# serves every dialect that is not given its own.
_BUILDER = mavlink2.MAVLink(None, 255, 190)


# Payload packers of the two messages a companion sends every control step (wire order of the
# generated classes; checked against them at import, and byte for byte in the tests).
_DEBUG_VECT = struct.Struct("<Qfff10s")
_SET_ATTITUDE_TARGET = struct.Struct("<I4fffffBBB")
assert mavlink2.MAVLink_debug_vect_message.unpacker.format == _DEBUG_VECT.format
assert mavlink2.MAVLink_debug_vect_message.ordered_fieldnames == [
    "time_usec",
    "x",
    "y",
    "z",
    "name",
]
assert mavlink2.MAVLink_set_attitude_target_message.unpacker.format == _SET_ATTITUDE_TARGET.format
assert mavlink2.MAVLink_set_attitude_target_message.ordered_fieldnames == [
    "time_boot_ms", "q", "body_roll_rate", "body_pitch_rate", "body_yaw_rate", "thrust",
    "target_system", "target_component", "type_mask",
]  # fmt: skip


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise DialectError(f"{name} must be finite, got {value!r}")
    return v


def _unit_quaternion(q_wxyz: Sequence[float]) -> list[float]:
    if len(q_wxyz) != 4:
        raise DialectError(f"quaternion must have 4 components (w, x, y, z), got {len(q_wxyz)}")
    w, x, y, z = q_wxyz
    w, x, y, z = float(w), float(x), float(y), float(z)
    isfinite = math.isfinite
    if not (isfinite(w) and isfinite(x) and isfinite(y) and isfinite(z)):
        q = [_finite("quaternion component", c) for c in q_wxyz]  # raises with the value
    # the sum in order, as sum() of the squares
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > Q_UNIT_TOL:
        q = [w, x, y, z]
        raise DialectError(
            f"quaternion (w, x, y, z) = {q} has norm {norm:.6f}; it must be unit within "
            f"{Q_UNIT_TOL:g} (ArduPilot refuses it otherwise)"
        )
    return [w / norm, x / norm, y / norm, z / norm]


def _thrust_norm(thrust: float) -> float:
    t = _finite("normalized thrust", thrust)
    if not 0.0 <= t <= 1.0:
        raise DialectError(f"normalized collective thrust must be in [0, 1], got {t:g}")
    return t


def pwm_to_unit(pwm_us: float) -> float:
    """PWM pulse width 1000..2000 us -> 0..1, clipped."""
    u = (float(pwm_us) - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)
    return 0.0 if u < 0.0 else 1.0 if u > 1.0 else u


def _motor_value(v: float) -> float:
    # INTERFACES.md: ACTUATOR_OUTPUT_STATUS values above 2 are PWM microseconds.
    if v > 2.0:
        return pwm_to_unit(v)
    return 0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v)


def motor_outputs(msg: Msg, n_motors: int = 4) -> list[float]:
    """Motor commands in [0, 1] from ACTUATOR_OUTPUT_STATUS (values > 2 are PWM us and are
    scaled 1000..2000 -> 0..1) or SERVO_OUTPUT_RAW (PWM us, ArduPilot's report)."""
    t = msg.get_type()
    if t == "ACTUATOR_OUTPUT_STATUS":
        # _motor_value in line (every control step)
        return [
            pwm_to_unit(v) if v > 2.0 else 0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v)
            for v in msg.actuator[:n_motors]
        ]
    if t == "SERVO_OUTPUT_RAW":
        raw = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw,
               msg.servo5_raw, msg.servo6_raw, msg.servo7_raw, msg.servo8_raw)  # fmt: skip
        return [pwm_to_unit(v) for v in raw[:n_motors]]
    raise DialectError(
        f"motor_outputs: expected ACTUATOR_OUTPUT_STATUS or SERVO_OUTPUT_RAW, got {t}"
    )


Vec3 = tuple[float, float, float]


def highres_imu(msg: Msg) -> tuple[Vec3, Vec3]:
    """HIGHRES_IMU -> (accel_frd m/s^2 specific force, gyro_frd rad/s)."""
    return (msg.xacc, msg.yacc, msg.zacc), (msg.xgyro, msg.ygyro, msg.zgyro)


def scaled_imu(msg: Msg) -> tuple[Vec3, Vec3]:
    """SCALED_IMU / SCALED_IMU2 / SCALED_IMU3 (mG, mrad/s) -> (accel_frd m/s^2, gyro_frd rad/s)."""
    a = _G0 * 1e-3
    return (
        (msg.xacc * a, msg.yacc * a, msg.zacc * a),
        (msg.xgyro * 1e-3, msg.ygyro * 1e-3, msg.zgyro * 1e-3),
    )


def attitude_quaternion(msg: Msg) -> tuple[float, float, float, float]:
    """ATTITUDE_QUATERNION -> q (w, x, y, z), rotation NED -> FRD."""
    return (msg.q1, msg.q2, msg.q3, msg.q4)


def local_position_ned(msg: Msg) -> tuple[Vec3, Vec3]:
    """LOCAL_POSITION_NED -> (pos_ned m, vel_ned m/s)."""
    return (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)


def int32_as_param_float(value: int) -> float:
    """The float whose IEEE-754 single-precision bits are the int32 ``value``: MAVLink's
    bytewise parameter encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), which PX4 uses.
    PX4 stores PARAM_SET.param_value's four bytes as they are into an INT32 parameter
    (``param_set(param, &set.param_value)``, mavlink_parameters.cpp): a plain ``float(4)`` would
    store 1082130432."""
    v = int(value)
    if v != value or not -(2**31) <= v < 2**31:
        raise DialectError(f"INT32 parameter value must be a 32-bit integer, got {value!r}")
    raw = struct.pack("<i", v)
    f: float = struct.unpack("<f", raw)[0]
    if struct.pack("<f", f) != raw:  # a signalling-NaN pattern does not survive a float
        raise DialectError(f"INT32 parameter value {v} has no float carrier on this platform")
    return f


def param_float_as_int32(value: float) -> int:
    """The int32 a bytewise-encoded PARAM_VALUE / PARAM_SET float carries (PX4)."""
    i: int = struct.unpack("<i", struct.pack("<f", value))[0]
    return i


class Dialect(ABC):
    """The offboard conversation with one autopilot family. Subclasses fix the mode numbers,
    the attitude setpoint rules and the arm servo command."""

    name: str = ""
    autopilot_id: int = 0  # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    offboard_mode: str = ""  # the mode in which SET_ATTITUDE_TARGET flies the vehicle
    imu_message: str = "HIGHRES_IMU"
    motor_message: str = "ACTUATOR_OUTPUT_STATUS"
    #: how an INT32 parameter rides in PARAM_SET / PARAM_VALUE's float: "bytewise" (PX4: the
    #: int's bits) or "c_cast" (ArduPilot: the number, converted)
    param_encoding: str = "c_cast"

    def __init__(self, mav: mavlink2.MAVLink | None = None, target: TargetLike = None) -> None:
        self.mav = mav if mav is not None else _BUILDER
        self.target = Target(*target) if target is not None else Target()

    def _t(self, target: TargetLike) -> Target:
        return self.target if target is None else Target(*target)

    # -- modes ------------------------------------------------------------------------------

    @property
    @abstractmethod
    def modes(self) -> dict[str, int]:
        """Mode name -> HEARTBEAT custom_mode."""

    def encode_custom_mode(self, name: str) -> int:
        """HEARTBEAT custom_mode for a mode name (for the autopilot side)."""
        try:
            return self.modes[name.upper()]
        except KeyError:
            raise UnsupportedModeError(
                f"{self.name}: unknown mode {name!r}; known: {', '.join(self.modes)}"
            ) from None

    def decode_custom_mode(self, custom_mode: int) -> str:
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return f"UNKNOWN({custom_mode})"

    def decode_mode(self, heartbeat: Msg) -> str:
        """Mode name from a HEARTBEAT; custom_mode counts only with base_mode bit 0 set, as
        MAVSDK decodes it (PROTOCOLS.md section 2)."""
        if not heartbeat.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        return self.decode_custom_mode(int(heartbeat.custom_mode))

    @staticmethod
    def is_armed(heartbeat: Msg) -> bool:
        return bool(heartbeat.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    def is_autopilot(self, heartbeat: Msg) -> bool:
        """This HEARTBEAT comes from an autopilot of this family."""
        return bool(heartbeat.autopilot == self.autopilot_id)

    @abstractmethod
    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for a mode name."""

    @abstractmethod
    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str:
        """The mode a received MAV_CMD_DO_SET_MODE asks for (autopilot side)."""

    def heartbeat(self, mode: str, armed: bool, system_status: int | None = None) -> Msg:
        """The HEARTBEAT this autopilot sends in a mode (autopilot side)."""
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        if system_status is None:
            system_status = MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(
            MAV_TYPE_QUADROTOR, self.autopilot_id, base, self.encode_custom_mode(mode),
            system_status,
        )  # fmt: skip

    # -- commands ---------------------------------------------------------------------------

    def command_long(
        self, command: int, params: Sequence[float], target: TargetLike = None,
        confirmation: int = 0,
    ) -> Msg:  # fmt: skip
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise DialectError(f"COMMAND_LONG takes 7 params, got {len(params)}")
        t = self._t(target)
        return self.mav.command_long_encode(t.system, t.component, command, confirmation, *p)

    def arm(self, target: TargetLike = None, force: bool = False) -> Msg:
        """MAV_CMD_COMPONENT_ARM_DISARM (400) param1 1; force sets param2 21196."""
        return self.command_long(
            MAV_CMD_COMPONENT_ARM_DISARM, [1.0, FORCE_ARM_MAGIC if force else 0.0], target
        )

    def disarm(self, target: TargetLike = None, force: bool = False) -> Msg:
        return self.command_long(
            MAV_CMD_COMPONENT_ARM_DISARM, [0.0, FORCE_ARM_MAGIC if force else 0.0], target
        )

    def set_mode(self, name: str, target: TargetLike = None) -> Msg:
        """MAV_CMD_DO_SET_MODE (176) with this autopilot's numbering."""
        return self.command_long(MAV_CMD_DO_SET_MODE, self.set_mode_params(name), target)

    def set_message_interval(self, msg_id: int, hz: float | None, target: TargetLike = None) -> Msg:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511): hz > 0 sets the rate, hz == 0 stops the stream
        (interval -1), None restores the default rate (interval 0)."""
        if hz is None:
            interval_us = 0.0
        else:
            f = _finite("message rate", hz)
            if f < 0:
                raise DialectError(f"message rate must be >= 0 Hz, got {f:g}")
            interval_us = -1.0 if f == 0 else 1e6 / f
        return self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us], target)

    def request_message(self, msg_id: int, target: TargetLike = None) -> Msg:
        """MAV_CMD_REQUEST_MESSAGE (512): send msg_id once."""
        return self.command_long(MAV_CMD_REQUEST_MESSAGE, [float(msg_id)], target)

    # -- setpoints --------------------------------------------------------------------------

    def attitude_target(
        self,
        time_boot_ms: int,
        q_ned_frd_wxyz: Sequence[float],
        thrust_norm: float,
        body_rates: Sequence[float] | None = None,
        target: TargetLike = None,
    ) -> Msg:
        """SET_ATTITUDE_TARGET (82): attitude q (w, x, y, z; NED -> FRD), normalized collective
        thrust in [0, 1], optional body rates (rad/s FRD; all three used, or all ignored)."""
        return self.mav.set_attitude_target_encode(
            *self.attitude_target_fields(
                time_boot_ms, q_ned_frd_wxyz, thrust_norm, body_rates, target
            )
        )

    @staticmethod
    def pack_attitude_target(
        fields: tuple[int, int, int, int, list[float], float, float, float, float],
    ) -> bytes:
        """The MAVLink payload of ``attitude_target`` from its ``attitude_target_fields`` (the
        same bytes without pymavlink's message object: the companion sends one every step)."""
        t, sysid, comp, mask, q, r, p, y, thrust = fields
        return _SET_ATTITUDE_TARGET.pack(
            t, q[0], q[1], q[2], q[3], r, p, y, thrust, sysid, comp, mask
        )

    def attitude_target_fields(
        self,
        time_boot_ms: int,
        q_ned_frd_wxyz: Sequence[float],
        thrust_norm: float,
        body_rates: Sequence[float] | None = None,
        target: TargetLike = None,
    ) -> tuple[int, int, int, int, list[float], float, float, float, float]:
        """The checked arguments of ``set_attitude_target_encode`` for ``attitude_target``."""
        q = _unit_quaternion(q_ned_frd_wxyz)
        thrust = self._check_thrust(thrust_norm)
        if body_rates is None:
            mask = ATT_IGNORE_BODY_RATES
            rates = [0.0, 0.0, 0.0]
        else:
            if len(body_rates) != 3:
                raise DialectError(f"body_rates must have 3 components, got {len(body_rates)}")
            rates = [_finite("body rate", r) for r in body_rates]
            mask = 0
        t = self._t(target)
        return (
            int(time_boot_ms) & 0xFFFFFFFF, t.system, t.component, mask, q,
            rates[0], rates[1], rates[2], thrust,
        )  # fmt: skip

    def offboard_setup(
        self, target: TargetLike = None, arm_cfg: ArmServoConfig | None = None
    ) -> list[Msg]:
        """Messages to send once before entering `offboard_mode`: the parameters the firmware
        needs for this mission (PX4: offboard without an RC transmitter and the arm servo on an
        "Offboard Actuator Set" output; ArduPilot: GUID_OPTIONS thrust and a free servo)."""
        return []

    def param_set(
        self, name: str, value: float, target: TargetLike = None, *, integer: bool = True
    ) -> Msg:
        """PARAM_SET of one parameter (MAV_PARAM_TYPE_INT32 or REAL32); an INT32 value in the
        firmware's encoding (``param_encoding``)."""
        t = self._t(target)
        raw = name.encode("ascii")
        if len(raw) > 16:
            raise DialectError(f"parameter name {name!r} is longer than 16 characters")
        if integer:
            v = _finite(name, value)
            if v != int(v):
                raise DialectError(f"{name}: INT32 value must be an integer, got {value!r}")
            wire = int32_as_param_float(int(v)) if self.param_encoding == "bytewise" else v
            return self.mav.param_set_encode(t.system, t.component, raw, wire, MAV_PARAM_TYPE_INT32)
        return self.mav.param_set_encode(
            t.system, t.component, raw, _finite(name, value), MAV_PARAM_TYPE_REAL32
        )

    def param_request_read(self, name: str, target: TargetLike = None) -> Msg:
        """PARAM_REQUEST_READ of one parameter by name (param_index -1); the answer is a
        PARAM_VALUE in the firmware's encoding (``param_value``)."""
        t = self._t(target)
        raw = name.encode("ascii")
        if len(raw) > 16:
            raise DialectError(f"parameter name {name!r} is longer than 16 characters")
        return self.mav.param_request_read_encode(t.system, t.component, raw, -1)

    def param_value(self, param_value: float, param_type: int) -> float:
        """The number a PARAM_VALUE (or PARAM_SET) float carries, in this firmware's encoding."""
        if param_type == MAV_PARAM_TYPE_INT32 and self.param_encoding == "bytewise":
            return float(param_float_as_int32(param_value))
        return float(param_value)

    def _check_thrust(self, thrust_norm: float) -> float:
        return _thrust_norm(thrust_norm)

    @abstractmethod
    def arm_servo(
        self, value_m1_p1: float, arm_cfg: ArmServoConfig, target: TargetLike = None
    ) -> Msg:
        """The command that sets the arm joint servo to value in [-1, 1]."""

    @staticmethod
    def _servo_value(value_m1_p1: float) -> float:
        v = _finite("servo command", value_m1_p1)
        if not -1.0 <= v <= 1.0:
            raise DialectError(f"servo command must be in [-1, 1], got {v:g}")
        return v

    #: ODOMETRY.frame_id of a forwarded external pose (MAV_FRAME_LOCAL_NED: PX4 takes it as
    #: aligned with north, as a surveyed lab frame is)
    odometry_frame: int = 1

    #: whether the EKF needs SET_GPS_GLOBAL_ORIGIN before it fuses an external pose and
    #: reports a local position (ArduPilot's EKF3 without a GPS: yes; PX4's EKF2: no)
    external_pose_needs_origin: bool = False

    def set_global_origin(
        self, lat_deg: float, lon_deg: float, alt_m: float, time_usec: int
    ) -> Msg:
        """SET_GPS_GLOBAL_ORIGIN (48): the EKF's origin where no GPS gives it (indoors)."""
        return self.mav.set_gps_global_origin_encode(
            self.target.system,
            round(lat_deg * 1e7),
            round(lon_deg * 1e7),
            round(alt_m * 1000.0),
            int(time_usec),
        )

    def external_pose(self, odom: Msg) -> Msg:
        """A motion-capture ODOMETRY (the lab's pose stream) as this firmware fuses it: the
        pose, rates, velocity and covariances kept, frame_id ``odometry_frame``, child frame
        MAV_FRAME_BODY_FRD, estimator MAV_ESTIMATOR_TYPE_VISION (PX4's EKF2 reads only
        vehicle_visual_odometry: MOCAP-typed ODOMETRY goes to a topic it never fuses)."""
        return self.mav.odometry_encode(
            int(odom.time_usec),
            self.odometry_frame,
            MAV_FRAME_BODY_FRD,
            float(odom.x),
            float(odom.y),
            float(odom.z),
            [float(v) for v in odom.q],
            float(odom.vx),
            float(odom.vy),
            float(odom.vz),
            float(odom.rollspeed),
            float(odom.pitchspeed),
            float(odom.yawspeed),
            [float(v) for v in odom.pose_covariance],
            [float(v) for v in odom.velocity_covariance],
            int(getattr(odom, "reset_counter", 0)),
            MAV_ESTIMATOR_TYPE_VISION,
            int(getattr(odom, "quality", 0)),
        )

    def debug_vect(self, name: str, time_usec: int, xyz: Sequence[float]) -> Msg:
        """DEBUG_VECT (250), e.g. "F_EXT" / "M_EXT" for the wrench estimate (PROTOCOLS.md §6)."""
        raw = name.encode("ascii")
        if len(raw) > 10:
            raise DialectError(f"DEBUG_VECT name {name!r} is longer than 10 characters")
        x, y, z = (float(v) for v in xyz)
        return self.mav.debug_vect_encode(raw, int(time_usec), x, y, z)

    @staticmethod
    def debug_vect_payload(name: bytes, time_usec: int, x: float, y: float, z: float) -> bytes:
        """The MAVLink payload of ``debug_vect`` (the same bytes; ``name`` already ASCII)."""
        if len(name) > 10:
            raise DialectError(f"DEBUG_VECT name {name!r} is longer than 10 characters")
        return _DEBUG_VECT.pack(int(time_usec), float(x), float(y), float(z), name)

    # -- telemetry --------------------------------------------------------------------------

    @staticmethod
    def motor_outputs(msg: Msg, n_motors: int = 4) -> list[float]:
        return motor_outputs(msg, n_motors)

    @staticmethod
    def imu(msg: Msg) -> tuple[Vec3, Vec3]:
        """(accel_frd, gyro_frd) from HIGHRES_IMU or SCALED_IMU[2|3]."""
        if msg.get_type() == "HIGHRES_IMU":
            return highres_imu(msg)
        if msg.get_type() in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"):
            return scaled_imu(msg)
        raise DialectError(f"imu: expected HIGHRES_IMU or SCALED_IMU*, got {msg.get_type()}")

    attitude_quaternion = staticmethod(attitude_quaternion)
    local_position_ned = staticmethod(local_position_ned)

    def telemetry_rates(self) -> dict[int, float]:
        """Streams (message id -> Hz) the companion asks for with SET_MESSAGE_INTERVAL."""
        return {
            mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 250.0,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
            getattr(mavlink2, f"MAVLINK_MSG_ID_{self.imu_message}"): 250.0,
            getattr(mavlink2, f"MAVLINK_MSG_ID_{self.motor_message}"): 250.0,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(target={tuple(self.target)})"
