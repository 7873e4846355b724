"""The autopilot's estimator on synthetic HIL sensor data (PROTOCOLS.md section 1 noise)."""

from __future__ import annotations

import math

import numpy as np

from firmware_interface import frames
from firmware_interface.autopilot.estimator import (
    AttitudeEstimator,
    BootCalibration,
    PositionEstimator,
)

G = 9.80665
B_NED = np.array([0.21523, 0.00771, 0.42741])
DT = 0.004  # 250 Hz IMU
HOME = (47.397742, 8.545594, 488.0)


def att_err_deg(q_est: tuple[float, ...], R_true: np.ndarray) -> float:
    R = frames.quat_to_rot(q_est)
    c = (np.trace(R_true.T @ R) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def test_attitude_converges_with_gyro_bias_and_noise() -> None:
    rng = np.random.default_rng(7)
    est = AttitudeEstimator(tuple(B_NED), G, 0.5)
    cal = BootCalibration(G)
    bias = np.array([6e-3, -8e-3, 5e-3])  # rad/s, close to the 8.7e-3 turn-on bound
    yaw_rate = 0.3  # rad/s: a slow constant yaw rotation exercises gyro integration and mag
    roll, pitch = math.radians(8.0), math.radians(-5.0)
    errs = []
    yaw = 0.0
    for k in range(int(30.0 / DT)):
        t = k * DT
        # 1 s at rest (the boot calibration), then the yaw rotation starts
        w_yaw = 0.0 if t < 1.0 else yaw_rate
        yaw += w_yaw * DT
        R = frames.euler_to_rot(roll, pitch, yaw)
        # Body rate of R(t) = Rz(psi(t)) Ry Rx: omega_b = R^T (0, 0, psi') in this ZYX set.
        omega_b = R.T @ np.array([0.0, 0.0, w_yaw])
        gyro = omega_b + bias + rng.normal(0.0, 1.8665e-4 / math.sqrt(DT), 3)
        acc = R.T @ np.array([0.0, 0.0, -G]) + rng.normal(0.0, 1.86e-3 / math.sqrt(DT), 3)
        mag = R.T @ B_NED + rng.normal(0.0, 4e-4 / math.sqrt(DT), 3)
        if cal.add(round(t * 1e6), tuple(acc), tuple(gyro)):
            est.bias = list(cal.gyro_bias)  # tilted, not level: only the gyro part is taken
        if t > 10.0:
            est.fast_align = False  # "armed": normal gains from here on
        est.update(DT, tuple(gyro), tuple(acc), tuple(mag))
        if t > 20.0:
            errs.append(att_err_deg(est.q, R))
    rms = math.sqrt(float(np.mean(np.square(errs))))
    # Noise-limited: the accelerometer angle noise (0.6 deg per sample) filtered at 0.5 rad/s,
    # and the heading: held by the gyro in flight, trimmed by the magnetometer at a tenth of
    # the tilt gain (its yaw error left from the alignment decays with a 20 s time constant).
    assert rms < 0.35, rms
    np.testing.assert_allclose(est.bias, bias, atol=1.5e-3)  # bias within 20 %


def test_attitude_init_from_accel_and_mag() -> None:
    est = AttitudeEstimator(tuple(B_NED), G, 0.5)
    R = frames.euler_to_rot(0.3, -0.2, 2.5)
    est.initialize(tuple(R.T @ np.array([0.0, 0.0, -G])), tuple(R.T @ B_NED))
    assert att_err_deg(est.q, R) < 1e-9  # exact without noise


def test_tilt_correction_gated_while_accelerating() -> None:
    est = AttitudeEstimator(tuple(B_NED), G, 0.5)
    est.initialize((0.0, 0.0, -G), None)
    est.fast_align = False
    # Level vehicle pushed by a 3 m/s^2 vertical acceleration: |f| = g + 3, beyond the gate.
    for _ in range(500):
        est.update(DT, (0.0, 0.0, 0.0), (0.5, 0.0, -(G + 3.0)), None)
    assert not est.acc_used
    assert att_err_deg(est.q, np.eye(3)) < 1e-9  # nothing pulled the attitude


def gps_of(p_ned: np.ndarray) -> tuple[float, float, float]:
    return frames.ned_to_geodetic(p_ned, *HOME)


def test_position_follows_trajectory() -> None:
    rng = np.random.default_rng(11)
    est = PositionEstimator(*HOME, G, (2.0, 1.0, 0.3))
    acc_bias_frd = np.array([0.1, -0.15, 0.12])
    errs = []
    for k in range(int(40.0 / DT)):
        t = k * DT
        w = 0.5
        p = np.array([2.0 * math.sin(w * t), 1.0 - math.cos(w * t), -1.0 - 0.5 * math.sin(w * t)])
        v = np.array([2.0 * w * math.cos(w * t), w * math.sin(w * t), -0.5 * w * math.cos(w * t)])
        a = np.array(
            [-2.0 * w * w * math.sin(w * t), w * w * math.cos(w * t), 0.5 * w * w * math.sin(w * t)]
        )
        R = frames.euler_to_rot(0.05, -0.03, 0.4)
        f = R.T @ (a - np.array([0.0, 0.0, G])) + acc_bias_frd + rng.normal(0, 0.03, 3)
        est.predict(DT, tuple(R.reshape(9)), tuple(f))
        us = round(t * 1e6)
        if k % 5 == 0:  # baro 50 Hz, 1 Pa noise
            alt = HOME[2] - p[2]
            est.baro(us, frames.isa_pressure_pa(alt) / 100.0 + rng.normal(0, 0.01))
        if k % 25 == 0:  # GPS 10 Hz
            noisy = p + rng.normal(0, [0.2, 0.2, 0.4])
            lat, lon, alt = gps_of(noisy)
            est.gps(us, lat, lon, alt, tuple(v + rng.normal(0, 0.05, 3)), 3, 10)
        if t > 20.0:
            errs.append(np.linalg.norm(np.array(est.pos) - p))
    rms = math.sqrt(float(np.mean(np.square(errs))))
    # GPS 0.2 m noise filtered by a 2 rad/s loop, baro 0.08 m: well below the raw GPS noise.
    assert rms < 0.15, rms
    assert est.converged
