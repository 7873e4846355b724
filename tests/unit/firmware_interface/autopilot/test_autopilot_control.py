"""Geometric attitude control, position control, mixer and thrust mapping of the autopilot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from firmware_interface import frames
from firmware_interface.autopilot.control import (
    AttitudeController,
    PositionController,
    attitude_error,
    rot9_from_b3_yaw,
)
from firmware_interface.autopilot.mixer import Mixer, allocation_matrix
from firmware_interface.autopilot.params import AutopilotParams
from firmware_interface.scenario import VehicleConfig, load_case

J = (0.007, 0.007, 0.012)


def r9(R: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(R).reshape(9))


def test_error_function_matches_definition() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = frames.euler_to_rot(*rng.uniform(-1.0, 1.0, 3))
        Rd = frames.euler_to_rot(*rng.uniform(-1.0, 1.0, 3))
        want = 0.5 * frames.vee(Rd.T @ R - R.T @ Rd)
        # Pure float arithmetic against numpy: rounding only.
        assert_allclose(attitude_error(r9(R), r9(Rd)), want, atol=1e-12)


def test_zero_moment_at_target() -> None:
    ctl = AttitudeController(J, AutopilotParams())
    R = r9(frames.euler_to_rot(0.2, -0.1, 1.0))
    M = ctl.update(0.004, R, (0.0, 0.0, 0.0), R)
    assert_allclose(M, 0.0, atol=1e-15)  # e_R = e_W = 0 exactly


def test_roll_error_moment_sign_frd_and_flu() -> None:
    ctl = AttitudeController(J, AutopilotParams())
    # FRD: vehicle rolled right (+10 deg) with a level target needs a negative (left) roll moment.
    R = r9(frames.euler_to_rot(math.radians(10.0), 0.0, 0.0))
    mx, my, mz = ctl.update(0.004, R, (0.0, 0.0, 0.0), r9(np.eye(3)), integrate=False)
    assert mx < 0.0
    assert abs(my) < 1e-12 and abs(mz) < 1e-12
    # The same situation in FLU: roll keeps its sign (frames.py), so the FLU moment is also
    # negative about x: M_FLU = C M_FRD.
    m_flu = frames.frd_to_b([mx, my, mz])
    assert m_flu[0] < 0.0
    # Pitch nose-up error (+pitch in FRD) needs a nose-down (negative) pitch moment.
    R = r9(frames.euler_to_rot(0.0, math.radians(10.0), 0.0))
    assert ctl.update(0.004, R, (0.0, 0.0, 0.0), r9(np.eye(3)), integrate=False)[1] < 0.0


def test_rate_damping_opposes_rotation() -> None:
    ctl = AttitudeController(J, AutopilotParams())
    I9 = r9(np.eye(3))
    M = ctl.update(0.004, I9, (1.0, -1.0, 0.5), I9, integrate=False)
    assert M[0] < 0.0 and M[1] > 0.0 and M[2] < 0.0


def test_closed_loop_attitude_converges() -> None:
    # Rigid-body rotation integrated with the controller in the loop (no saturation).
    ctl = AttitudeController(J, AutopilotParams())
    R = frames.euler_to_rot(0.6, -0.4, 0.8)
    w = np.zeros(3)
    Jm = np.diag(J)
    Rd = frames.euler_to_rot(-0.1, 0.05, -0.3)
    dt = 0.004  # the control period, one per HIL_SENSOR
    for _ in range(10000):
        M: np.ndarray = np.asarray(
            ctl.update(dt, r9(R), (float(w[0]), float(w[1]), float(w[2])), r9(Rd))
        )
        wdot = np.linalg.solve(Jm, M - np.cross(w, Jm @ w))
        w = w + wdot * dt
        R = R @ (np.eye(3) + frames.hat(w * dt))
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(Rd.T @ R) - 1) / 2))))
    # 40 s: the integral settled too, > 3 of yaw's integral times 1 / (att_k_i_ratio kW) = 12.5 s
    assert ang < 0.05


def test_b3_yaw_construction() -> None:
    R = rot9_from_b3_yaw((0.0, 0.0, 1.0), 0.7)
    assert_allclose(np.array(R).reshape(3, 3), frames.euler_to_rot(0.0, 0.0, 0.7), atol=1e-12)


def test_position_controller_hover_and_direction() -> None:
    p = AutopilotParams()
    ctl = PositionController(0.76, 24.0, 9.80665, p)
    I9 = r9(np.eye(3))
    Rd, u = ctl.update(
        0.004, [0.0, 0.0, -1.0], [0.0] * 3, I9, (0.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), 0.0
    )
    assert_allclose(u, 0.76 * 9.80665 / 24.0, rtol=1e-12)  # hover: T = m g exactly
    assert_allclose(np.array(Rd).reshape(3, 3), np.eye(3), atol=1e-12)
    # Target to the north: tilt nose down (negative pitch in FRD) to accelerate north.
    Rd, _ = ctl.update(
        0.004, [0.0, 0.0, -1.0], [0.0] * 3, I9, (1.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), 0.0
    )
    roll, pitch, _ = frames.rot_to_euler(np.array(Rd).reshape(3, 3))
    assert pitch < -0.05 and abs(roll) < 1e-9
    # Tilt limit holds for a huge error.
    Rd, _ = ctl.update(
        0.004, [0.0, 0.0, -1.0], [0.0] * 3, I9, (100.0, 0.0, -1.0), (0, 0, 0), (0, 0, 0), 0.0
    )
    tilt = math.acos(Rd[8])
    assert tilt <= p.tilt_max_rad + 1e-9


# ---- mixer --------------------------------------------------------------------------------


@pytest.fixture
def veh() -> VehicleConfig:
    return load_case(3).vehicle


def test_allocation_inverts_exactly(veh: VehicleConfig) -> None:
    A = allocation_matrix(veh)
    mix = Mixer(veh)
    w = (9.0, 0.05, -0.04, 0.01)  # well inside the envelope: no saturation
    c = mix.mix(w[0] / mix.thrust_max_n, *w[1:])
    assert not mix.saturated
    assert_allclose(A @ np.array(mix.thrusts), w, rtol=1e-12, atol=1e-12)
    assert_allclose(mix.wrench(c), w, rtol=1e-9, atol=1e-12)


def test_allocation_geometry_px4_quad_x(veh: VehicleConfig) -> None:
    A = allocation_matrix(veh)
    # M1 front-right: lifts the right side (negative roll) and the nose (positive pitch), CCW -> +z.
    assert A[1, 0] < 0 and A[2, 0] > 0 and A[3, 0] > 0
    # M2 rear-left: positive roll, negative pitch, CCW.
    assert A[1, 1] > 0 and A[2, 1] < 0 and A[3, 1] > 0
    # M3 front-left CW, M4 rear-right CW.
    assert A[1, 2] > 0 and A[2, 2] > 0 and A[3, 2] < 0
    assert A[1, 3] < 0 and A[2, 3] < 0 and A[3, 3] < 0


@pytest.mark.parametrize("u", [0.0, 0.01, 0.2, 0.3165, 0.5, 0.77, 1.0])
def test_thrust_mapping_exact(veh: VehicleConfig, u: float) -> None:
    mix = Mixer(veh)
    c = mix.mix(u, 0.0, 0.0, 0.0)
    T = sum(mix.command_to_thrust(ci) for ci in c)
    T_max = 4.0 * veh.k_f * veh.omega_max_rad_s**2
    # The inversion of T = k_f omega^2 is exact up to floating point rounding.
    assert pytest.approx(u * T_max, rel=1e-9, abs=1e-12) == T


def test_desaturation_keeps_roll_pitch(veh: VehicleConfig) -> None:
    mix = Mixer(veh)
    # Near full collective with a roll/pitch demand and a large yaw demand: roll and pitch must
    # be delivered exactly, collective and yaw give way.
    mx, my, mz = 0.3, -0.2, 0.15
    c = mix.mix(0.95, mx, my, mz)
    assert mix.saturated
    T, Mx, My, Mz = mix.wrench(c)
    assert_allclose((Mx, My), (mx, my), rtol=1e-9)
    assert 0.95 * mix.thrust_max_n > T
    assert abs(Mz) <= abs(mz) + 1e-12
    assert all(0.0 <= ci <= 1.0 for ci in c)
    # At low collective the roll moment is still delivered (the collective is raised).
    c = mix.mix(0.0, 0.2, 0.0, 0.0)
    assert_allclose(mix.wrench(c)[1], 0.2, rtol=1e-9)
