"""Quad-X control allocation, desaturation and thrust-curve inversion (docs/INTERFACES.md).

Normalized collective u in [0, 1] means T = u T_max with T_max = 4 k_f omega_max^2. The mixer
turns (T, M_x, M_y, M_z) in FRD into rotor thrusts T_i with the inverse of the allocation
matrix built from the scenario's rotor geometry (PX4's ActuatorEffectivenessRotors convention:
rotor i at bearing theta_i in FRD, thrust along -z, spin CCW seen from above gives a +z FRD
drag moment), then into motor commands through the motor model omega = omega_min +
c (omega_max - omega_min), T_i = k_f omega^2.

Saturation priority (PX4's multicopter mixer without airmode on yaw): roll and pitch first;
the collective is shifted (down at the top, up at the bottom) so the roll/pitch differential
fits; yaw gets what is left (scaled down), never a collective shift.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_interface.scenario import VehicleConfig

__all__ = ["Mixer", "allocation_matrix"]


def allocation_matrix(v: VehicleConfig) -> np.ndarray:
    """A (4x4): [T_sum, M_x, M_y, M_z]_FRD = A [T_1..T_4], PX4 motor order."""
    A = np.zeros((4, 4))
    for i in range(4):
        th = math.radians(v.rotor_yaw_deg_frd[i])
        x, y = v.rotor_arm_m * math.cos(th), v.rotor_arm_m * math.sin(th)
        A[0, i] = 1.0
        A[1, i] = -y  # r x (0, 0, -T): x component -y T
        A[2, i] = x  # y component x T
        A[3, i] = v.k_m_over_k_f if v.rotor_ccw[i] else -v.k_m_over_k_f
    return A


def _lo_hi(a: float, b: float, c: float, d: float) -> tuple[float, float]:
    """(min, max) of four floats as min() / max() pick them (the first of equals wins, so
    signed zeros and NaNs come out as the builtins give them), without the iterator."""
    lo = hi = a
    if b < lo:
        lo = b
    if b > hi:
        hi = b
    if c < lo:
        lo = c
    if c > hi:
        hi = c
    if d < lo:
        lo = d
    if d > hi:
        hi = d
    return lo, hi


class Mixer:
    def __init__(self, v: VehicleConfig) -> None:
        self.k_f = v.k_f
        self.omega_min = v.omega_min_rad_s
        self.omega_max = v.omega_max_rad_s
        self.t_rotor_max = v.k_f * v.omega_max_rad_s**2
        self.t_rotor_min = v.k_f * v.omega_min_rad_s**2
        self.thrust_max_n = 4.0 * self.t_rotor_max
        self.A = allocation_matrix(v)
        Ainv = np.linalg.inv(self.A)
        self._col = tuple(float(Ainv[i, 0]) for i in range(4))
        self._mx = tuple(float(Ainv[i, 1]) for i in range(4))
        self._my = tuple(float(Ainv[i, 2]) for i in range(4))
        self._mz = tuple(float(Ainv[i, 3]) for i in range(4))
        self._inv_range = 1.0 / (self.omega_max - self.omega_min)
        self.thrusts = [0.0, 0.0, 0.0, 0.0]
        self.saturated = False

    def thrust_to_command(self, t_n: float) -> float:
        """Motor command c in [0, 1] giving rotor thrust t_n (inverse of the quadratic curve)."""
        if t_n <= 0.0:
            om = 0.0
        else:
            om = math.sqrt(t_n / self.k_f)
        c = (om - self.omega_min) / (self.omega_max - self.omega_min)
        return 0.0 if c < 0.0 else (1.0 if c > 1.0 else c)

    def command_to_thrust(self, c: float) -> float:
        om = self.omega_min + c * (self.omega_max - self.omega_min)
        return self.k_f * om * om

    def mix(self, u: float, mx: float, my: float, mz: float) -> list[float]:
        """Motor commands [c_1..c_4] for collective u (normalized) and FRD moments (N m).

        Written out per rotor (no lists; min / max as comparisons in the builtins' order, so
        ties and signed zeros come out as they did): this runs every 4 ms tick."""
        tmin, tmax = self.t_rotor_min, self.t_rotor_max
        T = (0.0 if u < 0.0 else (1.0 if u > 1.0 else u)) * self.thrust_max_n
        ax, ay, az = self._mx, self._my, self._mz
        r0 = ax[0] * mx + ay[0] * my
        r1 = ax[1] * mx + ay[1] * my
        r2 = ax[2] * mx + ay[2] * my
        r3 = ax[3] * mx + ay[3] * my
        y0, y1, y2, y3 = az[0] * mz, az[1] * mz, az[2] * mz, az[3] * mz
        c0 = self._col[0] * T  # symmetric frames: every rotor carries T / 4 of the collective
        sat = False
        # 1) roll/pitch differential larger than the rotor range: scale it (keeps its direction).
        lo_rp, hi_rp = _lo_hi(r0, r1, r2, r3)
        span = hi_rp - lo_rp
        rng = tmax - tmin
        if span > rng:
            s = rng / span
            r0, r1, r2, r3 = r0 * s, r1 * s, r2 * s, r3 * s
            lo_rp, hi_rp = lo_rp * s, hi_rp * s
            sat = True
        # 2) shift the collective so c0 + rp fits [tmin, tmax] (the shift is common to all).
        if c0 + lo_rp < tmin:
            c0 = tmin - lo_rp
            sat = True
        elif c0 + hi_rp > tmax:
            c0 = tmax - hi_rp
            sat = True
        o0, o1, o2, o3 = c0 + r0, c0 + r1, c0 + r2, c0 + r3
        # 3) yaw: applied in full if it fits, else scaled down; it never moves the collective
        # (in contact a collective change is a change of the pushing force).
        t0, t1, t2, t3 = o0 + y0, o1 + y1, o2 + y2, o3 + y3
        lo, hi = _lo_hi(t0, t1, t2, t3)
        if lo >= tmin and hi <= tmax:
            out = [t0, t1, t2, t3]
        else:
            s = 1.0
            for o, y in ((o0, y0), (o1, y1), (o2, y2), (o3, y3)):
                if y > 0.0:
                    v = (tmax - o) / y
                    if v < s:
                        s = v
                elif y < 0.0:
                    v = (tmin - o) / y
                    if v < s:
                        s = v
            if not s > 0.0:
                s = 0.0
            out = [o0 + s * y0, o1 + s * y1, o2 + s * y2, o3 + s * y3]
            sat = True
        self.saturated = sat
        self.thrusts = out
        # Thrust curve inversion, inline: c = (sqrt(T_i / k_f) - omega_min) / range.
        kf, om0, inv = self.k_f, self.omega_min, self._inv_range
        cmds = []
        for t in out:
            c = ((t / kf) ** 0.5 - om0) * inv if t > 0.0 else -om0 * inv
            cmds.append(0.0 if c < 0.0 else (1.0 if c > 1.0 else c))
        return cmds

    def wrench(self, commands: list[float]) -> tuple[float, float, float, float]:
        """(T, M_x, M_y, M_z) FRD produced by motor commands (for tests and telemetry)."""
        t = [self.command_to_thrust(c) for c in commands]
        A = self.A
        return tuple(float(sum(A[r, i] * t[i] for i in range(4))) for r in range(4))  # type: ignore[return-value]
