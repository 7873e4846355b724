"""A minimal synthetic plant for the autopilot's own tests and benchmark (not the project's plant).

A rigid quadrotor in NED / FRD with first-order motors, a flat ground at z = 0 and the sensor
noise of PROTOCOLS.md section 1, producing the PX4 simulator protocol's frames (HIL_SENSOR,
HIL_GPS, HIL_STATE_QUATERNION) with ``firmware_interface.px4_sim``. It lets the estimator,
controllers and commander run closed-loop in-process, with no sockets and no PyBullet; the
real plant (``sim``, ``udt-sim``) is what the integration tests fly against.

Sim time in integer microseconds; a seeded ``numpy.random.Generator`` for all noise.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_interface import frames
from firmware_interface.autopilot.mixer import allocation_matrix
from firmware_interface.px4_sim import MavlinkPacker, SensorFields
from firmware_interface.scenario import Scenario

__all__ = ["SyntheticPlant"]


class SyntheticPlant:
    def __init__(self, sc: Scenario, seed: int = 1, noise: bool = True) -> None:
        self.sc = sc
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        v = sc.vehicle
        self.m = sc.mass_total_kg
        a = sc.arm
        d = a.joint_offset_m + a.cog_m
        extra = a.mass_kg * d * d + a.mass_kg * a.length_m**2 / 12.0
        self.J = np.diag([v.inertia_kgm2[0] + extra, v.inertia_kgm2[1] + extra, v.inertia_kgm2[2]])
        self.A = allocation_matrix(v)
        self.g = sc.world.gravity_m_s2
        self.dt_us = round(1e6 / sc.sensors.imu_rate_hz)
        self.t_us = 0
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.omega = np.zeros(4)
        self.f_ext_ned = np.zeros(3)  # an external force (N), to emulate a push or contact
        self.B = np.array(sc.world.mag_field_ned_gauss)
        s = sc.sensors
        self.gyro_bias = (
            self.rng.uniform(-1, 1, 3) * s.gyro_turn_on_bias_max if s.bias else np.zeros(3)
        )
        self.acc_bias = (
            self.rng.uniform(-1, 1, 3) * s.accel_turn_on_bias_max if s.bias else np.zeros(3)
        )
        self.packer = MavlinkPacker(1, 200)
        self.f_spec = np.array([0.0, 0.0, -self.g])
        self._next_gps = 0
        self._next_baro = 0
        self._next_mag = 0
        self._next_truth = 0

    def step(self, controls: list[float] | tuple[float, ...]) -> None:
        """Advance one sensor period with the motor commands controls[0..3]."""
        v = self.sc.vehicle
        dt = self.dt_us * 1e-6
        n_sub = 4
        h = dt / n_sub
        target = v.omega_min_rad_s + np.clip(np.asarray(controls[:4]), 0.0, 1.0) * (
            v.omega_max_rad_s - v.omega_min_rad_s
        )
        for _ in range(n_sub):
            tau = np.where(target > self.omega, v.tau_up_s, v.tau_down_s)
            self.omega += (target - self.omega) * (1.0 - np.exp(-h / np.maximum(tau, 1e-6)))
            T_i = v.k_f * self.omega**2
            w = self.A @ T_i
            F_b = np.array([0.0, 0.0, -w[0]])
            M = w[1:]
            acc = self.R @ F_b / self.m + np.array([0.0, 0.0, self.g]) + self.f_ext_ned / self.m
            on_ground = self.p[2] >= 0.0 and acc[2] >= 0.0
            if on_ground:
                acc = np.zeros(3)
                self.v[:] = 0.0
                self.p[2] = 0.0
                _, _, yaw = frames.rot_to_euler(self.R)
                self.R = frames.euler_to_rot(0.0, 0.0, yaw)
                self.w[:] = 0.0
            else:
                wdot = np.linalg.solve(self.J, M - np.cross(self.w, self.J @ self.w))
                self.w += wdot * h
                self.R = self.R @ (np.eye(3) + frames.hat(self.w * h))
                u, _, vt = np.linalg.svd(self.R)
                self.R = u @ vt
                self.v += acc * h
                self.p += self.v * h
                if self.p[2] > 0.0:
                    self.p[2] = 0.0
                    self.v[2] = min(self.v[2], 0.0)
            self.f_spec = self.R.T @ (acc - np.array([0.0, 0.0, self.g]))
        self.t_us += self.dt_us

    def frames(self) -> list[bytes]:
        """The frames the plant sends at the current time (HIL_SENSOR last, as a tick ends)."""
        s = self.sc.sensors
        t = self.t_us
        rng = self.rng
        dt = self.dt_us * 1e-6
        k = 1.0 if self.noise else 0.0
        out: list[bytes] = []
        if t >= self._next_gps:
            self._next_gps += round(1e6 / s.gps_rate_hz)
            pn = self.p + k * rng.normal(
                0.0, [s.gps_pos_noise_h_m, s.gps_pos_noise_h_m, s.gps_pos_noise_v_m]
            )
            vn = self.v + k * rng.normal(0.0, s.gps_vel_noise_m_s, 3)
            lat, lon, alt = frames.ned_to_geodetic(
                pn, self.sc.world.home_lat_deg, self.sc.world.home_lon_deg, self.sc.world.home_alt_m
            )
            vcm = tuple(round(x * 100) for x in vn)
            out.append(
                self.packer.hil_gps(
                    t, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), vcm, 100, 100,
                    int(math.hypot(vn[0], vn[1]) * 100), 65535, 3, s.gps_satellites,
                )
            )  # fmt: skip
        if t >= self._next_truth:
            self._next_truth += 5000
            q = frames.rot_to_quat(self.R)
            lat, lon, alt = frames.ned_to_geodetic(
                self.p,
                self.sc.world.home_lat_deg,
                self.sc.world.home_lon_deg,
                self.sc.world.home_alt_m,
            )
            vcm = tuple(round(x * 100) for x in self.v)
            out.append(
                self.packer.hil_state_quaternion(
                    t, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), (float(self.w[0]), float(self.w[1]), float(self.w[2])), int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                    vcm, (0, 0, 0),
                )
            )  # fmt: skip
        fields = int(SensorFields.ACCEL | SensorFields.GYRO)
        mag = (0.0, 0.0, 0.0)
        if t >= self._next_mag:
            self._next_mag += round(1e6 / s.mag_rate_hz)
            fields |= int(SensorFields.MAG)
            m = self.R.T @ self.B + k * rng.normal(0.0, s.mag_noise_density / math.sqrt(dt), 3)
            mag = (float(m[0]), float(m[1]), float(m[2]))
        press = 0.0
        if t >= self._next_baro:
            self._next_baro += round(1e6 / s.baro_rate_hz)
            fields |= int(SensorFields.BARO)
            alt = self.sc.world.home_alt_m - self.p[2]
            press = (frames.isa_pressure_pa(alt) + k * rng.normal(0.0, s.baro_noise_pa)) / 100.0
        acc = (
            self.f_spec
            + self.acc_bias
            + k * rng.normal(0.0, s.accel_noise_density / math.sqrt(dt), 3)
        )
        gyr = self.w + self.gyro_bias + k * rng.normal(0.0, s.gyro_noise_density / math.sqrt(dt), 3)
        out.append(
            self.packer.hil_sensor(
                t, (float(acc[0]), float(acc[1]), float(acc[2])), (float(gyr[0]), float(gyr[1]), float(gyr[2])),
                mag, press, 0.0, 0.0, 20.0, fields, 0,
            )
        )  # fmt: skip
        return out
