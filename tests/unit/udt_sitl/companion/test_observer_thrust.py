"""The companion's rotor model (udt_sitl.companion.thrust): command -> lagged speed -> thrust, torques."""

from __future__ import annotations

import math

import numpy as np
from numpy.testing import assert_allclose

from firmware_interface.scenario import load_case
from udt_sitl.companion.thrust import (
    RotorModel,
    motor_cmds_from_outputs,
    normalized_thrust,
    rotor_lag_step,
    thrust_from_normalized,
)

V = load_case(3).vehicle


def test_full_command_is_thrust_max() -> None:
    T, tau = RotorModel(V).wrench_from_cmds(np.ones(4))
    # PHYSICS.md: k_f omega_max^2 = 6.0 N per rotor, 24 N total; equal rotors give no torque.
    assert_allclose(T, 4 * V.k_f * V.omega_max_rad_s**2, rtol=1e-12)
    assert_allclose(T, 24.0, rtol=2e-3)
    assert_allclose(tau, 0.0, atol=1e-12)


def test_step_matches_reference_lag() -> None:
    rng = np.random.default_rng(0)
    r = RotorModel(V)
    om = np.zeros(4)
    for _ in range(100):
        c = rng.uniform(-0.1, 1.1, 4)
        T, tau = r.step(c, 0.02)
        om = rotor_lag_step(om, r.omega_cmd(np.clip(c, 0, 1)), 0.02, V.tau_up_s, V.tau_down_s)
        ti = V.k_f * om**2
        assert_allclose(T, ti.sum(), rtol=1e-12)
        assert_allclose(tau, r.torque_map @ ti, atol=1e-14)


def test_lag_time_constants() -> None:
    # Up with tau_up, down with tau_down: after one time constant 63 % of the step.
    w = rotor_lag_step(np.zeros(4), np.full(4, 100.0), V.tau_up_s, V.tau_up_s, V.tau_down_s)
    assert_allclose(w, 100.0 * (1 - math.exp(-1)), rtol=1e-12)
    w = rotor_lag_step(np.full(4, 100.0), np.zeros(4), V.tau_down_s, V.tau_up_s, V.tau_down_s)
    assert_allclose(w, 100.0 * math.exp(-1), rtol=1e-12)


def test_torque_signs_quad_x() -> None:
    # PX4 quad-X order: M1 front-right CCW, M2 rear-left CCW, M3 front-left CW, M4 rear-right CW.
    r = RotorModel(V)
    base = np.full(4, 0.5)
    # More thrust on the left rotors (M2, M3 sit at +y in FLU): torque x = y T > 0.
    _, tau = r.wrench_from_cmds(base + np.array([0, 0.1, 0.1, 0]))
    assert tau[0] > 0 and abs(tau[1]) < 1e-12
    # Front rotors (M1, M3) up: pitch nose up = negative torque about +Y_FLU (x T -> -x T).
    _, tau = r.wrench_from_cmds(base + np.array([0.1, 0, 0.1, 0]))
    assert tau[1] < 0 and abs(tau[0]) < 1e-12
    # CCW rotors (M1, M2) faster: reaction torque clockwise seen from above (-z FLU).
    _, tau = r.wrench_from_cmds(base + np.array([0.1, 0.1, 0, 0]))
    assert tau[2] < 0


def test_outputs_and_normalized() -> None:
    assert_allclose(motor_cmds_from_outputs([0.2, 1500.0, 2000.0, -0.5]), [0.2, 0.5, 1.0, 0.0])
    assert_allclose(normalized_thrust(6.0, 24.0), 0.25)
    assert_allclose(thrust_from_normalized(0.25, 24.0), 6.0)
