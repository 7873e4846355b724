"""Sensor models (sim.sensors): noise levels, biases, switches, schedules and units
(PROTOCOLS.md section 1 defaults)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_interface import frames
from firmware_interface.scenario import load_case
from sim.sensors import ImuModel, SensorSuite

DT = 0.004  # one 250 Hz IMU sample
IDENT = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def _samples(imu: ImuModel, n: int) -> tuple[np.ndarray, np.ndarray]:
    acc, gyr = [], []
    for _ in range(n):
        a, g = imu.sample(DT, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0))
        acc.append(a)
        gyr.append(g)
    return np.array(acc), np.array(gyr)


def test_white_noise_density_times_sqrt_rate() -> None:
    cfg = load_case(3).sensors
    imu = ImuModel(cfg.__class__(**{**cfg.__dict__, "bias": False}), np.random.default_rng(1))
    acc, gyr = _samples(imu, 20000)
    # sigma = density * sqrt(250 Hz); 20000 samples estimate sigma to ~0.5 % (1 sigma), so 3 %
    assert acc[:, 0].std() == pytest.approx(1.86e-3 * math.sqrt(250.0), rel=0.03)
    assert gyr[:, 2].std() == pytest.approx(1.8665e-4 * math.sqrt(250.0), rel=0.03)
    assert abs(acc[:, 2].mean() + 9.80665) < 5 * 1.86e-3 * math.sqrt(250.0) / math.sqrt(20000)


def test_turn_on_bias_within_bound_and_random_walk_grows_like_sqrt_t() -> None:
    cfg = load_case(3).sensors
    quiet = cfg.__class__(**{**cfg.__dict__, "noise": False})
    ends = []
    for seed in range(200):
        imu = ImuModel(quiet, np.random.default_rng(seed))
        b0 = list(imu.accel_bias)
        assert all(abs(b) <= 0.196 for b in b0) and all(abs(b) <= 8.7e-3 for b in imu.gyro_bias)
        a, _ = _samples(imu, 250)  # 1 s
        ends.append(a[-1, 0] - b0[0])
    # after 1 s the random walk has sigma rw * sqrt(1 s) = 6e-3; 200 runs estimate it to ~5 %
    assert np.std(ends) == pytest.approx(6e-3, rel=0.2)


def test_switches_off_give_the_truth_exactly() -> None:
    cfg = load_case(3).sensors
    off = cfg.__class__(**{**cfg.__dict__, "noise": False, "bias": False})
    imu = ImuModel(off, np.random.default_rng(1))
    assert imu.sample(DT, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)) == ((1.0, 2.0, 3.0), (0.1, 0.2, 0.3))


def _suite(**over: object) -> SensorSuite:
    return SensorSuite(load_case(3).override(over), np.random.default_rng(3))


def test_schedules_follow_the_rates() -> None:
    s = _suite()
    counts = {"mag": 0, "baro": 0, "gps": 0, "joint": 0, "mocap": 0}
    for k in range(250):  # one sim second of 250 Hz ticks, t = 0 .. 996 ms
        s.update(
            k * 4000,
            DT,
            (0.0, 0.0, 1.0),
            (0.0, 0.0, 0.0),
            IDENT,
            (1.0, 0.0, 0.0, 0.0),
            (0.0, 0.0, 9.8),
            (0.0, 0.0, 0.0),
        )
        counts["mag"] += s.mag_updated
        counts["baro"] += s.baro_updated
        counts["gps"] += s.gps_updated
        counts["joint"] += s.joint_updated
        counts["mocap"] += s.mocap_updated
    assert counts == {"mag": 100, "baro": 50, "gps": 10, "joint": 50, "mocap": 0}


def test_units_of_mag_baro_gps_at_a_known_pose() -> None:
    s = _suite(**{"sensors.noise": False, "sensors.bias": False, "sensors.mocap_rate_hz": 50.0})
    # yawed 90 deg left (FLU about +z): north in W is -y in B
    R = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    s.update(0, DT, (10.0, 5.0, 2.0), (1.0, -1.0, 0.5), R, q, (0.0, 0.0, 9.8), (0.0, 0.0, 0.1))
    mn, me, md = 0.21523, 0.00771, 0.42741
    # m_W (NWU) = (mn, -me, -md); m_B = R^T m_W = (-me, -mn, -md); FRD = (-me, mn, md)
    np.testing.assert_allclose(s.mag_frd, (-me, mn, md), atol=1e-12)
    assert s.baro.abs_pressure_hpa == pytest.approx(
        frames.isa_pressure_pa(490.0) / 100.0, rel=1e-12
    )
    assert s.baro.pressure_alt_m == pytest.approx(490.0, abs=1e-6)
    g = s.gps
    assert g is not None
    lat, lon, _alt = frames.ned_to_geodetic((10.0, -5.0, -2.0), 47.397742, 8.545594, 488.0)
    assert (g.lat_e7, g.lon_e7, g.alt_mm) == (round(lat * 1e7), round(lon * 1e7), 490000)
    assert g.vel_ned_cm_s == (100, 100, -50) and g.vel_cm_s == 141
    assert g.cog_cdeg == 4500  # moving north-east
    m = s.mocap
    assert m is not None
    np.testing.assert_allclose(m.pos_ned, (10.0, -5.0, -2.0), atol=1e-12)
    np.testing.assert_allclose(m.q_ned_frd, frames.quat_w_b_to_ned_frd(q), atol=1e-12)
    np.testing.assert_allclose(m.omega_frd, (0.0, 0.0, -0.1), atol=1e-12)
