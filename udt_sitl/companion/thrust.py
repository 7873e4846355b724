"""Rotor thrust model of the companion: motor command -> rotor speed -> thrust and torques.

PHYSICS.md "System" (T_i = k_af Omega_i^2, tau_i = k_am Omega_i^2, alternating spin) and
docs/INTERFACES.md (motor command c in [0, 1], omega = omega_min + c (omega_max - omega_min);
normalized collective thrust u = T / T_max with T_max = 4 k_f omega_max^2 for the simulated
autopilot, and the same mapping for PX4 and for ArduPilot with GUID_OPTIONS bit 3).

The observer uses this as its known input: the autopilot reports the motor commands
(ACTUATOR_OUTPUT_STATUS), the companion runs them through the first-order rotor lag
(tau_up when speeding up, tau_down when slowing down) and the quadratic thrust curve, and gets
the collective thrust along +Z_B and the rotor torques in the body frame B (FLU).

Rotor geometry: bearings are given in FRD (PX4 quad-X order M1..M4); in FLU the hub of rotor i
is (r cos psi_i, -r sin psi_i, h). A rotor spinning counter-clockwise seen from above pushes the
body clockwise: its drag moment is -k_m/k_f T_i about +Z_B (FLU).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from firmware_interface.scenario import VehicleConfig

Vec = NDArray[np.float64]

__all__ = [
    "RotorModel",
    "motor_cmds_from_outputs",
    "normalized_thrust",
    "rotor_lag_step",
    "thrust_from_normalized",
]


def motor_cmds_from_outputs(actuator: list[float] | tuple[float, ...] | Vec) -> Vec:
    """Motor commands in [0, 1] from ACTUATOR_OUTPUT_STATUS.actuator[0..3].

    docs/INTERFACES.md: values above 2 are PWM microseconds (1000..2000 -> 0..1).
    """
    out = np.empty(4)
    for i in range(4):
        v = float(actuator[i])
        if v > 2.0:
            v = (v - 1000.0) / 1000.0
        out[i] = min(1.0, max(0.0, v))
    return out


def rotor_lag_step(
    omega: Vec, omega_cmd: Vec, dt_s: float, tau_up_s: float, tau_down_s: float
) -> Vec:
    """One exact step of the first-order rotor lag with the command held over dt (ZOH)."""
    a_up = 1.0 - math.exp(-dt_s / tau_up_s) if tau_up_s > 0.0 else 1.0
    a_dn = 1.0 - math.exp(-dt_s / tau_down_s) if tau_down_s > 0.0 else 1.0
    a = np.where(omega_cmd > omega, a_up, a_dn)
    return omega + a * (omega_cmd - omega)


def normalized_thrust(thrust_n: float, thrust_max_n: float) -> float:
    """SET_ATTITUDE_TARGET.thrust in [0, 1] for a collective thrust (N): u = T / T_max."""
    return min(1.0, max(0.0, thrust_n / thrust_max_n))


def thrust_from_normalized(u: float, thrust_max_n: float) -> float:
    """Collective thrust (N) the autopilot produces for a normalized command u."""
    return min(1.0, max(0.0, u)) * thrust_max_n


class RotorModel:
    """The scenario's rotors: command -> lagged speed -> collective thrust and body torques."""

    def __init__(self, vehicle: VehicleConfig) -> None:
        self.k_f = vehicle.k_f
        self.km_over_kf = vehicle.k_m_over_k_f
        self.omega_min = vehicle.omega_min_rad_s
        self.omega_max = vehicle.omega_max_rad_s
        self.tau_up = vehicle.tau_up_s
        self.tau_down = vehicle.tau_down_s
        self.thrust_max_n = vehicle.thrust_max_n
        r, h = vehicle.rotor_arm_m, vehicle.rotor_height_m
        psi = np.radians(np.asarray(vehicle.rotor_yaw_deg_frd, dtype=float))
        # Hub positions in FLU (the FRD bearing psi has FLU y = -r sin psi).
        self.pos_b = np.stack([r * np.cos(psi), -r * np.sin(psi), np.full(4, h)], axis=1)
        # Drag moment sign about +Z_B (FLU): CCW rotors react clockwise (-z).
        self.spin = np.array([-1.0 if ccw else 1.0 for ccw in vehicle.rotor_ccw])
        # Torque of each rotor's thrust (along +Z_B) about the CoG: p x (0, 0, T) = (y T, -x T, 0),
        # plus the drag moment on z. One 3x4 matrix maps rotor thrusts to body torques.
        self.torque_map = np.vstack(
            [self.pos_b[:, 1], -self.pos_b[:, 0], self.km_over_kf * self.spin]
        )
        self.omega = np.zeros(4)
        self._torque_rows: list[list[float]] = self.torque_map.tolist()
        self._lag_dt: float | None = None
        self._a_up = self._a_dn = 1.0

    def omega_cmd(self, cmds: Vec) -> Vec:
        return self.omega_min + np.clip(cmds, 0.0, 1.0) * (self.omega_max - self.omega_min)

    def reset(self, cmds: Vec | None = None) -> None:
        """Rotor speeds at rest (or settled on the given commands)."""
        self.omega = np.zeros(4) if cmds is None else self.omega_cmd(cmds)

    def step(self, cmds: Vec, dt_s: float) -> tuple[float, Vec]:
        """Advance the rotor lag by dt with commands held; (collective thrust N, torque_b N m)."""
        T, tau = self.step_floats(cmds, dt_s)
        return T, np.array(tau)

    def step_floats(
        self, cmds: Sequence[float] | Vec, dt_s: float
    ) -> tuple[float, tuple[float, float, float]]:
        """``step`` with the torques as a tuple of floats (the companion's hot path)."""
        if dt_s != self._lag_dt:
            # The lag factors of rotor_lag_step, cached: the control period rarely changes.
            self._lag_dt = dt_s
            self._a_up = 1.0 - math.exp(-dt_s / self.tau_up) if self.tau_up > 0.0 else 1.0
            self._a_dn = 1.0 - math.exp(-dt_s / self.tau_down) if self.tau_down > 0.0 else 1.0
        # Four rotors: plain floats beat small-array numpy calls here (hot path, 50..250 Hz).
        lo, span = self.omega_min, self.omega_max - self.omega_min
        kf = self.k_f
        a_up, a_dn = self._a_up, self._a_dn
        thrusts = [0.0, 0.0, 0.0, 0.0]
        om = self._omega
        for i in range(4):
            c = float(cmds[i])
            c = 0.0 if c < 0.0 else 1.0 if c > 1.0 else c
            wc = lo + c * span
            w = om[i]
            w += (a_up if wc > w else a_dn) * (wc - w)
            om[i] = w
            thrusts[i] = kf * w * w
        m0, m1, m2 = self._torque_rows
        t0, t1, t2, t3 = thrusts
        tau = (
            m0[0] * t0 + m0[1] * t1 + m0[2] * t2 + m0[3] * t3,
            m1[0] * t0 + m1[1] * t1 + m1[2] * t2 + m1[3] * t3,
            m2[0] * t0 + m2[1] * t1 + m2[2] * t2 + m2[3] * t3,
        )
        return t0 + t1 + t2 + t3, tau

    @property
    def omega(self) -> Vec:
        """The rotor speeds (rad/s); kept as floats, returned as a copy."""
        return np.array(self._omega)

    @omega.setter
    def omega(self, value: Vec) -> None:
        self._omega = [float(w) for w in np.asarray(value, dtype=float).reshape(4)]

    def wrench(self) -> tuple[float, Vec]:
        t_i = self.k_f * self.omega * self.omega
        return float(t_i.sum()), self.torque_map @ t_i

    def wrench_from_cmds(self, cmds: Vec) -> tuple[float, Vec]:
        """Thrust and torques with the rotors settled on the commands (no lag)."""
        w = self.omega_cmd(cmds)
        t_i = self.k_f * w * w
        return float(t_i.sum()), self.torque_map @ t_i
