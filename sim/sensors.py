"""Sensor models of the plant (PROTOCOLS.md section 1 defaults; PX4 gazebo-classic noise).

Every sensor is scheduled on sim time (integer microseconds from the plant) and draws from its
own ``numpy.random.Generator`` spawned from the plant's, so switching one sensor on or off does
not change another's noise sequence.

- IMU: gyro (rad/s, FRD) and accelerometer (specific force, m/s^2, FRD) from the plant's true
  specific force, which is computed from the engine's velocity change and so includes every
  contact and joint force (``sim.plant``). White noise density * sqrt(rate), bias random walk
  rw * sqrt(dt) per sample, turn-on bias uniform within its bound; ``sensors.noise`` and
  ``sensors.bias`` switch them.
- Magnetometer: the world field (NED, gauss) rotated into FRD, plus white noise.
- Barometer: ISA pressure (hPa), pressure altitude and temperature at the true AMSL altitude.
- GPS: lat/lon (1e7 deg), alt (mm AMSL), NED velocity (cm/s); fix 3. The position error is a
  receiver's: a slow part, a first-order Gauss-Markov process per axis (correlation time
  ``gps_pos_bias_tau_s``, stationary sigma ``gps_pos_bias_h_m`` / ``_v_m``, started from its
  stationary distribution so the first fix is no worse than any other), plus small white noise
  (``gps_pos_noise_h_m`` / ``_v_m``). Gazebo classic's gps plugin has the same structure (a
  random-walk bias pulled back with a correlation time, plus white noise); PX4 SIH's
  sensor_gps_sim of this PX4 draws white noise only. docs/SENSORS.md has the figures' reasons.
- Motion capture (optional): position NED and attitude with small white noise, for ODOMETRY.

Noise is drawn in blocks (one ``standard_normal`` call per few hundred samples) to keep the
per-tick cost in plain float arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_interface import frames
from firmware_interface.scenario import Scenario, SensorsConfig

__all__ = ["BaroSample", "GpsSample", "ImuModel", "MocapSample", "SensorSuite"]

_BLOCK = 512


class _Normal:
    """Standard normal draws served from blocks (deterministic for a given generator)."""

    def __init__(self, rng: np.random.Generator, width: int) -> None:
        self._rng = rng
        self._width = width
        self._rows: list[list[float]] = []
        self._i = _BLOCK

    def row(self) -> list[float]:
        if self._i >= _BLOCK:
            self._rows = self._rng.standard_normal((_BLOCK, self._width)).tolist()
            self._i = 0
        r = self._rows[self._i]
        self._i += 1
        return r


class ImuModel:
    """Accelerometer + gyro with white noise, bias random walk and turn-on bias (FRD)."""

    def __init__(self, cfg: SensorsConfig, rng: np.random.Generator) -> None:
        self._noise_on = cfg.noise
        self._bias_on = cfg.bias
        self._acc_nd = cfg.accel_noise_density
        self._gyr_nd = cfg.gyro_noise_density
        self._acc_rw = cfg.accel_bias_random_walk
        self._gyr_rw = cfg.gyro_bias_random_walk
        self._n = _Normal(rng, 12)
        self._dt_s = math.nan  # the dt_s of the scale factors below (the same every tick)
        self._ka = self._kg = self._sa = self._sg = 0.0
        if cfg.bias:
            ab = cfg.accel_turn_on_bias_max
            gb = cfg.gyro_turn_on_bias_max
            self.accel_bias = [float(x) for x in rng.uniform(-ab, ab, 3)]
            self.gyro_bias = [float(x) for x in rng.uniform(-gb, gb, 3)]
        else:
            self.accel_bias = [0.0, 0.0, 0.0]
            self.gyro_bias = [0.0, 0.0, 0.0]

    def sample(
        self,
        dt_s: float,
        specific_force_frd: tuple[float, float, float],
        omega_frd: tuple[float, float, float],
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One reading averaged over dt_s: (accel m/s^2 FRD, gyro rad/s FRD)."""
        ab, gb = self.accel_bias, self.gyro_bias
        if not (self._noise_on or self._bias_on):
            return specific_force_frd, omega_frd
        r = self._n.row()
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            sq = math.sqrt(dt_s)
            self._ka, self._kg = self._acc_rw * sq, self._gyr_rw * sq
            # a sample averaged over dt_s of white noise with density d has sigma d / sqrt(dt_s)
            isq = 1.0 / math.sqrt(dt_s)
            self._sa, self._sg = self._acc_nd * isq, self._gyr_nd * isq
        if self._bias_on:
            ka, kg = self._ka, self._kg
            ab[0] += ka * r[6]
            ab[1] += ka * r[7]
            ab[2] += ka * r[8]
            gb[0] += kg * r[9]
            gb[1] += kg * r[10]
            gb[2] += kg * r[11]
        if self._noise_on:
            sa, sg = self._sa, self._sg
            acc = (
                specific_force_frd[0] + ab[0] + sa * r[0],
                specific_force_frd[1] + ab[1] + sa * r[1],
                specific_force_frd[2] + ab[2] + sa * r[2],
            )
            gyr = (
                omega_frd[0] + gb[0] + sg * r[3],
                omega_frd[1] + gb[1] + sg * r[4],
                omega_frd[2] + gb[2] + sg * r[5],
            )
            return acc, gyr
        return (
            (
                specific_force_frd[0] + ab[0],
                specific_force_frd[1] + ab[1],
                specific_force_frd[2] + ab[2],
            ),
            (omega_frd[0] + gb[0], omega_frd[1] + gb[1], omega_frd[2] + gb[2]),
        )


