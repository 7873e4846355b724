"""Run-time parameters of the simulated autopilot and the MAVLink PARAM protocol table.

The values start from the scenario's ``[autopilot]`` section (firmware_interface/scenario.py)
and the vehicle; the PARAM protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE,
PROTOCOLS.md section 2) reads and writes them by PX4-style names, all as MAV_PARAM_TYPE_REAL32,
so MAVProxy and QGroundControl can tune the gains while flying.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_interface.scenario import Scenario

__all__ = [
    "PARAM_TABLE",
    "AutopilotParams",
    "ParamError",
    "ParamSpec",
    "get_param",
    "param_names",
    "set_param",
]

# PX4's COM_OBL_RC_ACT values that this autopilot implements (PROTOCOLS.md section 2).
OBL_ACT_HOLD = 0.0
OBL_ACT_LAND = 4.0


class ParamError(KeyError):
    """An unknown parameter name or a value outside its range."""


@dataclass
class AutopilotParams:
    """Mutable gains and limits; the controller and commander read them every tick."""

    k_r: list[float] = field(default_factory=lambda: [80.0, 80.0, 20.0])  # 1/s^2, scaled by J
    k_w: list[float] = field(default_factory=lambda: [16.0, 16.0, 8.0])  # 1/s, scaled by J
    k_i: list[float] = field(default_factory=lambda: [120.0, 120.0, 20.0])  # 1/s^3, scaled by J
    att_i_limit: float = 0.3  # rad s: bound of the attitude error integral (anti-windup)
    rate_max_rad_s: float = math.radians(360.0)
    tilt_max_rad: float = math.radians(45.0)
    pos_kp: list[float] = field(default_factory=lambda: [1.5, 1.5, 2.0])
    vel_kp: list[float] = field(default_factory=lambda: [3.0, 3.0, 5.0])
    vel_ki: list[float] = field(default_factory=lambda: [0.5, 0.5, 1.0])
    vel_max_xy_m_s: float = 3.0
    vel_max_z_m_s: float = 1.5
    hover_thrust: float = 0.0  # 0 = computed from mass and T_max
    offboard_loss_timeout_s: float = 0.5
    offboard_loss_action: float = OBL_ACT_LAND
    land_speed_m_s: float = 0.7
    takeoff_alt_m: float = 1.0
    auto_disarm_s: float = 2.0
    preflight_disarm_s: float = 10.0  # PX4 COM_DISARM_PRFLT: armed but never took off
    est_att_gain: float = 0.5
    est_pos_gain: list[float] = field(default_factory=lambda: [2.0, 1.0, 0.3])

    @classmethod
    def from_scenario(cls, sc: Scenario) -> AutopilotParams:
        a = sc.autopilot
        return cls(
            k_r=list(a.att_k_r),
            k_w=list(a.att_k_w),
            # The loop s^3 + kW s^2 + kR s + kI (per unit J) is stable for kI < kW kR / j, with
            # j the ratio of the true to the modelled inertia. Pushing on a surface the vehicle
            # pivots about the tool tip: j = (J + m r^2) / J ~ 12 for the 0.5 m arm, so kI must
            # stay below kW kR / 12; 0.03 kW kR keeps a 2.7x margin there (a limit cycle of
            # +-0.7 deg of roll in contact with 0.1) and an integral time kR / kI ~ 2 s in flight.
            k_i=[a.att_k_i_ratio * a.att_k_w[i] * a.att_k_r[i] for i in range(3)],
            rate_max_rad_s=math.radians(a.rate_max_dps),
            tilt_max_rad=math.radians(a.tilt_max_deg),
            pos_kp=list(a.pos_kp),
            vel_kp=list(a.vel_kp),
            vel_ki=list(a.vel_ki),
            hover_thrust=a.hover_thrust,
            offboard_loss_timeout_s=a.offboard_loss_timeout_s,
            offboard_loss_action=OBL_ACT_HOLD if a.offboard_loss_action == "hold" else OBL_ACT_LAND,
            land_speed_m_s=a.land_speed_m_s,
            takeoff_alt_m=sc.mission.takeoff_alt_m,
            auto_disarm_s=a.auto_disarm_s,
            est_att_gain=a.estimator_att_gain,
            est_pos_gain=list(a.estimator_pos_gain),
        )


@dataclass(frozen=True)
class ParamSpec:
    """One PARAM protocol entry: PX4-style name, the attribute (and index) it maps to, range."""

    name: str
    attr: str
    index: int | None
    lo: float
    hi: float
    scale: float = 1.0  # wire value = internal value / scale (degrees on the wire, rad inside)
    integer: bool = False  # PX4 INT32 (bytewise on the wire, PROTOCOLS.md sec. 2) or FLOAT


def _axes(names: tuple[str, str, str], attr: str, lo: float, hi: float) -> list[ParamSpec]:
    return [ParamSpec(names[i], attr, i, lo, hi) for i in range(3)]


PARAM_TABLE: tuple[ParamSpec, ...] = (
    *_axes(("MC_ROLL_KR", "MC_PITCH_KR", "MC_YAW_KR"), "k_r", 0.0, 5000.0),
    *_axes(("MC_ROLL_KW", "MC_PITCH_KW", "MC_YAW_KW"), "k_w", 0.0, 500.0),
    *_axes(("MC_ROLL_KI", "MC_PITCH_KI", "MC_YAW_KI"), "k_i", 0.0, 50000.0),
    ParamSpec("MC_ATT_I_LIM", "att_i_limit", None, 0.0, 10.0),
    ParamSpec("MC_RATE_MAX", "rate_max_rad_s", None, 10.0, 3600.0, math.pi / 180.0),
    ParamSpec("MPC_TILTMAX_AIR", "tilt_max_rad", None, 5.0, 89.0, math.pi / 180.0),
    *_axes(("MPC_X_P", "MPC_Y_P", "MPC_Z_P"), "pos_kp", 0.0, 50.0),
    *_axes(("MPC_X_VEL_P", "MPC_Y_VEL_P", "MPC_Z_VEL_P"), "vel_kp", 0.0, 100.0),
    *_axes(("MPC_X_VEL_I", "MPC_Y_VEL_I", "MPC_Z_VEL_I"), "vel_ki", 0.0, 100.0),
    ParamSpec("MPC_XY_VEL_MAX", "vel_max_xy_m_s", None, 0.1, 20.0),
    ParamSpec("MPC_Z_VEL_MAX", "vel_max_z_m_s", None, 0.1, 10.0),
    ParamSpec("MPC_THR_HOVER", "hover_thrust", None, 0.0, 1.0),
    ParamSpec("MPC_LAND_SPEED", "land_speed_m_s", None, 0.05, 5.0),
    ParamSpec("MIS_TAKEOFF_ALT", "takeoff_alt_m", None, 0.2, 50.0),
    ParamSpec("COM_OF_LOSS_T", "offboard_loss_timeout_s", None, 0.05, 30.0),
    ParamSpec("COM_OBL_RC_ACT", "offboard_loss_action", None, 0.0, 5.0, integer=True),
    ParamSpec("COM_DISARM_LAND", "auto_disarm_s", None, 0.0, 60.0),
    ParamSpec("COM_DISARM_PRFLT", "preflight_disarm_s", None, 0.0, 600.0),
    ParamSpec("ATT_W_ACC", "est_att_gain", None, 0.0, 50.0),
    ParamSpec("EKF_POS_GAIN", "est_pos_gain", 0, 0.0, 100.0),
    ParamSpec("EKF_VEL_GAIN", "est_pos_gain", 1, 0.0, 100.0),
    ParamSpec("EKF_ABIAS_GAIN", "est_pos_gain", 2, 0.0, 100.0),
)
assert all(len(p.name) <= 16 for p in PARAM_TABLE), "MAVLink param_id holds 16 characters"

_BY_NAME = {p.name: p for p in PARAM_TABLE}


def param_is_integer(name: str) -> bool:
    """Whether the parameter is INT32 (as in PX4) rather than FLOAT."""
    spec = _BY_NAME.get(name)
    if spec is None:
        raise ParamError(f"no parameter named {name!r}")
    return spec.integer


def param_names() -> list[str]:
    return [p.name for p in PARAM_TABLE]


def get_param(params: AutopilotParams, name: str) -> float:
    """The wire value of a parameter (degrees where PX4 uses degrees)."""
    spec = _BY_NAME.get(name)
    if spec is None:
        raise ParamError(f"no parameter named {name!r}")
    v = getattr(params, spec.attr)
    if spec.index is not None:
        v = v[spec.index]
    return float(v) / spec.scale


def set_param(params: AutopilotParams, name: str, value: float) -> float:
    """Set a parameter from its wire value; returns the value now in effect (wire units)."""
    spec = _BY_NAME.get(name)
    if spec is None:
        raise ParamError(f"no parameter named {name!r}")
    if not math.isfinite(value) or value < spec.lo or value > spec.hi:
        raise ParamError(f"{name} = {value} is outside [{spec.lo}, {spec.hi}]")
    internal = value * spec.scale
    if spec.index is None:
        setattr(params, spec.attr, internal)
    else:
        getattr(params, spec.attr)[spec.index] = internal
    return get_param(params, name)
