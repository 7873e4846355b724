"""Test support: a truth-based hold controller for the plant (not part of any flight stack).

It holds a roll angle, zero pitch and yaw, an altitude and x = 0 from the plant's ground truth,
with the arm at a commanded joint angle, so tests can check the contact force of a held pose
against the static-equilibrium model (PHYSICS.md, paper Sec. III). Attitude: PID on Euler
errors scaled by the inertia; altitude: PID on the collective thrust; the mixer inverts the
rotor thrust / torque matrix of ``sim.plant.body_wrench_b``.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_interface.scenario import Scenario
from sim.plant import Plant, Truth

__all__ = ["HoldController", "contact_pose", "mixer_matrix"]


def mixer_matrix(plant: Plant) -> np.ndarray:
    """A with (F_z, tau_x, tau_y, tau_z) = A @ (T_1..T_4), T_i rotor thrusts."""
    k = plant.scenario.vehicle.k_m_over_k_f
    cols = []
    for (x, y, _z), ccw in zip(plant.rotor_pos_b, plant.rotor_ccw, strict=True):
        cols.append([1.0, y, -x, -k if ccw else k])
    return np.array(cols).T


class HoldController:
    """Holds (roll, pitch = 0, yaw = 0, z, x = 0) from truth; returns motor commands in [0, 1]."""

    def __init__(self, plant: Plant, roll_rad: float, z_m: float, x_m: float = 0.0) -> None:
        sc: Scenario = plant.scenario
        self.plant = plant
        self.roll_rad = roll_rad
        self.z_m = z_m
        self.x_m = x_m
        self._A_inv = np.linalg.inv(mixer_matrix(plant))
        self._J = np.array(sc.vehicle.inertia_kgm2)
        self._m = sc.mass_total_kg
        self._g = sc.world.gravity_m_s2
        self._kf = sc.vehicle.k_f
        self._wmin = sc.vehicle.omega_min_rad_s
        self._wmax = sc.vehicle.omega_max_rad_s
        self._dt = plant.substeps * plant.dt_s
        self._i_att = np.zeros(3)
        self._i_z = 0.0
        self.kp_att, self.kd_att, self.ki_att = 400.0, 40.0, 800.0
        self.kp_z, self.kd_z, self.ki_z = 30.0, 25.0, 10.0
        self.kp_x, self.kd_x = 0.5, 0.6

    def __call__(self, tr: Truth) -> list[float]:
        r = tr.rot_w_b
        roll = math.atan2(r[7], r[8])
        pitch = -math.asin(max(-1.0, min(1.0, r[6])))
        yaw = math.atan2(r[3], r[0])
        pitch_d = max(
            -0.2, min(0.2, self.kp_x * (self.x_m - tr.pos_w[0]) - self.kd_x * tr.vel_w[0])
        )
        e = np.array(
            [self.roll_rad - roll, pitch_d - pitch, -math.atan2(math.sin(yaw), math.cos(yaw))]
        )
        self._i_att += e * self._dt
        tau = self._J * (
            self.kp_att * e - self.kd_att * np.asarray(tr.omega_b) + self.ki_att * self._i_att
        )
        ez = self.z_m - tr.pos_w[2]
        self._i_z += ez * self._dt
        az = self.kp_z * ez - self.kd_z * tr.vel_w[2] + self.ki_z * self._i_z
        tilt = max(0.3, r[8])
        thrust = self._m * (self._g + az) / tilt
        t_i = self._A_inv @ np.array([thrust, tau[0], tau[1], tau[2]])
        out = []
        for t in t_i:
            w = math.sqrt(max(t, 0.0) / self._kf)
            out.append(min(1.0, max(1e-6, (w - self._wmin) / (self._wmax - self._wmin))))
        return out


def contact_pose(
    plant: Plant, roll_rad: float, alpha_rad: float
) -> tuple[list[float], list[float]]:
    """(pos_w, quat_w_b) that put the tool tip just on the surface at the given roll and joint."""
    sc = plant.scenario
    s, a = sc.surface, sc.arm
    n = np.array(s.normal_w)
    p_s = np.array(s.point_w)
    c, sn = math.cos(roll_rad), math.sin(roll_rad)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -sn], [0.0, sn, c]])
    tip_b = np.array(
        [
            0.0,
            -math.sin(alpha_rad) * a.length_m,
            a.joint_offset_m + math.cos(alpha_rad) * a.length_m,
        ]
    )
    base = np.array(s.origin_point_m)
    tip = base + R @ tip_b
    # slide along n until the sphere touches the plane n . (x - p_s) = 0
    gap = float(n @ (tip - p_s)) + a.tip_radius_m
    pos = base - gap * n
    quat = [math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0]
    return pos.tolist(), quat
