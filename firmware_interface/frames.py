"""Frame conversions between the project's internal convention and the wire (PROTOCOLS.md).

Internal (the paper's frames, PyBullet's world): world W = NWU (x north, y west, z up),
body B = FLU (x forward, y left, z up). Wire (MAVLink, ArduPilot JSON): world NED, body FRD.

Both changes of axes are the same matrix C = diag(1, -1, -1), a rotation of pi about x, so

    v_NED = C v_W,      v_FRD = C v_B,      R_NED_FRD = C R_W_B C.

Conjugating by a rotation about x keeps the roll angle: a roll phi in the paper's frame is the
same roll phi in PX4's NED/FRD. Pitch and yaw change sign.

Quaternions here are (w, x, y, z) at every boundary, as MAVLink orders them (scipy uses
x, y, z, w; convert with ``quat_wxyz_to_xyzw``). In quaternion form the conjugation is
q_NED_FRD = (w, x, -y, -z) of q_W_B.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vec = NDArray[np.float64]

C_FLIP = np.diag([1.0, -1.0, -1.0])


def w_to_ned(v_w: ArrayLike) -> Vec:
    """A world vector from NWU to NED (also positions, velocities, accelerations)."""
    v = np.asarray(v_w, dtype=float)
    return v * np.array([1.0, -1.0, -1.0])


ned_to_w = w_to_ned  # C is its own inverse
b_to_frd = w_to_ned
frd_to_b = w_to_ned


def rot_w_b_to_ned_frd(R_W_B: ArrayLike) -> Vec:
    """R_NED_FRD = C R_W_B C."""
    R = np.asarray(R_W_B, dtype=float)
    return C_FLIP @ R @ C_FLIP


rot_ned_frd_to_w_b = rot_w_b_to_ned_frd


def quat_w_b_to_ned_frd(q_wxyz: ArrayLike) -> Vec:
    """q_NED_FRD from q_W_B, both (w, x, y, z)."""
    q = np.asarray(q_wxyz, dtype=float)
    return q * np.array([1.0, 1.0, -1.0, -1.0])


quat_ned_frd_to_w_b = quat_w_b_to_ned_frd


def quat_wxyz_to_xyzw(q: ArrayLike) -> Vec:
    a = np.asarray(q, dtype=float)
    return np.concatenate([a[..., 1:], a[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q: ArrayLike) -> Vec:
    a = np.asarray(q, dtype=float)
    return np.concatenate([a[..., 3:], a[..., :3]], axis=-1)


def quat_to_rot(q_wxyz: ArrayLike) -> Vec:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in np.asarray(q_wxyz, dtype=float))
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: ArrayLike) -> Vec:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    if q[0] < 0.0:
        q = -q
    # The norm as a sequential sum in Python floats: numpy's norm of a 4-vector goes to the
    # BLAS dot, whose summation order (and FMA) belongs to the CPU's kernel, so its last bit
    # would differ from machine to machine.
    w, x, y, z = q.tolist()
    return q / math.sqrt(w * w + x * x + y * y + z * z)


def euler_to_rot(roll: float, pitch: float, yaw: float) -> Vec:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (aerospace ZYX order, same in either frame pair)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rot_to_euler(R: ArrayLike) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R = Rz Ry Rx."""
    m = np.asarray(R, dtype=float)
    pitch = -math.asin(max(-1.0, min(1.0, m[2, 0])))
    roll = math.atan2(m[2, 1], m[2, 2])
    yaw = math.atan2(m[1, 0], m[0, 0])
    return roll, pitch, yaw


def euler_w_b_to_ned_frd(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """Euler angles of the same attitude on the wire: roll kept, pitch and yaw negated."""
    return roll, -pitch, -yaw


euler_ned_frd_to_w_b = euler_w_b_to_ned_frd


def hat(v: ArrayLike) -> Vec:
    x, y, z = (float(c) for c in np.asarray(v, dtype=float))
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(M: ArrayLike) -> Vec:
    m = np.asarray(M, dtype=float)
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


# ---- geodesy: local NED offset <-> WGS-84 (flat earth about the home point, as PX4's SIH) ----

EARTH_RADIUS_M = 6378137.0


def ned_to_geodetic(
    ned: ArrayLike, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a NED offset from home (azimuthal equidistant)."""
    n, e, d = (float(c) for c in np.asarray(ned, dtype=float))
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    x, y = n / EARTH_RADIUS_M, e / EARTH_RADIUS_M
    c = math.sqrt(x * x + y * y)
    if c == 0.0:
        return lat0_deg, lon0_deg, alt0_m - d
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), alt0_m - d


def geodetic_to_ned(
    lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> Vec:
    """NED offset from home of a geodetic point (inverse of ``ned_to_geodetic``)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0)
    c = math.acos(max(-1.0, min(1.0, cos_c)))
    k = 1.0 if c == 0.0 else c / math.sin(c)
    x = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0))
    y = k * math.cos(lat) * math.sin(lon - lon0)
    return np.array([x * EARTH_RADIUS_M, y * EARTH_RADIUS_M, alt0_m - alt_m])


# ---- ISA barometer (used by the plant's sensor model and the autopilot's estimator) ----

ISA_P0_PA = 101325.0
ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_EXP = 5.255876  # g M / (R L)


def isa_pressure_pa(alt_amsl_m: float) -> float:
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt_amsl_m / ISA_T0_K) ** ISA_EXP


def isa_altitude_m(pressure_pa: float) -> float:
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (pressure_pa / ISA_P0_PA) ** (1.0 / ISA_EXP))


def isa_temperature_c(alt_amsl_m: float) -> float:
    return ISA_T0_K - ISA_LAPSE_K_M * alt_amsl_m - 273.15


# ---- a firmware's own local frame: the same projection about its origin, its own radius ----

#: PX4's ``CONSTANTS_RADIUS_OF_EARTH``: its map projection (local NED <-> lat/lon about the EKF
#: origin) uses this radius, not WGS-84's equatorial one.
PX4_EARTH_RADIUS_M = 6371000.0


def local_ned_to_geodetic(
    ned: ArrayLike, lat0_deg: float, lon0_deg: float, alt0_m: float, radius_m: float
) -> tuple[float, float, float]:
    """``ned_to_geodetic`` on a sphere of radius ``radius_m``: a firmware's local position about
    its own origin (PX4 ``vehicle_local_position`` about ref_lat/ref_lon/ref_alt with
    ``PX4_EARTH_RADIUS_M``; ArduPilot's ``Location`` offsets use ``EARTH_RADIUS_M``)."""
    n, e, d = (float(c) for c in np.asarray(ned, dtype=float))
    s = EARTH_RADIUS_M / radius_m  # the same angle n / radius_m as ned_to_geodetic's n / R
    return ned_to_geodetic((n * s, e * s, d), lat0_deg, lon0_deg, alt0_m)
