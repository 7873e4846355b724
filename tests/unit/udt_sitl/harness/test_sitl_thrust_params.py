"""The real SITL runs configure the firmware's thrust model to the plant's rotors.

The companion sends normalized thrust u and means T = u T_max (docs/INTERFACES.md). The
plant's rotor gives k_f (c omega_max)^2 for a motor command c (omega_min 0), so the firmware
must output c = sqrt(u). These tests run the firmware's own output laws, written from their
sources, with the parameters the launcher gives each SITL, then the plant's command mapping
and rotor law, and ask for T = u T_max:

- PX4 (src/lib/mixer_module/functions/FunctionMotors.hpp, ``updateValues``): with
  THR_MDL_FAC = a in (0, 1], rel_thrust = a x^2 + (1 - a) x is solved for the output x; at 0
  the output is the thrust itself;
- ArduPilot (AP_Motors_Thrust_Linearization ``thrust_to_actuator`` and
  ``apply_thrust_curve_and_volt_scaling``, AP_MotorsMulticopter ``output_to_pwm``): actuator =
  SPIN_MIN + (SPIN_MAX - SPIN_MIN) ((e - 1) + sqrt((1 - e)^2 + 4 e u)) / (2 e), e = MOT_THST_EXPO,
  PWM = MOT_PWM_MIN + (MOT_PWM_MAX - MOT_PWM_MIN) actuator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_interface.ardupilot_json import pwm_to_motor
from firmware_interface.scenario import load_case
from udt_sitl.harness.sitl import PX4_SITL_PARAMS, ardupilot_sitl_params

SC = load_case(3)
U = np.linspace(0.0, 1.0, 201)


def _plant_thrust_fraction(c: float) -> float:
    v = SC.vehicle
    assert v.omega_min_rad_s == 0.0  # the premise: omega = c omega_max
    omega = c * v.omega_max_rad_s
    return v.k_f * omega**2 / v.rotor_thrust_max_n


def _px4_output(u: float, thr_mdl_fac: float) -> float:
    a = thr_mdl_fac
    if a <= 0.0:
        return u
    b = 1.0 - a
    return -b / (2.0 * a) + math.sqrt(b * b / (4.0 * a * a) + u / a) if u > 0.0 else 0.0


def _ardupilot_pwm(u: float, p: dict[str, float]) -> int:
    e = p["MOT_THST_EXPO"]
    ratio = u if e == 0.0 else ((e - 1.0) + math.sqrt((1.0 - e) ** 2 + 4.0 * e * u)) / (2.0 * e)
    act = p["MOT_SPIN_MIN"] + (p["MOT_SPIN_MAX"] - p["MOT_SPIN_MIN"]) * ratio
    return round(p["MOT_PWM_MIN"] + (p["MOT_PWM_MAX"] - p["MOT_PWM_MIN"]) * act)


def test_px4_sitl_thrust_model_gives_the_companions_thrust() -> None:
    fac = float(PX4_SITL_PARAMS["THR_MDL_FAC"])
    got = [_plant_thrust_fraction(_px4_output(u, fac)) for u in U]
    np.testing.assert_allclose(got, U, atol=1e-12)  # exact law: round-off only
    # PX4's default (0) would fly u^2: a hover command of 0.5 would give a quarter of T_max
    assert _plant_thrust_fraction(_px4_output(0.5, 0.0)) == pytest.approx(0.25)


def test_ardupilot_sitl_thrust_curve_gives_the_companions_thrust() -> None:
    p = {k: float(v) for k, v in ardupilot_sitl_params(SC.arm.ardupilot_servo).items()}
    assert p["GUID_OPTIONS"] == 8 and p["FRAME_CLASS"] == 1 and p["FRAME_TYPE"] == 1
    assert p["ATC_ANGLE_BOOST"] == 0  # GUIDED's set_throttle_out(thrust, true): no 1/cos boost
    assert p["MOT_SPIN_ARM"] <= p["MOT_SPIN_MIN"]  # ArduPilot's arming check
    got = [_plant_thrust_fraction(pwm_to_motor(_ardupilot_pwm(u, p))) for u in U]
    # ArduPilot outputs whole microseconds: c within 0.5e-3 of sqrt(u), so T / T_max within
    # 2 sqrt(u) 0.5e-3 + (0.5e-3)^2 <= 1.0e-3 + 2.5e-7
    np.testing.assert_allclose(got, U, atol=1.0e-3 + 2.5e-7)
    # ArduPilot's defaults (expo 0.65, spin 0.15..0.95) would not: 0.5 gives 0.45 T_max (-10 %)
    dflt = {**p, "MOT_THST_EXPO": 0.65, "MOT_SPIN_MIN": 0.15, "MOT_SPIN_MAX": 0.95}
    assert abs(_plant_thrust_fraction(pwm_to_motor(_ardupilot_pwm(0.5, dflt))) - 0.5) > 0.04
