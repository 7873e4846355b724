"""Frame conversions NWU/FLU <-> NED/FRD, quaternions, geodesy and ISA (PROTOCOLS.md: "test each
conversion numerically")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from firmware_interface import frames as fr

angles = st.floats(min_value=-math.pi, max_value=math.pi)


def test_axes() -> None:
    # North stays north; west is minus east; up is minus down.
    np.testing.assert_array_equal(fr.w_to_ned([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.b_to_frd([0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])  # left -> -right
    # Gravity points down: (0, 0, -g) in NWU is (0, 0, +g) in NED.
    np.testing.assert_array_equal(fr.w_to_ned([0.0, 0.0, -9.8]), [0.0, 0.0, 9.8])


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(min_value=-1.5, max_value=1.5), angles)
def test_roll_kept_pitch_yaw_flipped(roll: float, pitch: float, yaw: float) -> None:
    R_w = fr.euler_to_rot(roll, pitch, yaw)
    R_ned = fr.rot_w_b_to_ned_frd(R_w)
    r2, p2, y2 = fr.rot_to_euler(R_ned)
    expected = fr.euler_w_b_to_ned_frd(roll, pitch, yaw)
    # Euler extraction is exact to float rounding away from gimbal lock (|pitch| <= 1.5 rad).
    np.testing.assert_allclose(fr.euler_to_rot(r2, p2, y2), fr.euler_to_rot(*expected), atol=1e-12)
    # The same physical vector maps the same way through either frame pair.
    v_b = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(fr.w_to_ned(R_w @ v_b), R_ned @ fr.b_to_frd(v_b), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(min_value=-1.5, max_value=1.5), angles)
def test_quaternion_forms_agree(roll: float, pitch: float, yaw: float) -> None:
    R = fr.euler_to_rot(roll, pitch, yaw)
    q = fr.rot_to_quat(R)
    np.testing.assert_allclose(fr.quat_to_rot(q), R, atol=1e-12)
    # scipy (x, y, z, w) agrees with our (w, x, y, z) through the order helpers.
    np.testing.assert_allclose(
        Rotation.from_quat(fr.quat_wxyz_to_xyzw(q)).as_matrix(), R, atol=1e-12
    )
    np.testing.assert_allclose(fr.quat_xyzw_to_wxyz(fr.quat_wxyz_to_xyzw(q)), q, atol=0)
    # Conjugation by C in quaternion form is (w, x, -y, -z).
    np.testing.assert_allclose(
        fr.quat_to_rot(fr.quat_w_b_to_ned_frd(q)), fr.rot_w_b_to_ned_frd(R), atol=1e-12
    )


def test_roll_sign_matches_px4() -> None:
    # Paper roll phi < 0 tilts thrust towards +Y (west); in NED that is towards -E, which PX4
    # calls a negative (left) roll: the sign is the same on both sides.
    R = fr.euler_to_rot(math.radians(-10), 0.0, 0.0)
    thrust_w = R @ np.array([0.0, 0.0, 1.0])
    assert thrust_w[1] > 0
    roll_ned, _, _ = fr.rot_to_euler(fr.rot_w_b_to_ned_frd(R))
    assert roll_ned == pytest.approx(math.radians(-10), abs=1e-12)


def test_hat_vee() -> None:
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    np.testing.assert_allclose(fr.hat(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_array_equal(fr.vee(fr.hat(a)), a)


@pytest.mark.parametrize("ned", [(0.0, 0.0, 0.0), (10.0, -5.0, -2.0), (-300.0, 1200.0, 15.0)])
def test_geodetic_round_trip(ned: tuple[float, float, float]) -> None:
    lat, lon, alt = fr.ned_to_geodetic(ned, 47.397742, 8.545594, 488.0)
    back = fr.geodetic_to_ned(lat, lon, alt, 47.397742, 8.545594, 488.0)
    # HIL_GPS carries 1e-7 deg (~1 cm); the projection itself is exact to well below that.
    np.testing.assert_allclose(back, ned, atol=1e-6)


def test_geodetic_scale() -> None:
    lat, _, _ = fr.ned_to_geodetic((111.0, 0.0, 0.0), 0.0, 0.0, 0.0)
    # One degree of latitude is ~111.3 km on the WGS-84 equatorial sphere used here.
    assert lat == pytest.approx(111.0 / (fr.EARTH_RADIUS_M * math.pi / 180.0), rel=1e-9)


def test_isa() -> None:
    assert fr.isa_pressure_pa(0.0) == pytest.approx(101325.0)
    # ISA: 89874.6 Pa at 1000 m (standard table, 0.1 Pa printed).
    assert fr.isa_pressure_pa(1000.0) == pytest.approx(89874.6, abs=0.5)
    for h in (0.0, 488.0, 2500.0):
        assert fr.isa_altitude_m(fr.isa_pressure_pa(h)) == pytest.approx(h, abs=1e-6)
    assert fr.isa_temperature_c(0.0) == pytest.approx(15.0)
