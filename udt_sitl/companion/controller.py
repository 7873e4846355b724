"""The paper's hybrid attitude / force controller (Sec. IV; PHYSICS.md "Controller").

Pure functions on scalars and small arrays, world frame W = NWU (z up), body B = FLU:

* ``joint_and_roll``: alpha_d = k_s (beta0 - phi0), phi = k_s phi0 (k_s = sign(beta)).
* ``thrust_baseline``: T_base = [k_p (z_d - z) + k_d (z_d' - z') + m_B z_d'' + m_t g] / (e3 . R e3).
  The paper writes the errors as (z - z_d) in its own sign convention; with z up the stabilizing
  form is the one above (more thrust when the vehicle is below its reference; tested).
  Feedforward weight: the paper's baseline writes m_B g, but the arm is always carried, so the
  hover thrust is m_t g = (m_B + m_E) g in free flight too (otherwise the z loop would sit
  m_E g / k_p = 0.13 m low or need its integrator to carry the arm).
* ``thrust_interaction_ff``: T_1 = [k_p (z_d - z) + k_d (z_d' - z') + m_B z_d'' + m_t g +
  f_E^d cos(beta0)] / (e3 . R e3).
* ``force_pid_step``: u_f = K_pf e_f + K_df (-d/dt f_est) + K_if int e_f, e_f = f_E^d - f_est,
  the integral term clamped to +-force_i_limit_n (anti-windup); T_int = T_1 + u_f / (e3 . R e3).
* ``interaction_switch``: baseline -> interaction once the estimated force crosses the threshold
  (latched).
* ``tilt_from_position``: the free-flight horizontal loop (take-off, approach, retreat): a PD on
  the horizontal position error gives a desired acceleration, tilt-limited, turned into roll
  and pitch for yaw 0; ``attitude_setpoint`` composes roll, pitch, yaw into the wire's
  q_NED_FRD (w, x, y, z) through ``firmware_interface.frames``.
* ``normalized_thrust`` per autopilot: u = T / T_max (PX4, the simulated autopilot, and
  ArduPilot with GUID_OPTIONS bit 3 = real thrust).

Why thrust on the force loop is well posed (checked in the tests): at a fixed roll phi with
friction mu > 0 the normal force grows with thrust, f_n = T cos(alpha0) - G_t cos(beta0), and at
f = f_E^d the thrust is exactly the model's T_sum^d with zero tangential friction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from firmware_interface.scenario import CompanionConfig

Vec = NDArray[np.float64]

__all__ = [
    "ForcePidState",
    "ZIntegrator",
    "attitude_setpoint",
    "attitude_setpoint_floats",
    "force_pid_step",
    "interaction_switch",
    "joint_and_roll",
    "normalized_thrust",
    "thrust_baseline",
    "thrust_interaction",
    "thrust_interaction_ff",
    "tilt_factor",
    "tilt_from_position",
]

#: e3 . R e3 is floored here: beyond ~60 deg of tilt dividing by it would ask for a thrust
#: the vehicle does not have, and a controller bug must not turn into a full-thrust command.
MIN_TILT_FACTOR = 0.5


def joint_and_roll(beta_rad: float, phi0_rad: float) -> tuple[float, float]:
    """(alpha_d, phi) = (k_s (beta0 - phi0), k_s phi0) for surface beta and roll magnitude phi0."""
    ks = 1.0 if beta_rad >= 0.0 else -1.0
    beta0 = abs(beta_rad)
    phi0 = abs(phi0_rad)
    return ks * (beta0 - phi0), ks * phi0


def tilt_factor(R_W_B: Vec) -> float:
    """e3 . R e3 (the cosine of the tilt), floored at MIN_TILT_FACTOR."""
    return max(MIN_TILT_FACTOR, float(R_W_B[2, 2]))


def _z_terms(
    z: float, vz: float, z_d: float, vz_d: float, az_d: float, m_b: float, k_p: float, k_d: float
) -> float:
    return k_p * (z_d - z) + k_d * (vz_d - vz) + m_b * az_d


def thrust_baseline(
    z: float,
    vz: float,
    z_d: float,
    vz_d: float,
    az_d: float,
    cos_tilt: float,
    m_b: float,
    m_t: float,
    g: float,
    k_p: float,
    k_d: float,
    integral_n: float = 0.0,
) -> float:
    """T_base (N), z up; ``integral_n`` is the free-flight altitude integrator's force."""
    return (_z_terms(z, vz, z_d, vz_d, az_d, m_b, k_p, k_d) + m_t * g + integral_n) / cos_tilt


