"""Offboard dialects: how a companion talks to PX4 or ArduPilot over MAVLink (PROTOCOLS.md
sections 2, 4 and 6; issue 5 "Dialects and deployment").

A `Dialect` turns the companion's intent (arm, mode, attitude + normalized thrust setpoint, arm
servo, stream rates) into the COMMAND_LONG / SET_ATTITUDE_TARGET messages one autopilot
understands, and decodes what that autopilot reports (mode and armed state from HEARTBEAT, motor
outputs, IMU, attitude, local position). The autopilot side (the simulated autopilot) reuses the
mode encoding (`encode_custom_mode`, `mode_from_set_mode`) and `heartbeat()`.

Builders return pymavlink message objects; the `Link` that sends them adds sequence numbers,
source ids and signatures, so the `mav` used to build them only supplies the `xxx_encode`
constructors. Frames on the wire: world NED, body FRD; quaternions (w, x, y, z) NED -> FRD.

    from firmware_interface.dialects import get_dialect
    d = get_dialect("px4")                      # or "ardupilot"
    link.send(d.set_mode(d.offboard_mode))
    link.send(d.attitude_target(t_ms, q_ned_frd_wxyz, 0.55))
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from firmware_interface.dialects.ardupilot import ArduPilotDialect
from firmware_interface.dialects.base import (
    ArmServoConfig,
    Dialect,
    DialectError,
    Msg,
    Target,
    TargetLike,
    UnsupportedModeError,
    attitude_quaternion,
    highres_imu,
    int32_as_param_float,
    local_position_ned,
    motor_outputs,
    param_float_as_int32,
    pwm_to_unit,
    scaled_imu,
)
from firmware_interface.dialects.px4 import Px4Dialect

__all__ = [
    "ArduPilotDialect",
    "ArmServoConfig",
    "Dialect",
    "DialectError",
    "Px4Dialect",
    "Target",
    "UnsupportedModeError",
    "attitude_quaternion",
    "dialect_for_heartbeat",
    "get_dialect",
    "highres_imu",
    "int32_as_param_float",
    "local_position_ned",
    "motor_outputs",
    "param_float_as_int32",
    "pwm_to_unit",
    "scaled_imu",
]

_BY_NAME: dict[str, type[Dialect]] = {"px4": Px4Dialect, "ardupilot": ArduPilotDialect}


def get_dialect(
    name: str, mav: mavlink2.MAVLink | None = None, target: TargetLike = None
) -> Dialect:
    """ "px4" or "ardupilot" (the `--autopilot` choice of udt-offboard)."""
    try:
        cls = _BY_NAME[name.lower()]
    except KeyError:
        raise DialectError(
            f"unsupported autopilot {name!r}; choose one of {', '.join(_BY_NAME)}"
        ) from None
    return cls(mav, target)


def dialect_for_heartbeat(heartbeat: Msg, mav: mavlink2.MAVLink | None = None) -> Dialect:
    """The dialect for the autopilot that sent this HEARTBEAT (by HEARTBEAT.autopilot)."""
    for cls in _BY_NAME.values():
        if heartbeat.autopilot == cls.autopilot_id:
            return cls(mav, (heartbeat.get_srcSystem(), heartbeat.get_srcComponent()))
    raise DialectError(
        f"HEARTBEAT.autopilot {heartbeat.autopilot} is neither PX4 (12) nor ArduPilot (3)"
    )
