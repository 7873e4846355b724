"""Run-time parameters of the simulated autopilot and the MAVLink PARAM protocol table.

One schema: every value starts from the scenario (its ``[autopilot]`` section, and
``mission.takeoff_alt_m``), and the PARAM table takes its PX4-style names, units and ranges
from the scenario fields (``px4=`` in firmware_interface/scenario.py). The PARAM protocol
(PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE, PROTOCOLS.md section 2) reads and
writes them by those names, as MAV_PARAM_TYPE_REAL32 but for PX4's INT32 choices, so MAVProxy
and QGroundControl can tune the gains while flying.
"""

# _from() returns a dataclasses.field with a default_factory, which RUF009 does not see.
# ruff: noqa: RUF009

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from firmware_interface.scenario import Scenario

__all__ = [
    "PARAM_TABLE",
    "AutopilotParams",
    "ParamError",
    "ParamSpec",
    "get_param",
    "param_is_integer",
    "param_names",
    "scenario_field",
    "set_param",
]

_DEFAULT_SCENARIO = Scenario()


class ParamError(KeyError):
    """An unknown parameter name or a value outside its range."""


def scenario_field(key: str) -> dataclasses.Field[Any]:
    """The scenario field of dotted key ``key`` ("autopilot.att_k_r"): default, unit, range."""
    section, name = key.split(".")
    return next(
        f for f in dataclasses.fields(getattr(_DEFAULT_SCENARIO, section)) if f.name == name
    )


def _scale(meta: Any) -> float:
    """Run-time value over scenario value: angles in radians inside, degrees in the scenario."""
    return math.pi / 180.0 if meta["unit"] in ("deg", "deg/s") else 1.0


def _value(sc: Scenario, key: str) -> Any:
    """Scenario value ``key`` as the run-time value: lists, radians, a choice's PX4 value."""
    section, name = key.split(".")
    v = getattr(getattr(sc, section), name)
    meta = scenario_field(key).metadata
    if meta["px4_enum"] is not None:
        return float(meta["px4_enum"].index(v))
    if isinstance(v, tuple):
        return [x * _scale(meta) for x in v]
    return v * _scale(meta)


def _initial(keys: tuple[str, ...], sc: Scenario) -> Any:
    """The product of the scenario values ``keys``, per axis (a scalar applies to each)."""
    values = [_value(sc, k) for k in keys]
    if len(values) == 1:
        return values[0]
    out = [1.0, 1.0, 1.0]
    for v in values:
        out = [o * (v[i] if isinstance(v, list) else v) for i, o in enumerate(out)]
    return out


def _from(*keys: str, px4: tuple[str, ...] | None = None) -> Any:
    """A run-time value that starts from scenario value ``keys`` (or their product), the
    default scenario's by default. ``px4`` names its parameters where the scenario field
    does not (a derived value, or one from outside ``[autopilot]``)."""
    return field(
        default_factory=lambda: _initial(keys, _DEFAULT_SCENARIO),
        metadata={"keys": keys, "px4": px4},
    )


@dataclass
class AutopilotParams:
    """Mutable gains and limits; the controller and commander read them every tick.

    The scenario's units, but angles in radians (AutopilotConfig documents each value);
    ``AutopilotParams()`` is the default scenario's.
    """

    k_r: list[float] = _from("autopilot.att_k_r")  # 1/s^2, scaled by J
    k_w: list[float] = _from("autopilot.att_k_w")  # 1/s, scaled by J
    # 1/s^3, scaled by J: k_I = att_k_i_ratio kW kR per axis (AutopilotConfig: why)
    k_i: list[float] = _from(
        "autopilot.att_k_i_ratio",
        "autopilot.att_k_w",
        "autopilot.att_k_r",
        px4=("MC_ROLL_KI", "MC_PITCH_KI", "MC_YAW_KI"),
    )
    att_i_limit: float = _from("autopilot.att_i_limit")
    rate_max_rad_s: float = _from("autopilot.rate_max_dps")
    tilt_max_rad: float = _from("autopilot.tilt_max_deg")
    pos_kp: list[float] = _from("autopilot.pos_kp")
    vel_kp: list[float] = _from("autopilot.vel_kp")
    vel_ki: list[float] = _from("autopilot.vel_ki")
    vel_max_xy_m_s: float = _from("autopilot.vel_max_xy_m_s")
    vel_max_z_m_s: float = _from("autopilot.vel_max_z_m_s")
    hover_thrust: float = _from("autopilot.hover_thrust")  # 0 = computed from mass and T_max
    land_speed_m_s: float = _from("autopilot.land_speed_m_s")
    takeoff_alt_m: float = _from("mission.takeoff_alt_m", px4=("MIS_TAKEOFF_ALT",))
    offboard_loss_timeout_s: float = _from("autopilot.offboard_loss_timeout_s")
    offboard_loss_action: float = _from("autopilot.offboard_loss_action")  # the PX4 value
    auto_disarm_s: float = _from("autopilot.auto_disarm_s")
    preflight_disarm_s: float = _from("autopilot.preflight_disarm_s")
    est_att_gain: float = _from("autopilot.estimator_att_gain")
    est_pos_gain: list[float] = _from("autopilot.estimator_pos_gain")

    @classmethod
    def from_scenario(cls, sc: Scenario) -> AutopilotParams:
        return cls(**{f.name: _initial(f.metadata["keys"], sc) for f in dataclasses.fields(cls)})


# PX4's COM_OBL_RC_ACT value that lands; the others hold position (PROTOCOLS.md section 2).
OBL_ACT_LAND = float(
    scenario_field("autopilot.offboard_loss_action").metadata["px4_enum"].index("land")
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


def _specs(f: dataclasses.Field[Any]) -> list[ParamSpec]:
    """The PARAM entries of one AutopilotParams attribute, from its scenario fields' schema:
    the wire value is the scenario value (the product's range for a product)."""
    metas = [scenario_field(k).metadata for k in f.metadata["keys"]]
    names: tuple[str, ...] = f.metadata["px4"] or metas[0]["px4"]
    enum = metas[0]["px4_enum"]
    if enum is not None:
        lo, hi = 0.0, float(len(enum) - 1)
    else:
        assert len(metas) == 1 or all(m["min"] >= 0.0 for m in metas), "a product's range"
        lo = math.prod(m["min"] for m in metas)
        hi = math.prod(m["max"] for m in metas)
    scale = math.prod(_scale(m) for m in metas)
    return [
        ParamSpec(n, f.name, None if len(names) == 1 else i, lo, hi, scale, enum is not None)
        for i, n in enumerate(names)
    ]


PARAM_TABLE: tuple[ParamSpec, ...] = tuple(
    s for f in dataclasses.fields(AutopilotParams) for s in _specs(f)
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
