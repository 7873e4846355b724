"""The static-equilibrium interaction force model (paper Sec. III, PHYSICS.md).

With beta0 = |beta|, phi0 = |phi|, alpha0 = |alpha| = beta0 - phi0 and G_t = (m_E + m_B) g:

    f_E   = G_t sin(phi0) / sin(alpha0)         (force along Z_E, eq. zforce)
    f_E^Z = f_E cos(beta0)                      (its component along -Z, eq. f_E_Z)
    T_sum = G_t sin(beta0) / sin(alpha0)        (total thrust, eq. tsum)

valid for alpha0 != 0, beta0 != 0, phi0 < beta0, with beta, phi, alpha of one sign (k_s).

The inverse has a closed form. From f_E sin(beta0 - phi0) = G_t sin(phi0):

    tan(phi0) = f_E sin(beta0) / (G_t + f_E cos(beta0))

and T_sum is the length of the force the thrust must balance,
T_sum = sqrt((f_E sin beta0)^2 + (G_t + f_E cos beta0)^2).

Singularity (Sec. III-B): as alpha0 -> 0 force and thrust grow without bound; the force
sensitivity to roll is dF/dphi0 = G_t sin(beta0) / sin(alpha0)^2.

Every function takes scalars or numpy arrays (broadcast together) and angles in radians;
``*_deg`` helpers exist for the command line. Infeasible inputs raise a ``ModelError`` subclass
naming what was wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "G_STANDARD",
    "BetaZeroError",
    "InfeasiblePoseError",
    "ModelError",
    "Pose",
    "SignMismatchError",
    "SingularPoseError",
    "ThrustLimitError",
    "check_pose",
    "force_sensitivity",
    "forward",
    "inverse",
    "k_s",
    "pose_for_force",
    "pose_for_roll",
    "rot_x",
]

G_STANDARD = 9.80665
#: alpha0 below this (rad) is refused as singular: f_E and T_sum are unbounded there and a
#: 0.1 deg roll error already changes the force by more than G_t * sin(beta0) * 0.1 deg / alpha0^2.
SINGULAR_ALPHA_RAD = np.radians(0.5)

Float = float | NDArray[np.float64]


def rot_x(a: float) -> NDArray[np.float64]:
    """The elementary rotation about x by a (rad): the roll of the paper's planar model."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class ModelError(ValueError):
    """A pose or request the static-equilibrium model refuses."""


class BetaZeroError(ModelError):
    """beta0 = 0 (a ceiling): the model's formula does not apply (alpha0 = phi0 = 0 there)."""


class SignMismatchError(ModelError):
    """beta, phi and alpha must share one sign (the vehicle works below the surface)."""


class InfeasiblePoseError(ModelError):
    """phi0 >= beta0, a negative force, or a value outside [-90, 90] deg."""


class SingularPoseError(ModelError):
    """alpha0 too close to 0: force and thrust go to infinity."""


class ThrustLimitError(ModelError):
    """The pose needs more collective thrust than the vehicle has."""


def k_s(beta: ArrayLike) -> Float:
    """The paper's sign factor: +1 for positive beta, -1 for negative beta."""
    b = np.asarray(beta, dtype=float)
    out = np.where(b >= 0.0, 1.0, -1.0)
    return float(out) if out.ndim == 0 else out


def _first(mask: NDArray[np.bool_]) -> int | tuple[int, ...] | None:
    if not np.any(mask):
        return None
    idx = np.argwhere(mask)[0]
    return int(idx[0]) if idx.size == 1 else tuple(int(i) for i in idx)


def _where(mask: NDArray[np.bool_], shape: tuple[int, ...]) -> str:
    at = _first(mask)
    return "" if not shape or at is None else f" (element {at})"


def _deg(x: NDArray[np.float64], mask: NDArray[np.bool_]) -> float:
    return float(np.degrees(x[mask].flat[0]) if x.ndim else np.degrees(x))


