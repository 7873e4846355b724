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
    ab, gb = cfg.accel_turn_on_bias_max, cfg.gyro_turn_on_bias_max
    ends = []
    for seed in range(200):
        imu = ImuModel(quiet, np.random.default_rng(seed))
        b0 = list(imu.accel_bias)
        assert all(abs(b) <= ab for b in b0) and all(abs(b) <= gb for b in imu.gyro_bias)
        a, _ = _samples(imu, 250)  # 1 s
        ends.append(a[-1, 0] - b0[0])
    # after 1 s the random walk has sigma rw * sqrt(1 s); 200 runs estimate it to ~5 %
    assert np.std(ends) == pytest.approx(cfg.accel_bias_random_walk, rel=0.2)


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
    mn, me, md = load_case(3).world.mag_field_ned_gauss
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


def test_default_field_is_the_one_px4_looks_the_home_up_in() -> None:
    # PX4's WMM tables at the default home (ULog estimator_status mag_inclination_ref_deg 63.157,
    # mag_strength_ref_gs 0.48239; the declination table of the build: 3.579 deg); the five
    # decimals of the scenario's gauss figures hold the angles to 0.005 deg
    mn, me, md = load_case(3).world.mag_field_ned_gauss
    assert math.degrees(math.atan2(me, mn)) == pytest.approx(3.579, abs=0.005)
    assert math.degrees(math.atan2(md, math.hypot(mn, me))) == pytest.approx(63.157, abs=0.005)
    assert math.sqrt(mn * mn + me * me + md * md) == pytest.approx(0.48239, abs=2e-5)


def _still(s: SensorSuite, t_us: int, dt_s: float) -> None:
    s.update(
        t_us,
        dt_s,
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        IDENT,
        (1.0, 0.0, 0.0, 0.0),
        (0.0, 0.0, 9.8),
        (0.0, 0.0, 0.0),
    )


def test_gps_first_fix_carries_the_stationary_error_not_more() -> None:
    cfg = load_case(3).sensors
    first = []
    for seed in range(2000):
        s = SensorSuite(load_case(3), np.random.default_rng(seed))
        _still(s, 0, DT)
        g = s.gps
        assert g is not None
        first.append((list(s.gps_bias_ned), g.alt_mm * 1e-3 - 488.0))
    b = np.array([f[0] for f in first])
    alt_err = np.array([f[1] for f in first])
    # 2000 independent draws estimate a sigma to 1 / sqrt(2 * 2000) = 1.6 %: 6 % is ~4 of that
    assert b[:, 0].std() == pytest.approx(cfg.gps_pos_bias_h_m, rel=0.06)
    assert b[:, 1].std() == pytest.approx(cfg.gps_pos_bias_h_m, rel=0.06)
    assert b[:, 2].std() == pytest.approx(cfg.gps_pos_bias_v_m, rel=0.06)
    # the fix itself: correlated plus white part (alt in whole mm: 0.3 mm of rounding, negligible)
    sigma_v = math.hypot(cfg.gps_pos_bias_v_m, cfg.gps_pos_noise_v_m)
    assert alt_err.std() == pytest.approx(sigma_v, rel=0.06)
    assert abs(alt_err.mean()) < 4 * sigma_v / math.sqrt(2000)


def test_gps_error_is_first_order_gauss_markov_with_its_correlation_time() -> None:
    tau_s = 2.0
    s = SensorSuite(
        load_case(3).override({"sensors.gps_pos_bias_tau_s": tau_s}), np.random.default_rng(5)
    )
    n, period_us = 40_000, 100_000  # 10 Hz for 4000 s = 2000 correlation times
    bias = np.empty((n, 3))
    for k in range(n):
        _still(s, k * period_us, 0.1)
        bias[k] = s.gps_bias_ned
    cfg = load_case(3).sensors
    # 2000 correlation times estimate a sigma to ~2.2 % (AR(1) with phi = exp(-0.05)): 10 %
    assert bias[:, 0].std() == pytest.approx(cfg.gps_pos_bias_h_m, rel=0.1)
    assert bias[:, 2].std() == pytest.approx(cfg.gps_pos_bias_v_m, rel=0.1)
    lag = round(tau_s * 1e6 / period_us)  # one correlation time: exp(-1)
    for i in range(3):
        x = bias[:, i] - bias[:, i].mean()
        rho = float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))
        # the lag-tau autocorrelation of this AR(1) is estimated to ~0.03 (Bartlett): 0.1
        assert rho == pytest.approx(math.exp(-1.0), abs=0.1)


def test_gps_white_part_alone() -> None:
    s = SensorSuite(
        load_case(3).override({"sensors.gps_pos_bias_h_m": 0.0, "sensors.gps_pos_bias_v_m": 0.0}),
        np.random.default_rng(7),
    )
    alt = []
    for k in range(5000):
        _still(s, k * 100_000, 0.1)
        g = s.gps
        assert g is not None
        alt.append(g.alt_mm * 1e-3 - 488.0)
    assert s.gps_bias_ned == [0.0, 0.0, 0.0]
    # 5000 samples estimate sigma to 1 %; mm rounding adds 0.3 mm in quadrature: 5 %
    assert np.std(alt) == pytest.approx(load_case(3).sensors.gps_pos_noise_v_m, rel=0.05)