def thrust_interaction_ff(
    z: float,
    vz: float,
    z_d: float,
    vz_d: float,
    az_d: float,
    cos_tilt: float,
    m_b: float,
    m_t: float,
    g: float,
    k_p: float,
    k_d: float,
    force_d_n: float,
    beta0_rad: float,
) -> float:
    """T_1 (N): the baseline with the contact feedforward f_E^d cos(beta0)."""
    ff = m_t * g + force_d_n * math.cos(beta0_rad)
    return (_z_terms(z, vz, z_d, vz_d, az_d, m_b, k_p, k_d) + ff) / cos_tilt


def thrust_interaction(t1_n: float, u_f_n: float, cos_tilt: float) -> float:
    """T_int = T_1 + u_f / (e3 . R e3)."""
    return t1_n + u_f_n / cos_tilt


#: Time constant of the first-order filter on d/dt f_est (s). Without it the derivative term
#: acts on one-sample differences: with a rigid contact the force follows the thrust within a
#: control period, so K_df / dt (= 1 at K_df = 0.02 s, 50 Hz) times df/dT (= cos alpha0, up to
#: 0.9) puts a discrete loop pole outside the unit circle (a 0 <-> full-thrust limit cycle seen
#: in closed loop for beta = -30 deg). With the filter the per-step derivative gain is
#: K_df / (tau + dt) = 0.17.
FORCE_D_FILTER_S = 0.1
#: Bound of the whole force correction u_f (N): the feedforward T_1 carries the model's thrust,
#: the force loop only trims it; a bouncing contact must not command zero or full thrust.
FORCE_U_LIMIT_N = 3.0


@dataclass(frozen=True)
class ForcePidState:
    integral_term_n: float = 0.0  # K_if * int e_f dt, already clamped
    f_prev_n: float | None = None
    dfdt_n_s: float = 0.0  # filtered d/dt f_est


def force_pid_step(
    s: ForcePidState,
    force_d_n: float,
    force_est_n: float,
    dt_s: float,
    k_p: float,
    k_d: float,
    k_i: float,
    i_limit_n: float,
    d_filter_s: float = FORCE_D_FILTER_S,
    u_limit_n: float = FORCE_U_LIMIT_N,
) -> tuple[float, ForcePidState]:
    """u_f = K_pf e_f + K_df (-d/dt f_est) + K_if int e_f, with the integral term clamped.

    The derivative acts on the estimate, not the error (no kick when f_E^d steps), through a
    first-order filter with time constant ``d_filter_s`` (0 = raw differences); the first step
    has no previous estimate and no derivative. u_f is bounded by +-``u_limit_n``.
    """
    e = force_d_n - force_est_n
    integ = s.integral_term_n + k_i * e * dt_s
    integ = min(i_limit_n, max(-i_limit_n, integ))
    if s.f_prev_n is None or dt_s <= 0.0:
        dfdt = 0.0
    else:
        raw = (force_est_n - s.f_prev_n) / dt_s
        dfdt = s.dfdt_n_s + (dt_s / (d_filter_s + dt_s)) * (raw - s.dfdt_n_s)
    u = k_p * e - k_d * dfdt + integ
    u = min(u_limit_n, max(-u_limit_n, u))
    return u, ForcePidState(integ, force_est_n, dfdt)