def check_pose(
    beta: ArrayLike,
    phi: ArrayLike,
    *,
    singular_alpha: float = SINGULAR_ALPHA_RAD,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Validate (beta, phi) in radians and return (beta0, phi0, alpha0) as arrays."""
    b, p = np.broadcast_arrays(np.asarray(beta, dtype=float), np.asarray(phi, dtype=float))
    shape = b.shape
    half_pi = np.pi / 2 + 1e-12
    bad = ~np.isfinite(b) | ~np.isfinite(p) | (np.abs(b) > half_pi) | (np.abs(p) > half_pi)
    if np.any(bad):
        raise InfeasiblePoseError(
            f"beta and phi must be finite and within [-90, 90] deg{_where(bad, shape)}: "
            f"beta = {_deg(b, bad):.4g} deg, phi = {_deg(p, bad):.4g} deg"
        )
    zero = np.abs(b) < 1e-12
    if np.any(zero):
        raise BetaZeroError(
            f"beta = 0 (a ceiling){_where(zero, shape)}: the static-equilibrium formula needs beta0 != 0; "
            "there only alpha0 = phi0 = 0 pushes along Z_E, limited by thrust saturation"
        )
    mismatch = (p != 0.0) & (np.sign(p) != np.sign(b))
    if np.any(mismatch):
        raise SignMismatchError(
            f"roll phi = {_deg(p, mismatch):.4g} deg and beta = {_deg(b, mismatch):.4g} deg must have one sign"
            f"{_where(mismatch, shape)} (k_s = sign(beta); the vehicle works below the surface)"
        )
    b0, p0 = np.abs(b), np.abs(p)
    a0 = b0 - p0
    over = p0 >= b0
    if np.any(over):
        raise InfeasiblePoseError(
            f"|phi| = {_deg(p0, over):.4g} deg must be below |beta| = {_deg(b0, over):.4g} deg{_where(over, shape)} "
            "(phi0 < beta0; phi0 = beta0 is the singularity alpha0 = 0)"
        )
    sing = a0 < singular_alpha
    if np.any(sing):
        raise SingularPoseError(
            f"alpha0 = beta0 - phi0 = {_deg(a0, sing):.4g} deg is within {np.degrees(singular_alpha):.3g} deg "
            f"of the singularity alpha0 = 0{_where(sing, shape)}: force and thrust go to infinity"
        )
    return b0, p0, a0


def _out(x: NDArray[np.float64]) -> Float:
    return float(x) if x.ndim == 0 else x


@dataclass(frozen=True)
class Pose:
    """One static-equilibrium pose. Angles are signed (k_s applied), in radians."""

    beta: Float
    roll: Float
    alpha: Float
    force_n: Float
    force_z_n: Float
    thrust_n: Float
    g_t_n: float

    @property
    def singularity_margin(self) -> Float:
        """alpha0 = beta0 - phi0 (rad): how far the pose is from the singularity."""
        return _out(np.abs(np.asarray(self.alpha)))

    @property
    def dforce_droll(self) -> Float:
        """dF_E/dphi0 = G_t sin(beta0) / sin(alpha0)^2 (N/rad)."""
        return force_sensitivity(self.beta, self.roll, g_t=self.g_t_n)

    @property
    def dthrust_droll(self) -> Float:
        """dT_sum/dphi0 = G_t sin(beta0) cos(alpha0) / sin(alpha0)^2 (N/rad)."""
        b0 = np.abs(np.asarray(self.beta))
        a0 = np.abs(np.asarray(self.alpha))
        return _out(self.g_t_n * np.sin(b0) * np.cos(a0) / np.sin(a0) ** 2)

    def as_dict_deg(self) -> dict[str, float]:
        return {
            "beta_deg": float(np.degrees(self.beta)),
            "roll_deg": float(np.degrees(self.roll)),
            "alpha_deg": float(np.degrees(self.alpha)),
            "force_n": float(self.force_n),
            "force_z_n": float(self.force_z_n),
            "thrust_n": float(self.thrust_n),
            "singularity_margin_deg": float(np.degrees(self.singularity_margin)),
            "dforce_droll_n_per_deg": float(np.radians(1.0) * self.dforce_droll),
        }


def forward(beta: ArrayLike, phi: ArrayLike, g_t: float) -> tuple[Float, Float, Float]:
    """(f_E, f_E^Z, T_sum) for surface angle beta and roll phi (rad), total weight g_t (N)."""
    b0, p0, a0 = check_pose(beta, phi)
    sa = np.sin(a0)
    f = g_t * np.sin(p0) / sa
    return _out(f), _out(f * np.cos(b0)), _out(g_t * np.sin(b0) / sa)


def force_sensitivity(beta: ArrayLike, phi: ArrayLike, g_t: float) -> Float:
    """dF_E/dphi0 (N/rad) at (beta, phi): G_t sin(beta0) / sin(alpha0)^2."""
    b0, _, a0 = check_pose(beta, phi)
    return _out(g_t * np.sin(b0) / np.sin(a0) ** 2)


def inverse(beta: ArrayLike, force: ArrayLike, g_t: float) -> tuple[Float, Float]:
    """Signed (phi, alpha) in rad that give the force f_E (N) on surface beta (rad)."""
    b, f = np.broadcast_arrays(np.asarray(beta, dtype=float), np.asarray(force, dtype=float))
    if np.any(~np.isfinite(f) | (f < 0.0)):
        bad = ~np.isfinite(f) | (f < 0.0)
        raise InfeasiblePoseError(
            f"force f_E = {f[bad].flat[0] if f.ndim else f:.4g} N must be finite and >= 0"
        )
    zero = np.abs(b) < 1e-12
    if np.any(zero):
        raise BetaZeroError(
            "beta = 0 (a ceiling): the static-equilibrium formula needs beta0 != 0; "
            "there only alpha0 = phi0 = 0 pushes along Z_E, limited by thrust saturation"
        )
    if np.any(np.abs(b) > np.pi / 2 + 1e-12):
        raise InfeasiblePoseError("beta must be within [-90, 90] deg")
    b0 = np.abs(b)
    p0 = np.arctan2(f * np.sin(b0), g_t + f * np.cos(b0))
    ks = np.where(b >= 0.0, 1.0, -1.0)
    phi = ks * p0
    check_pose(b, phi)  # refuses the singular neighbourhood (very large forces)
    return _out(phi), _out(ks * (b0 - p0))


def pose_for_roll(
    beta: ArrayLike, phi: ArrayLike, g_t: float, thrust_max: float | None = None
) -> Pose:
    """The equilibrium pose at roll phi; refuses it when T_sum exceeds thrust_max."""
    f, fz, t = forward(beta, phi, g_t)
    b = np.asarray(beta, dtype=float)
    p = np.asarray(phi, dtype=float)
    ks = np.where(b >= 0.0, 1.0, -1.0)
    alpha = ks * (np.abs(b) - np.abs(p))
    pose = Pose(_out(b + 0 * p), _out(p + 0 * b), _out(alpha), f, fz, t, float(g_t))
    _check_thrust(pose, thrust_max)
    return pose


def pose_for_force(
    beta: ArrayLike, force: ArrayLike, g_t: float, thrust_max: float | None = None
) -> Pose:
    """The equilibrium pose that exerts force f_E on surface beta; refuses it beyond thrust_max."""
    phi, _ = inverse(beta, force, g_t)
    return pose_for_roll(beta, phi, g_t, thrust_max)


def _check_thrust(pose: Pose, thrust_max: float | None) -> None:
    if thrust_max is None:
        return
    t = np.asarray(pose.thrust_n)
    over = t > thrust_max
    if np.any(over):
        at = "" if t.ndim == 0 else f" (element {_first(over)})"
        raise ThrustLimitError(
            f"the pose needs T_sum = {float(t[over].flat[0] if t.ndim else t):.4g} N of thrust, more than the "
            f"{thrust_max:.4g} N available{at}: sin(beta0)/sin(alpha0) must stay below {thrust_max / pose.g_t_n:.3g}"
        )
