"""The paper's controller equations (Sec. IV) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from firmware_interface.frames import quat_ned_frd_to_w_b, quat_to_rot, rot_to_euler
from udt_sitl.companion import model
from udt_sitl.companion.controller import (
    ForcePidState,
    ZIntegrator,
    attitude_setpoint,
    force_pid_step,
    interaction_switch,
    joint_and_roll,
    normalized_thrust,
    thrust_baseline,
    thrust_interaction,
    thrust_interaction_ff,
    tilt_factor,
    tilt_from_position,
)
from udt_sitl.companion.observer import rot_x

G = 9.80665
M_B, M_T = 0.68, 0.76


def test_joint_and_roll_case3_and_positive_beta() -> None:
    # Case 3: beta = -60, phi0 = 10 -> alpha_d = -50, phi = -10 (k_s = -1).
    a, p = joint_and_roll(math.radians(-60), math.radians(10))
    assert_allclose([math.degrees(a), math.degrees(p)], [-50.0, -10.0], atol=1e-12)
    a, p = joint_and_roll(math.radians(30), math.radians(5))
    assert_allclose([math.degrees(a), math.degrees(p)], [25.0, 5.0], atol=1e-12)


def test_thrust_baseline_hand_values() -> None:
    # 0.1 m low, 0.2 m/s sinking, level: T = 6*0.1 + 4*0.2 + 0 + 0.76 g = 8.853054 N.
    T = thrust_baseline(0.9, -0.2, 1.0, 0.0, 0.0, 1.0, M_B, M_T, G, 6.0, 4.0)
    assert_allclose(T, 0.6 + 0.8 + 0.76 * G, rtol=1e-12)
    # Tilted 30 deg, on the reference, accelerating up at 1 m/s^2 with the reference.
    T = thrust_baseline(1.0, 0.0, 1.0, 0.0, 1.0, math.cos(math.radians(30)), M_B, M_T, G, 6.0, 4.0)
    assert_allclose(T, (0.68 * 1.0 + 0.76 * G) / math.cos(math.radians(30)), rtol=1e-12)


def test_thrust_baseline_is_stabilizing() -> None:
    # A 1-D vertical point mass under T_base returns to z_d (z up): the sign convention works.
    dt = 0.004
    z, vz = 0.5, 0.0
    for _ in range(int(10 / dt)):
        T = thrust_baseline(z, vz, 1.0, 0.0, 0.0, 1.0, M_B, M_T, G, 6.0, 4.0)
        vz += dt * (T / M_T - G)
        z += dt * vz
    # 10 s is > 5 time constants of the PD (k_p / m ~ 8 s^-2, damping 0.95): settled to 1 mm.
    assert abs(z - 1.0) < 1e-3
    # With a 0.5 N unmodelled weight the integrator removes the offset (slow mode k_p / k_i = 6 s,
    # so 40 s leaves e^-6 of the 0.08 m initial offset).
    z, vz, zi = 1.0, 0.0, ZIntegrator(1.0, 2.0)
    for _ in range(int(40 / dt)):
        T = thrust_baseline(z, vz, 1.0, 0.0, 0.0, 1.0, M_B, M_T, G, 6.0, 4.0, zi.step(1.0 - z, dt))
        vz += dt * ((T - 0.5) / M_T - G)
        z += dt * vz
    assert abs(z - 1.0) < 2e-3
    assert_allclose(zi.value_n, 0.5, atol=0.02)


def test_interaction_thrust_hand_values() -> None:
    # Case 3 at the reference: T_1 = (m_t g + f cos 60) / cos 10 = the model's T_sum^d.
    pose = model.pose_for_roll(math.radians(-60), math.radians(-10), M_T * G)
    c = math.cos(math.radians(10))
    T1 = thrust_interaction_ff(
        1.5, 0.0, 1.5, 0.0, 0.0, c, M_B, M_T, G, 6.0, 4.0, float(pose.force_n), math.radians(60)
    )
    assert_allclose(T1, (M_T * G + float(pose.force_n) * 0.5) / c, rtol=1e-12)
    # Z-balance of the model: T_sum cos(phi0) = G_t + f_E cos(beta0), so T_1 = T_sum^d exactly.
    assert_allclose(T1, float(pose.thrust_n), rtol=1e-12)
    assert_allclose(thrust_interaction(T1, 0.5, c), T1 + 0.5 / c, rtol=1e-12)


def test_force_pid_hand_values_and_antiwindup() -> None:
    s = ForcePidState()
    # e = 2 - 1.5 = 0.5: u = 0.5*0.5 + 1.5*0.5*0.02 = 0.265 (no derivative on the first step).
    u, s = force_pid_step(s, 2.0, 1.5, 0.02, 0.5, 0.02, 1.5, 2.0)
    assert_allclose(u, 0.25 + 0.015, rtol=1e-12)
    # Estimate rises 0.1 N in 20 ms: raw derivative 5 N/s, filtered 5 * 0.02 / (0.1 + 0.02);
    # e = 0.4, I = 0.015 + 0.012.
    s1 = s
    u, s = force_pid_step(s1, 2.0, 1.6, 0.02, 0.5, 0.02, 1.5, 2.0)
    assert_allclose(u, 0.2 - 0.02 * 5.0 * 0.02 / 0.12 + 0.027, rtol=1e-12)
    # Unfiltered (d_filter_s = 0): the paper's raw derivative -0.02 * 5 = -0.1.
    u, _ = force_pid_step(s1, 2.0, 1.6, 0.02, 0.5, 0.02, 1.5, 2.0, d_filter_s=0.0)
    assert_allclose(u, 0.2 - 0.1 + 0.027, rtol=1e-12)
    # A large lasting error saturates the integral term at its limit and u_f at its bound.
    for _ in range(1000):
        u, s = force_pid_step(s, 10.0, 0.0, 0.02, 0.5, 0.02, 1.5, 2.0)
    assert s.integral_term_n == 2.0
    assert u == 3.0
    u, _ = force_pid_step(s, 10.0, 0.0, 0.02, 0.5, 0.02, 1.5, 2.0, u_limit_n=100.0)
    assert_allclose(u, 5.0 + 2.0, rtol=1e-12)


@pytest.mark.parametrize(("d_filter_s", "stable"), [(0.1, True), (0.0, False)])
def test_force_loop_rigid_contact_stability(d_filter_s: float, stable: bool) -> None:
    # A rigid contact: the force follows the thrust correction one control period later,
    # f_{k+1} = f_0 + cos(alpha0) u_k (cos 25 deg ~ 0.9, case 1). The filtered derivative
    # converges to f_E^d; the raw one-sample derivative (K_df / dt = 1) limit-cycles.
    s = ForcePidState()
    f, f0, fd = 1.0, 1.0, 1.537
    hist = []
    for _ in range(1000):  # 20 s: > 10 time constants of the integral action
        u, s = force_pid_step(s, fd, f, 0.02, 0.5, 0.02, 1.5, 2.0, d_filter_s=d_filter_s)
        f = f0 + math.cos(math.radians(25)) * u
        hist.append(f)
    late = np.array(hist[-50:])
    if stable:
        assert np.max(np.abs(late - fd)) < 1e-3
    else:
        assert np.max(np.abs(late - fd)) > 0.5


def test_switch_latches() -> None:
    assert not interaction_switch(False, 0.29, 0.3)
    assert interaction_switch(False, 0.31, 0.3)
    assert interaction_switch(True, 0.0, 0.3)


def test_tilt_factor_floor() -> None:
    assert_allclose(tilt_factor(rot_x(math.radians(20))), math.cos(math.radians(20)), rtol=1e-12)
    assert tilt_factor(rot_x(math.radians(80))) == 0.5


def test_tilt_from_position_directions_and_limit() -> None:
    # 0.1 m short in +x: pitch forward (positive pitch in NWU/FLU tilts thrust to +x).
    r, p = tilt_from_position(
        np.array([0.1, 0, 0]), np.zeros(3), np.zeros(3), 2.0, 2.5, G, math.radians(35)
    )
    assert_allclose(p, math.atan2(0.2, G), rtol=1e-12) and abs(r) < 1e-15
    # 0.1 m short in +y (west): negative roll tilts thrust to +y (thrust dir y = -sin roll).
    r, p = tilt_from_position(
        np.array([0, 0.1, 0]), np.zeros(3), np.zeros(3), 2.0, 2.5, G, math.radians(35)
    )
    assert r < 0 and abs(p) < 1e-15
    R = rot_x(r)
    assert R[1, 2] > 0
    # A huge error is clamped to the tilt limit.
    r, p = tilt_from_position(
        np.array([50.0, 0, 0]), np.zeros(3), np.zeros(3), 2.0, 2.5, G, math.radians(35)
    )
    assert_allclose(p, math.radians(35), rtol=1e-12)


@pytest.mark.parametrize(("roll", "pitch"), [(-0.17, 0.0), (0.2, -0.1), (0.0, 0.3)])
def test_attitude_setpoint_roundtrip(roll: float, pitch: float) -> None:
    q = attitude_setpoint(roll, pitch)
    assert_allclose(np.linalg.norm(q), 1.0, rtol=1e-12)
    # Back to the internal frame: same roll, pitch, yaw 0 (frames.py conversion, w,x,y,z).
    rr, pp, yy = rot_to_euler(quat_to_rot(quat_ned_frd_to_w_b(q)))
    assert_allclose([rr, pp, yy], [roll, pitch, 0.0], atol=1e-12)
    # On the wire roll keeps its sign (conjugation by a rotation about x).
    wr, _, _ = rot_to_euler(quat_to_rot(q))
    assert_allclose(wr, roll, atol=1e-12)


def test_normalized_thrust() -> None:
    assert_allclose(normalized_thrust(12.0, 24.0), 0.5, rtol=1e-12)
    assert normalized_thrust(30.0, 24.0, "ardupilot") == 1.0
    assert normalized_thrust(-1.0, 24.0) == 0.0
    with pytest.raises(ValueError, match="unsupported autopilot"):
        normalized_thrust(1.0, 24.0, "betaflight")


@pytest.mark.parametrize(("beta_deg", "roll_deg"), [(-60, -10), (-30, -5), (45, 12)])
def test_force_loop_well_posed_with_friction(beta_deg: float, roll_deg: float) -> None:
    # PHYSICS hint: at fixed roll the normal force on the surface is f_n = T cos(alpha0) -
    # G_t cos(beta0) (thrust and weight projected on n); at T = T_sum^d it equals f_E^d and the
    # tangential balance leaves zero friction.
    Gt = M_T * G
    pose = model.pose_for_roll(math.radians(beta_deg), math.radians(roll_deg), Gt)
    beta, phi = math.radians(beta_deg), math.radians(roll_deg)
    n = rot_x(beta) @ np.array([0, 0, 1.0])
    t_dir = rot_x(beta) @ np.array([0, 1.0, 0])
    for T in (float(pose.thrust_n) * 0.9, float(pose.thrust_n), float(pose.thrust_n) * 1.1):
        thrust_w = T * (rot_x(phi) @ np.array([0, 0, 1.0]))
        net = thrust_w - np.array([0, 0, Gt])
        f_n = float(net @ n)
        assert_allclose(
            f_n, T * math.cos(float(abs(pose.alpha))) - Gt * math.cos(abs(beta)), rtol=1e-12
        )
    thrust_w = float(pose.thrust_n) * (rot_x(phi) @ np.array([0, 0, 1.0]))
    net = thrust_w - np.array([0, 0, Gt])
    assert_allclose(net @ n, float(pose.force_n), rtol=1e-9)
    assert_allclose(net @ t_dir, 0.0, atol=1e-9)


def test_attitude_setpoint_floats_are_the_frames_form_bit_for_bit() -> None:
    # The plain-float setpoint (the mission's hot path) against euler_to_rot / rot_to_quat /
    # quat_w_b_to_ned_frd of firmware_interface.frames: the same bits (signs of zero too), in
    # every branch of Shepperd's method (large angles reach the non-trace branches).
    import numpy as np

    from firmware_interface.frames import euler_to_rot, quat_w_b_to_ned_frd, rot_to_quat
    from udt_sitl.companion.controller import attitude_setpoint_floats

    rng = np.random.default_rng(3)
    for k in range(3000):
        r, p, y = rng.uniform(-math.pi, math.pi, 3) if k % 2 else rng.normal(0.0, 0.2, 3)
        y = 0.0 if k % 3 == 0 else y
        ref = quat_w_b_to_ned_frd(rot_to_quat(euler_to_rot(r, p, y)))
        got = np.array(attitude_setpoint_floats(r, p, y))
        assert np.array_equal(got, ref)
        assert np.array_equal(np.signbit(got), np.signbit(ref))