def interaction_switch(active: bool, force_est_n: float, threshold_n: float) -> bool:
    """Baseline -> interaction when the estimated force crosses the threshold; latched."""
    return active or force_est_n > threshold_n


@dataclass
class ZIntegrator:
    """The free-flight altitude integrator (z_ki), clamped to carry at most ``limit_n``."""

    k_i: float
    limit_n: float
    value_n: float = 0.0

    def step(self, z_err_m: float, dt_s: float) -> float:
        self.value_n = min(
            self.limit_n, max(-self.limit_n, self.value_n + self.k_i * z_err_m * dt_s)
        )
        return self.value_n


def tilt_from_position(
    pos_err_w: Vec | Sequence[float],
    vel_err_w: Vec | Sequence[float],
    acc_ff_w: Vec | Sequence[float],
    k_p: float,
    k_d: float,
    g: float,
    tilt_max_rad: float,
) -> tuple[float, float]:
    """(roll, pitch) in rad, yaw 0, from a PD on the horizontal (x, y) position error (W).

    With R = R_y(pitch) R_x(roll) the thrust direction is (sin p cos r, -sin r, cos p cos r):
    a desired horizontal acceleration (a_x, a_y) needs pitch = atan(a_x / g) and
    roll = atan(-a_y cos(pitch) / g). The horizontal acceleration is limited to g tan(tilt_max).
    """
    ax = k_p * float(pos_err_w[0]) + k_d * float(vel_err_w[0]) + float(acc_ff_w[0])
    ay = k_p * float(pos_err_w[1]) + k_d * float(vel_err_w[1]) + float(acc_ff_w[1])
    a_max = g * math.tan(tilt_max_rad)
    norm = math.hypot(ax, ay)
    if norm > a_max:
        ax, ay = ax * a_max / norm, ay * a_max / norm
    pitch = math.atan2(ax, g)
    roll = math.atan2(-ay * math.cos(pitch), g)
    return roll, pitch


def attitude_setpoint(roll_rad: float, pitch_rad: float, yaw_rad: float = 0.0) -> Vec:
    """q_NED_FRD (w, x, y, z) of the internal attitude R_W_B = R_z(yaw) R_y(pitch) R_x(roll)."""
    return np.array(attitude_setpoint_floats(roll_rad, pitch_rad, yaw_rad))


def attitude_setpoint_floats(
    roll_rad: float, pitch_rad: float, yaw_rad: float = 0.0
) -> list[float]:
    """``attitude_setpoint`` in plain floats (once per control step, where frames' array forms
    and numpy's norm of a 4-vector are costly): ``euler_to_rot``, ``rot_to_quat`` (Shepperd),
    its norm as the sequential sum of the 4 squares, and the conjugation (w, x, -y, -z), the
    same operations in the same order (the same bits on any CPU, tested)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    m00, m01, m02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    m10, m11, m12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    m20, m21, m22 = -sp, cp * sr, cp * cr
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return [w / n, x / n, -(y / n), -(z / n)]


def normalized_thrust(thrust_n: float, thrust_max_n: float, autopilot: str = "px4") -> float:
    """SET_ATTITUDE_TARGET.thrust for a collective thrust (N).

    PX4 and the simulated autopilot: normalized collective thrust u = T / T_max
    (docs/INTERFACES.md). ArduPilot with GUID_OPTIONS bit 3 (value 8) takes the same normalized
    value as real thrust (PROTOCOLS.md sec. 4); without that option it would be a climb rate.
    """
    if autopilot not in ("px4", "ardupilot", "sim"):
        raise ValueError(f"unsupported autopilot {autopilot!r}: expected px4 or ardupilot")
    return min(1.0, max(0.0, thrust_n / thrust_max_n))


def gains_summary(c: CompanionConfig) -> dict[str, float]:
    """The controller gains of a scenario (for the run summary)."""
    return {
        "z_kp": c.z_kp,
        "z_kd": c.z_kd,
        "force_kp": c.force_kp,
        "force_kd": c.force_kd,
        "force_ki": c.force_ki,
    }