@dataclass(slots=True)
class BaroSample:
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float


@dataclass(slots=True)
class GpsSample:
    time_us: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    vel_ned_cm_s: tuple[int, int, int]
    vel_cm_s: int
    cog_cdeg: int
    eph_cm: int
    epv_cm: int
    satellites: int


@dataclass(slots=True)
class MocapSample:
    time_us: int
    pos_ned: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    vel_frd: tuple[float, float, float]
    omega_frd: tuple[float, float, float]


class _Schedule:
    """Due times of a periodic sensor on the sim clock (float us: any rate)."""

    def __init__(self, rate_hz: float) -> None:
        self.period_us = 1e6 / rate_hz if rate_hz > 0.0 else math.inf
        self.next_us = 0.0
        self.reset()

    def due(self, t_us: int) -> bool:
        if self.period_us == math.inf:
            return False
        if t_us + 1e-6 >= self.next_us:
            # catch up without bursts if the caller skipped time
            self.next_us += self.period_us
            if self.next_us <= t_us:
                self.next_us = t_us + self.period_us
            return True
        return False

    def reset(self) -> None:
        # a sensor that is off is never due: callers may skip due() while t < next_us
        self.next_us = 0.0 if self.period_us != math.inf else math.inf


class SensorSuite:
    """All sensors of the vehicle; ``update`` after every plant advance fills the latest readings.

    ``updated`` holds which slow sensors produced a new sample at the last update (the HIL_SENSOR
    ``fields_updated`` groups and the HIL_GPS / ODOMETRY send decisions come from it).
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator) -> None:
        self._cfg = cfg = scenario.sensors
        self._world = w = scenario.world
        g_imu, g_mag, g_baro, g_gps, g_mocap = rng.spawn(5)
        self.imu = ImuModel(cfg, g_imu)
        self._n_mag = _Normal(g_mag, 3)
        self._n_baro = _Normal(g_baro, 1)
        self._n_gps = _Normal(g_gps, 9)
        self._n_mocap = _Normal(g_mocap, 6)
        self._mag_sched = _Schedule(cfg.mag_rate_hz)
        self._baro_sched = _Schedule(cfg.baro_rate_hz)
        self._gps_sched = _Schedule(cfg.gps_rate_hz)
        self._mocap_sched = _Schedule(cfg.mocap_rate_hz)
        self._joint_sched = _Schedule(cfg.joint_rate_hz)
        mn, me, md = w.mag_field_ned_gauss
        self._mag_w = (mn, -me, -md)  # NED -> NWU
        noise = cfg.noise
        self._mag_sigma = cfg.mag_noise_density * math.sqrt(cfg.mag_rate_hz) if noise else 0.0
        self._baro_sigma = cfg.baro_noise_pa if noise else 0.0
        self._gps_h = cfg.gps_pos_noise_h_m if noise else 0.0
        self._gps_v = cfg.gps_pos_noise_v_m if noise else 0.0
        self._gps_vel = cfg.gps_vel_noise_m_s if noise else 0.0
        # the correlated GPS error (N, E, D), from its stationary distribution at switch-on
        self._gps_bias_sigma = (
            (cfg.gps_pos_bias_h_m, cfg.gps_pos_bias_h_m, cfg.gps_pos_bias_v_m)
            if noise
            else (0.0, 0.0, 0.0)
        )
        self._gps_tau_us = cfg.gps_pos_bias_tau_s * 1e6
        self.gps_bias_ned = [float(x) for x in g_gps.standard_normal(3) * self._gps_bias_sigma]
        self._gps_last_us: int | None = None
        self._mocap_m = cfg.mocap_noise_m if noise else 0.0
        self._mocap_rad = cfg.mocap_noise_rad if noise else 0.0
        self.accel_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.gyro_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.mag_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.baro = BaroSample(0.0, 0.0, 0.0)
        self.gps: GpsSample | None = None
        self.mocap: MocapSample | None = None
        self.mag_updated = False
        self.baro_updated = False
        self.gps_updated = False
        self.mocap_updated = False
        self.joint_updated = False

    def reset(self) -> None:
        for s in (
            self._mag_sched,
            self._baro_sched,
            self._gps_sched,
            self._mocap_sched,
            self._joint_sched,
        ):
            s.reset()

    def update(
        self,
        t_us: int,
        dt_s: float,
        pos_w: tuple[float, float, float],
        vel_w: tuple[float, float, float],
        rot_w_b: tuple[float, ...],
        quat_w_b: tuple[float, float, float, float],
        specific_force_b: tuple[float, float, float],
        omega_b: tuple[float, float, float],
    ) -> None:
        """New readings for the advance that ended at t_us and lasted dt_s (FLU/NWU truth in)."""
        # FLU -> FRD: C = diag(1, -1, -1)
        self.accel_frd, self.gyro_frd = self.imu.sample(
            dt_s,
            (specific_force_b[0], -specific_force_b[1], -specific_force_b[2]),
            (omega_b[0], -omega_b[1], -omega_b[2]),
        )
        # due() only when its own test (t + 1e-6 >= next_us) passes: most ticks call none
        tf = t_us + 1e-6
        sc = self._mag_sched
        self.mag_updated = tf >= sc.next_us and sc.due(t_us)
        if self.mag_updated:
            r = rot_w_b
            mx, my, mz = self._mag_w
            # m_B = R^T m_W (FLU), then FRD
            bx = r[0] * mx + r[3] * my + r[6] * mz
            by = r[1] * mx + r[4] * my + r[7] * mz
            bz = r[2] * mx + r[5] * my + r[8] * mz
            s = self._mag_sigma
            if s > 0.0:
                n = self._n_mag.row()
                self.mag_frd = (bx + s * n[0], -by + s * n[1], -bz + s * n[2])
            else:
                self.mag_frd = (bx, -by, -bz)
        sc = self._baro_sched
        self.baro_updated = tf >= sc.next_us and sc.due(t_us)
        if self.baro_updated:
            alt = self._world.home_alt_m + pos_w[2]
            p_pa = frames.isa_pressure_pa(alt)
            if self._baro_sigma > 0.0:
                p_pa += self._baro_sigma * self._n_baro.row()[0]
            self.baro = BaroSample(
                p_pa * 0.01, frames.isa_altitude_m(p_pa), frames.isa_temperature_c(alt)
            )
        sc = self._gps_sched
        self.gps_updated = tf >= sc.next_us and sc.due(t_us)
        if self.gps_updated:
            self.gps = self._gps(t_us, pos_w, vel_w)
        sc = self._mocap_sched
        self.mocap_updated = tf >= sc.next_us and sc.due(t_us)
        if self.mocap_updated:
            self.mocap = self._mocap(t_us, pos_w, vel_w, rot_w_b, quat_w_b, omega_b)
        sc = self._joint_sched
        self.joint_updated = tf >= sc.next_us and sc.due(t_us)

    def _gps(
        self, t_us: int, pos_w: tuple[float, float, float], vel_w: tuple[float, float, float]
    ) -> GpsSample:
        cfg, w = self._cfg, self._world
        n = self._n_gps.row()
        b = self.gps_bias_ned
        if self._gps_last_us is not None:
            # exact discretization of db = -b / tau dt + sigma sqrt(2 / tau) dW over the gap
            a = math.exp(-(t_us - self._gps_last_us) / self._gps_tau_us)
            k = math.sqrt(max(0.0, 1.0 - a * a))
            sg = self._gps_bias_sigma
            b[0] = a * b[0] + k * sg[0] * n[6]
            b[1] = a * b[1] + k * sg[1] * n[7]
            b[2] = a * b[2] + k * sg[2] * n[8]
        self._gps_last_us = t_us
        north = pos_w[0] + b[0] + self._gps_h * n[0]
        east = -pos_w[1] + b[1] + self._gps_h * n[1]
        down = -pos_w[2] + b[2] + self._gps_v * n[2]
        vn = vel_w[0] + self._gps_vel * n[3]
        ve = -vel_w[1] + self._gps_vel * n[4]
        vd = -vel_w[2] + self._gps_vel * n[5]
        lat, lon, alt = frames.ned_to_geodetic(
            (north, east, down), w.home_lat_deg, w.home_lon_deg, w.home_alt_m
        )
        speed = math.hypot(vn, ve)
        cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000 if speed > 0.1 else 65535
        return GpsSample(
            t_us,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            (_i16(vn * 100.0), _i16(ve * 100.0), _i16(vd * 100.0)),
            min(65534, round(speed * 100.0)),
            cog,
            min(65534, round(cfg.gps_eph_m * 100.0)),
            min(65534, round(cfg.gps_epv_m * 100.0)),
            cfg.gps_satellites,
        )

    def _mocap(
        self,
        t_us: int,
        pos_w: tuple[float, float, float],
        vel_w: tuple[float, float, float],
        rot_w_b: tuple[float, ...],
        quat_w_b: tuple[float, float, float, float],
        omega_b: tuple[float, float, float],
    ) -> MocapSample:
        n = self._n_mocap.row()
        sm, sr = self._mocap_m, self._mocap_rad
        # small-angle attitude noise: q * (1, d/2)
        w0, x0, y0, z0 = quat_w_b
        dx, dy, dz = 0.5 * sr * n[3], 0.5 * sr * n[4], 0.5 * sr * n[5]
        qw = w0 - x0 * dx - y0 * dy - z0 * dz
        qx = w0 * dx + x0 + y0 * dz - z0 * dy
        qy = w0 * dy - x0 * dz + y0 + z0 * dx
        qz = w0 * dz + x0 * dy - y0 * dx + z0
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        r = rot_w_b
        vb = (
            r[0] * vel_w[0] + r[3] * vel_w[1] + r[6] * vel_w[2],
            r[1] * vel_w[0] + r[4] * vel_w[1] + r[7] * vel_w[2],
            r[2] * vel_w[0] + r[5] * vel_w[1] + r[8] * vel_w[2],
        )
        return MocapSample(
            t_us,
            (pos_w[0] + sm * n[0], -pos_w[1] + sm * n[1], -pos_w[2] + sm * n[2]),
            (qw / norm, qx / norm, -qy / norm, -qz / norm),
            (vb[0], -vb[1], -vb[2]),
            (omega_b[0], -omega_b[1], -omega_b[2]),
        )


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))
