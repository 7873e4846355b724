"""Attitude and position control of the simulated autopilot (PHYSICS.md "Controller").

Attitude: the geometric controller on SO(3) of Lee, Leok and McClamroch, "Geometric tracking
control of a quadrotor UAV on SE(3)" (CDC 2010), the paper's baseline:

    e_R = 1/2 vee(R_d^T R - R^T R_d),    e_W = W - R^T R_d W_d,
    M   = -J (k_R e_R + k_W e_W + k_I int e_R) + W x J W

with per-axis gains scaled by the inertia J (so the scenario's gains are bandwidths) and an
integral on e_R (PX4's rate loops have one) that takes up the arm's gravity torque and the
contact torque, which a pure PD would leave as a steady attitude error.

Position / velocity (NED): cascaded P position -> PI velocity -> thrust vector
F = m (a_d - g e3), tilt limited, giving the desired body z axis b3 = -F / |F| and, with the
yaw setpoint, R_d (Lee's construction); the collective is the projection T = -F . R e3.

Frames: NED / FRD, rotation matrices as 9 floats row-major (R_NED_FRD), plain floats.
"""

from __future__ import annotations

import math

from firmware_interface.autopilot.params import AutopilotParams

__all__ = ["AttitudeController", "PositionController", "attitude_error", "rot9_from_b3_yaw"]

Rot9 = tuple[float, ...]
# |e_R| below 0.35 (about 20 deg): the arm's gravity torque alone needs ~18 deg of P-only error.
_I_ZONE2 = 0.35**2


def attitude_error(R: Rot9, R_d: Rot9) -> tuple[float, float, float]:
    """e_R = 1/2 vee(R_d^T R - R^T R_d) (Lee 2010, eq. 10)."""
    # E = R_d^T R, E_ij = sum_k Rd_ki R_kj; R^T R_d = E^T, so
    # e_R = 1/2 (E_21 - E_12, E_02 - E_20, E_10 - E_01) (0-based). Written out: hot path.
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = R_d
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = R
    e21 = a2 * b1 + a5 * b4 + a8 * b7
    e12 = a1 * b2 + a4 * b5 + a7 * b8
    e02 = a0 * b2 + a3 * b5 + a6 * b8
    e20 = a2 * b0 + a5 * b3 + a8 * b6
    e10 = a1 * b0 + a4 * b3 + a7 * b6
    e01 = a0 * b1 + a3 * b4 + a6 * b7
    return (0.5 * (e21 - e12), 0.5 * (e02 - e20), 0.5 * (e10 - e01))


def rot9_from_b3_yaw(b3: tuple[float, float, float], yaw: float) -> Rot9:
    """R_d = [b1 b2 b3] with b3 given and b1 as close as possible to heading ``yaw`` (NED)."""
    cx, cy = math.cos(yaw), math.sin(yaw)
    # b2 = b3 x b1c / |.|, b1c = (cos yaw, sin yaw, 0)
    x3, y3, z3 = b3
    b2x, b2y, b2z = -z3 * cy, z3 * cx, x3 * cy - y3 * cx
    n = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    if n < 1e-9:  # b3 horizontal and along the heading: pick any b2 normal to b3
        b2x, b2y, b2z, n = -cy, cx, 0.0, 1.0
    b2x, b2y, b2z = b2x / n, b2y / n, b2z / n
    b1x = b2y * z3 - b2z * y3
    b1y = b2z * x3 - b2x * z3
    b1z = b2x * y3 - b2y * x3
    return (b1x, b2x, x3, b1y, b2y, y3, b1z, b2z, z3)


