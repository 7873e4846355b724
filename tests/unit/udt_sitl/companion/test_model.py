"""udt_sitl.companion.model against the paper's Table I and its own equilibrium equations (PHYSICS.md)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from udt_sitl.companion import model

G = 9.80665
G_T = 0.76 * G  # PHYSICS.md: m_t = 0.76 kg reproduces every row of Table I
T_MAX = 4 * 8.54858e-6 * 838.0**2

# (case, beta, phi_d, alpha_d, f_E^d, T_sum^d), Table I of the paper
TABLE_I = [
    (1, -30, -5, -25, 1.5370, 8.8177),
    (2, -30, -10, -20, 3.7840, 10.8956),
    (3, -60, -10, -50, 1.6895, 8.4258),
    (4, -60, -15, -45, 2.7280, 9.1281),
    (5, -90, -15, -75, 1.9970, 7.7160),
    (6, -90, -20, -70, 2.7127, 7.9314),
]


@pytest.mark.parametrize(("case", "beta", "phi", "alpha", "f_e", "t_sum"), TABLE_I)
def test_table_i_reproduced(
    case: int, beta: float, phi: float, alpha: float, f_e: float, t_sum: float
) -> None:
    pose = model.pose_for_roll(math.radians(beta), math.radians(phi), G_T, T_MAX)
    # The paper prints four decimals: agreement to half a unit of the last digit.
    assert abs(pose.force_n - f_e) <= 0.5e-4
    assert abs(pose.thrust_n - t_sum) <= 0.5e-4
    assert math.degrees(pose.alpha) == pytest.approx(alpha, abs=1e-9)


def test_table_i_vectorised_matches_scalar() -> None:
    beta = np.radians([r[1] for r in TABLE_I])
    phi = np.radians([r[2] for r in TABLE_I])
    f, fz, t = model.forward(beta, phi, G_T)
    np.testing.assert_allclose(f, [r[4] for r in TABLE_I], atol=0.5e-4)
    np.testing.assert_allclose(t, [r[5] for r in TABLE_I], atol=0.5e-4)
    np.testing.assert_allclose(fz, np.asarray(f) * np.cos(np.abs(beta)), rtol=1e-15)


# The valid domain: beta0 in (0, 90] deg, phi0 in [0, beta0) away from the singularity.
poses = st.tuples(
    st.floats(min_value=1.0, max_value=90.0),
    st.floats(min_value=0.0, max_value=0.98),
    st.sampled_from([-1.0, 1.0]),
).map(lambda t: (t[2] * math.radians(t[0]), t[2] * math.radians(t[0]) * t[1]))


@settings(max_examples=300, deadline=None)
@given(poses)
def test_equilibrium_equations_hold(pose: tuple[float, float]) -> None:
    beta, phi = pose
    if abs(beta) - abs(phi) < model.SINGULAR_ALPHA_RAD:
        return
    f, _, t = model.forward(beta, phi, G_T)
    b0, p0 = abs(beta), abs(phi)
    a0 = b0 - p0
    scale = G_T + f + t  # relative to the magnitudes in the balance
    # Z and Y force balances and the Task-1 angle relation, to 1e-9 relative (float64 rounding).
    assert abs(t * math.cos(p0) - (G_T + f * math.cos(b0))) <= 1e-9 * scale
    assert abs(t * math.sin(p0) - f * math.sin(b0)) <= 1e-9 * scale
    assert abs(math.sin(a0) - math.sin(b0 - p0)) <= 1e-12
    # Thrust is the length of what it balances (the inverse's closed form).
    assert t == pytest.approx(math.hypot(f * math.sin(b0), G_T + f * math.cos(b0)), rel=1e-9)


@settings(max_examples=300, deadline=None)
@given(poses)
def test_inverse_round_trips(pose: tuple[float, float]) -> None:
    beta, phi = pose
    if abs(beta) - abs(phi) < 2 * model.SINGULAR_ALPHA_RAD:
        return
    f, _, _ = model.forward(beta, phi, G_T)
    phi2, alpha2 = model.inverse(beta, f, G_T)
    # Near phi0 = 0 the force is ~0 and phi is recovered to absolute 1e-9 rad.
    assert phi2 == pytest.approx(phi, rel=1e-9, abs=1e-9)
    assert alpha2 == pytest.approx(model.k_s(beta) * (abs(beta) - abs(phi)), rel=1e-9, abs=1e-9)


def test_sensitivity_matches_finite_difference() -> None:
    beta, phi, h = math.radians(-60), math.radians(-10), 1e-6
    f1, _, _ = model.forward(beta, phi - h, G_T)  # phi0 grows as phi goes more negative
    f0, _, _ = model.forward(beta, phi + h, G_T)
    # Central difference error is O(h^2 f''') ~ 1e-11 here.
    assert model.force_sensitivity(beta, phi, G_T) == pytest.approx((f1 - f0) / (2 * h), rel=1e-6)


def test_sensitivity_grows_towards_singularity() -> None:
    beta = math.radians(30)
    s = [model.force_sensitivity(beta, math.radians(p), G_T) for p in (5, 15, 25, 29)]
    assert all(a < b for a, b in itertools.pairwise(s))
    pose = model.pose_for_roll(beta, math.radians(29), G_T)
    assert math.degrees(pose.singularity_margin) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize(
    ("beta", "phi", "error", "words"),
    [
        (0.0, 0.0, model.BetaZeroError, "beta = 0"),
        (-60.0, 10.0, model.SignMismatchError, "one sign"),
        (60.0, -10.0, model.SignMismatchError, "one sign"),
        (-60.0, -60.0, model.InfeasiblePoseError, "below |beta|"),
        (-60.0, -70.0, model.InfeasiblePoseError, "below |beta|"),
        (-60.0, -59.8, model.SingularPoseError, "singularity"),
        (-120.0, -10.0, model.InfeasiblePoseError, "[-90, 90]"),
    ],
)
def test_refusals(beta: float, phi: float, error: type[Exception], words: str) -> None:
    with pytest.raises(error, match=words.replace("[", r"\[").replace("|", r"\|")):
        model.forward(math.radians(beta), math.radians(phi), G_T)


def test_thrust_limit_refused() -> None:
    # beta0 = 10 deg, phi0 = 8 deg: sin(10)/sin(2) = 4.98 > 3.2 (PHYSICS.md saturation bound)
    with pytest.raises(model.ThrustLimitError, match="more than the 24"):
        model.pose_for_roll(math.radians(10), math.radians(8), G_T, T_MAX)


def test_inverse_refusals() -> None:
    with pytest.raises(model.InfeasiblePoseError, match=">= 0"):
        model.inverse(math.radians(-60), -1.0, G_T)
    with pytest.raises(model.BetaZeroError):
        model.inverse(0.0, 1.0, G_T)
    with pytest.raises(model.ThrustLimitError):
        model.pose_for_force(math.radians(-30), 40.0, G_T, T_MAX)


def test_array_refusal_names_the_element() -> None:
    with pytest.raises(model.InfeasiblePoseError, match="element 1"):
        model.forward(np.radians([-60.0, -60.0]), np.radians([-10.0, -65.0]), G_T)


def test_positive_beta_mirrors_negative() -> None:
    a = model.pose_for_roll(math.radians(45), math.radians(12), G_T)
    b = model.pose_for_roll(math.radians(-45), math.radians(-12), G_T)
    assert a.force_n == pytest.approx(b.force_n, rel=1e-15)
    assert a.alpha == pytest.approx(-b.alpha, rel=1e-15)
    assert a.alpha > 0
