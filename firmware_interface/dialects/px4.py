"""PX4 offboard dialect (PROTOCOLS.md section 2; PX4 `px4_custom_mode.h`, `mavlink_receiver.cpp`,
MAVSDK `offboard_impl.cpp`).

HEARTBEAT.custom_mode = (main << 16) | (sub << 24); DO_SET_MODE param1 1, param2 main, param3
sub. SET_ATTITUDE_TARGET: type_mask 7 ignores the body rates, `thrust` in [0, 1] is the
normalized collective thrust of a multicopter (PX4 sets thrust_body z = -thrust). The arm servo
is one of the "Offboard Actuator Set 1..6" outputs driven by MAV_CMD_DO_SET_ACTUATOR (187),
params 1..6 in [-1, 1], NaN leaving an output unchanged.
"""

from __future__ import annotations

import math

from firmware_interface.dialects.base import (
    MAV_CMD_DO_SET_ACTUATOR,
    ArmServoConfig,
    Dialect,
    DialectError,
    Msg,
    TargetLike,
    UnsupportedModeError,
)

__all__ = ["PX4_AUTO_SUB_MODES", "PX4_MAIN_MODES", "PX4_MODES", "Px4Dialect", "px4_custom_mode"]

PX4_MAIN_MODES: dict[str, int] = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
}
"""PX4_CUSTOM_MAIN_MODE_* (px4_custom_mode.h)."""

PX4_AUTO_SUB_MODES: dict[str, int] = {
    "READY": 1,
    "TAKEOFF": 2,
    "LOITER": 3,
    "MISSION": 4,
    "RTL": 5,
    "LAND": 6,
    "FOLLOW_TARGET": 8,
    "PRECLAND": 9,
}
"""PX4_CUSTOM_SUB_MODE_AUTO_* (px4_custom_mode.h)."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode for a PX4 main / sub mode: (main << 16) | (sub << 24)."""
    return (main << 16) | (sub << 24)


PX4_MODES: dict[str, int] = {
    **{name: px4_custom_mode(main) for name, main in PX4_MAIN_MODES.items() if name != "AUTO"},
    **{f"AUTO.{sub}": px4_custom_mode(4, n) for sub, n in PX4_AUTO_SUB_MODES.items()},
}
"""Mode name -> custom_mode; AUTO modes are named by sub mode like QGroundControl does
("AUTO.LOITER", "AUTO.LAND"). OFFBOARD = 0x00060000."""


class Px4Dialect(Dialect):
    """PX4 (HEARTBEAT.autopilot 12)."""

    name = "px4"
    autopilot_id = 12
    offboard_mode = "OFFBOARD"
    imu_message = "HIGHRES_IMU"
    motor_message = "ACTUATOR_OUTPUT_STATUS"
    param_encoding = "bytewise"  # INT32 parameters as their bits (mavlink_parameters.cpp)

    @property
    def modes(self) -> dict[str, int]:
        return PX4_MODES

    def decode_custom_mode(self, custom_mode: int) -> str:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_MODES["AUTO"]:
            for name, n in PX4_AUTO_SUB_MODES.items():
                if n == sub:
                    return f"AUTO.{name}"
            return "AUTO"
        for name, n in PX4_MAIN_MODES.items():
            if n == main:
                return name  # sub modes of the other main modes (e.g. POSCTL orbit) fold in
        return f"UNKNOWN({custom_mode})"

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        custom = self.encode_custom_mode(name)
        return (1.0, float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF))

    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str:
        if not int(param1) & 1:
            raise UnsupportedModeError(
                f"px4: DO_SET_MODE param1 {param1:g} lacks MAV_MODE_FLAG_CUSTOM_MODE_ENABLED"
            )
        name = self.decode_custom_mode(px4_custom_mode(int(param2), int(param3)))
        if name.startswith("UNKNOWN") or name == "AUTO":
            raise UnsupportedModeError(
                f"px4: DO_SET_MODE main {param2:g} sub {param3:g} is not a known mode"
            )
        return name

    def offboard_setup(
        self, target: TargetLike = None, arm_cfg: ArmServoConfig | None = None
    ) -> list[Msg]:
        """PX4 parameters for this mission on a vehicle flown by the companion alone:
        COM_RC_IN_MODE 4 (no RC transmitter needed to arm), COM_RCL_EXCEPT 4 (no RC-loss
        failsafe in OFFBOARD), and the output that drives the arm (HIL_ACTUATOR_CONTROLS index
        `channel`, i.e. output channel + 1) set to function 300 + N, "Offboard Actuator Set N",
        so that MAV_CMD_DO_SET_ACTUATOR moves it. PX4 ignores a PARAM_SET of a name it lacks;
        the simulated autopilot answers only for its own parameters."""
        msgs = [
            self.param_set("COM_RC_IN_MODE", 4, target),
            self.param_set("COM_RCL_EXCEPT", 4, target),
        ]
        if arm_cfg is not None:
            out = int(arm_cfg.channel) + 1
            msgs.append(
                self.param_set(
                    f"PWM_MAIN_FUNC{out}", 300 + int(arm_cfg.offboard_actuator_index), target
                )
            )
        return msgs

    def arm_servo(
        self, value_m1_p1: float, arm_cfg: ArmServoConfig, target: TargetLike = None
    ) -> Msg:
        """MAV_CMD_DO_SET_ACTUATOR: param `offboard_actuator_index` (1..6) = value, the other
        five NaN (unchanged), param7 0 (actuator set 1..6)."""
        v = self._servo_value(value_m1_p1)
        index = int(arm_cfg.offboard_actuator_index)
        if not 1 <= index <= 6:
            raise DialectError(f"px4: offboard_actuator_index must be 1..6, got {index}")
        params = [math.nan] * 6
        params[index - 1] = v
        return self.command_long(MAV_CMD_DO_SET_ACTUATOR, [*params, 0.0], target)