class AttitudeController:
    """Geometric attitude + rate control; gains read from ``params`` every call (PARAM_SET)."""

    def __init__(self, inertia_kgm2: tuple[float, float, float], params: AutopilotParams) -> None:
        self.J = inertia_kgm2
        self.p = params
        self.integral = [0.0, 0.0, 0.0]
        self.e_R = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def update(
        self,
        dt: float,
        R: Rot9,
        omega: tuple[float, float, float],
        R_d: Rot9,
        omega_d: tuple[float, float, float] = (0.0, 0.0, 0.0),
        integrate: bool = True,
    ) -> tuple[float, float, float]:
        """Moments (N m, FRD) that drive R to R_d."""
        p = self.p
        # attitude_error(R, R_d) written out (a call and a tuple less per tick)
        a0, a1, a2, a3, a4, a5, a6, a7, a8 = R_d
        b0, b1, b2, b3, b4, b5, b6, b7, b8 = R
        ex = 0.5 * ((a2 * b1 + a5 * b4 + a8 * b7) - (a1 * b2 + a4 * b5 + a7 * b8))
        ey = 0.5 * ((a0 * b2 + a3 * b5 + a6 * b8) - (a2 * b0 + a5 * b3 + a8 * b6))
        ez = 0.5 * ((a1 * b0 + a4 * b3 + a7 * b6) - (a0 * b1 + a3 * b4 + a6 * b7))
        self.e_R = (ex, ey, ez)
        wdx, wdy, wdz = omega_d
        if wdx != 0.0 or wdy != 0.0 or wdz != 0.0:
            rmax = p.rate_max_rad_s
            wdx = max(-rmax, min(rmax, wdx))
            wdy = max(-rmax, min(rmax, wdy))
            wdz = max(-rmax, min(rmax, wdz))
        if wdx == 0.0 and wdy == 0.0 and wdz == 0.0:
            ewx, ewy, ewz = omega
        else:
            # R^T R_d W_d: the desired rate seen in the current body frame.
            Ed = [
                R[j] * R_d[k] + R[3 + j] * R_d[3 + k] + R[6 + j] * R_d[6 + k]
                for j in range(3)
                for k in range(3)
            ]
            ewx = omega[0] - (Ed[0] * wdx + Ed[1] * wdy + Ed[2] * wdz)
            ewy = omega[1] - (Ed[3] * wdx + Ed[4] * wdy + Ed[5] * wdz)
            ewz = omega[2] - (Ed[6] * wdx + Ed[7] * wdy + Ed[8] * wdz)
        ia = self.integral
        # Integrate only near the target: a large transient would wind the integral up and
        # leave a slow overshoot; the integral is there for steady torques (arm, contact).
        if integrate and ex * ex + ey * ey + ez * ez < _I_ZONE2:
            lim = p.att_i_limit
            i0, i1, i2 = ia[0] + ex * dt, ia[1] + ey * dt, ia[2] + ez * dt
            ia[0] = lim if i0 > lim else (-lim if i0 < -lim else i0)
            ia[1] = lim if i1 > lim else (-lim if i1 < -lim else i1)
            ia[2] = lim if i2 > lim else (-lim if i2 < -lim else i2)
        kr, kw, ki = p.k_r, p.k_w, p.k_i
        Jx, Jy, Jz = self.J
        wx, wy, wz = omega
        # W x J W (gyroscopic term, Lee 2010 eq. 16).
        gx = wy * Jz * wz - wz * Jy * wy
        gy = wz * Jx * wx - wx * Jz * wz
        gz = wx * Jy * wy - wy * Jx * wx
        return (
            -Jx * (kr[0] * ex + kw[0] * ewx + ki[0] * ia[0]) + gx,
            -Jy * (kr[1] * ey + kw[1] * ewy + ki[1] * ia[1]) + gy,
            -Jz * (kr[2] * ez + kw[2] * ewz + ki[2] * ia[2]) + gz,
        )


class PositionController:
    """NED position / velocity control to an attitude and normalized collective setpoint."""

    def __init__(
        self, mass_kg: float, thrust_max_n: float, g: float, params: AutopilotParams
    ) -> None:
        self.mass_kg = mass_kg
        self.thrust_max_n = thrust_max_n
        self.g = g
        self.p = params
        self.vel_int = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]

    @property
    def mass_model_kg(self) -> float:
        ht = self.p.hover_thrust
        return ht * self.thrust_max_n / self.g if ht > 0.0 else self.mass_kg

    @property
    def hover_u(self) -> float:
        return self.mass_model_kg * self.g / self.thrust_max_n

    def update(
        self,
        dt: float,
        pos: list[float],
        vel: list[float],
        R: Rot9,
        pos_sp: tuple[float | None, float | None, float | None],
        vel_ff: tuple[float, float, float],
        acc_ff: tuple[float, float, float],
        yaw_sp: float,
        integrate: bool = True,
    ) -> tuple[Rot9, float]:
        """(R_d, u) for a position setpoint per axis (None = velocity control on that axis)."""
        p = self.p
        vsp = [0.0, 0.0, 0.0]
        for i in range(3):
            ps = pos_sp[i]
            vsp[i] = vel_ff[i] + (p.pos_kp[i] * (ps - pos[i]) if ps is not None else 0.0)
        vh = math.hypot(vsp[0], vsp[1])
        if vh > p.vel_max_xy_m_s:
            s = p.vel_max_xy_m_s / vh
            vsp[0] *= s
            vsp[1] *= s
        vsp[2] = max(-p.vel_max_z_m_s, min(p.vel_max_z_m_s, vsp[2]))
        a = [0.0, 0.0, 0.0]
        for i in range(3):
            ev = vsp[i] - vel[i]
            if integrate and p.vel_ki[i] > 0.0:
                # Anti-windup: the integral alone may ask for at most 3 m/s^2.
                lim = 3.0 / p.vel_ki[i]
                self.vel_int[i] = max(-lim, min(lim, self.vel_int[i] + ev * dt))
            a[i] = acc_ff[i] + p.vel_kp[i] * ev + p.vel_ki[i] * self.vel_int[i]
        m = self.mass_model_kg
        Fx, Fy = m * a[0], m * a[1]
        # Keep at least 10 % of the weight upwards so the thrust direction stays defined.
        Fz = min(m * (a[2] - self.g), -0.1 * m * self.g)
        fh = math.hypot(Fx, Fy)
        fh_max = -Fz * math.tan(p.tilt_max_rad)
        if fh > fh_max:
            s = fh_max / fh
            Fx *= s
            Fy *= s
        n = math.sqrt(Fx * Fx + Fy * Fy + Fz * Fz)
        b3 = (-Fx / n, -Fy / n, -Fz / n)
        R_d = rot9_from_b3_yaw(b3, yaw_sp)
        # T = -F . (R e3): the thrust the current attitude can deliver along F.
        T = -(Fx * R[2] + Fy * R[5] + Fz * R[8])
        u = max(0.0, min(1.0, T / self.thrust_max_n))
        return R_d, u
