"""External wrench observers of the companion (PHYSICS.md "Interaction force estimation").

Two observers with the same inputs (the autopilot's telemetry on the wire: HIGHRES_IMU specific
force and gyro in FRD, LOCAL_POSITION_NED velocity, ATTITUDE_QUATERNION q_NED_FRD, the motor
commands of ACTUATOR_OUTPUT_STATUS or the commanded collective thrust, and the joint angle):

* ``KalmanWrenchObserver`` -- this project's Kalman form on ``filterpy.kalman.KalmanFilter``.
  Two filters, one per subsystem:
  translational, world frame W (NWU): x = [v_W (3), F_W (3)], m_B v' = T R e3 - m_B g e3 + F,
  F a random walk; measured through the accelerometer (as z_a = m_B R a_imu_B - T R e3, the
  force the specific force implies) and the autopilot's velocity;
  rotational, body frame B (FLU): x = [omega_B (3), tau_B (3)],
  J omega' = tau_rotors - omega x J omega + tau, tau a random walk; measured through the gyro.
* ``HybridWrenchObserver`` -- Tomic, Ott, Haddadin (IEEE T-RO 33(6), 2017), the paper's
  observer: force from acceleration, f_raw = R (m_B a_imu_B - T e3), dF/dt = K_F (f_raw - F);
  torque from momentum (body frame form), L = J omega, e_L integrates (L x omega + tau_rotors +
  tau_hat), tau_hat = K_T (L - e_L). The estimate is a first-order lag of the true wrench with
  bandwidth K.

Both come as pure step functions on arrays (``kalman_predict``, ``kalman_update``, the model
builders, ``hybrid_step``) and a thin stateful class (the filterpy habit: two forms, one test
that they agree to 1e-12).

The mass in both models is the BODY mass m_B, so the estimated wrench contains the
manipulator's gravity D = [0, 0, -m_E g, -m_E g l_GE, 0, 0] (paper eq. d; here the full 3-D
form: force -m_E g e3 at the arm's centre of gravity r = R_B (joint_offset e3 + R_x(alpha) cog e3)).
``contact_wrench`` subtracts it and removes the hover bias; ``force_in_e`` expresses the rest in
the end-effector frame E, R_W_E = R_W_B R_x(alpha).

Sign conventions (tested): ``force_w`` is the external force ON the vehicle (the surface pushing
the tool: along -Z_E in contact). ``force_e`` is the force the tool exerts on the surface,
expressed in E (the plant's ``plant/truth/force_e``), so its z, ``f_e_n`` = -(R_W_E^T force_w)_z,
is the pushing force f_E >= 0.

The hover calibration averages the estimate over ``observer.calibration_s`` of hover without
contact and removes that constant bias (thrust-curve, mass and accelerometer-bias errors) in
the BODY frame, where an accelerometer bias lives.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from firmware_interface.scenario import Scenario
from udt_sitl.companion.model import rot_x
from udt_sitl.companion.thrust import RotorModel

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]

__all__ = [
    "HybridState",
    "HybridWrenchObserver",
    "KalmanWrenchObserver",
    "ObserverDivergedError",
    "Sample",
    "WrenchEstimate",
    "arm_gravity_wrench",
    "body_inputs_from_wire",
    "contact_wrench",
    "force_in_e",
    "hybrid_step",
    "kalman_predict",
    "kalman_update",
    "rot_x",
    "rotational_model",
    "sample_from_wire",
    "steady_posterior_covariance",
    "translational_model",
]

E3 = np.array([0.0, 0.0, 1.0])
_FLIP = np.array([1.0, -1.0, -1.0])  # NED <-> NWU, FRD <-> FLU (firmware_interface.frames)
#: A force estimate beyond this (N) means the filter left any physical range (the vehicle's
#: whole thrust is ~24 N): the mission aborts on it.
DIVERGED_FORCE_N = 200.0
DIVERGED_SAMPLES = 3


class ObserverDivergedError(RuntimeError):
    """The wrench estimate is non-finite or beyond any physical value."""


# ---------------------------------------------------------------------------------------------
# Geometry shared by both observers


def cross3(a: Vec, b: Vec) -> Vec:
    """a x b for 3-vectors (numpy's general ``cross`` costs many times more per call)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def quat_ned_frd_to_R_W_B(q_wxyz: Vec) -> Mat:
    """R_W_B (NWU <- FLU) from the wire's q_NED_FRD (w, x, y, z): R = C R_NED_FRD C."""
    w, x, y, z = float(q_wxyz[0]), float(q_wxyz[1]), -float(q_wxyz[2]), -float(q_wxyz[3])
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
        ]
    )


def arm_gravity_wrench(
    R_W_B: Mat, alpha_rad: float, m_e_kg: float, cog_m: float, joint_offset_m: float, g: float
) -> tuple[Vec, Vec]:
    """The manipulator's gravity D as seen by a body-mass model: (force_W, torque_B).

    Force -m_E g e3 (W) acting at the link's centre of gravity r_B = joint_offset e3 +
    R_x(alpha) cog e3 (B, from the body CoG); torque r_B x (R^T f). In the paper's plane this is
    D = [0, 0, -m_E g, -m_E g l_GE, 0, 0].
    """
    f_w = np.array([0.0, 0.0, -m_e_kg * g])
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    r_b = np.array([0.0, -sa * cog_m, joint_offset_m + ca * cog_m])
    return f_w, cross3(r_b, R_W_B.T @ f_w)


def force_in_e(force_w: Vec, R_W_B: Mat, alpha_rad: float) -> Vec:
    """The force the tool exerts on the surface, in E, from the external force on the vehicle (W)."""
    R_W_E = R_W_B @ rot_x(alpha_rad)
    return -(R_W_E.T @ force_w)


def contact_wrench(
    force_w: Vec,
    torque_b: Vec,
    R_W_B: Mat,
    d_force_w: Vec,
    d_torque_b: Vec,
    bias_f_b: Vec,
    bias_t_b: Vec,
) -> tuple[Vec, Vec]:
    """Estimated wrench minus the arm's gravity D and the body-frame hover bias: (f_W, tau_B)."""
    f = force_w - d_force_w - R_W_B @ bias_f_b
    t = torque_b - d_torque_b - bias_t_b
    return f, t


# ---------------------------------------------------------------------------------------------
# Kalman form: pure functions


def translational_model(
    dt_s: float, m_kg: float, q_velocity: float, q_force: float
) -> tuple[Mat, Mat, Mat]:
    """(F, B, Q) of x = [v_W, F_W] with input u = T R e3 / m - g e3 (m/s^2)."""
    F = np.eye(6)
    F[0:3, 3:6] = np.eye(3) * (dt_s / m_kg)
    B = np.zeros((6, 3))
    B[0:3, :] = np.eye(3) * dt_s
    Q = np.diag([q_velocity * dt_s] * 3 + [q_force * dt_s] * 3)
    return F, B, Q


def translational_measurement(m_kg: float, r_accel: float, r_velocity: float) -> tuple[Mat, Mat]:
    """(H, R) for z = [m R a_imu_B - T R e3 (N), v_W (m/s)]."""
    H = np.zeros((6, 6))
    H[0:3, 3:6] = np.eye(3)
    H[3:6, 0:3] = np.eye(3)
    R = np.diag([m_kg * m_kg * r_accel] * 3 + [r_velocity] * 3)
    return H, R


def rotational_model(
    dt_s: float, J_diag: Vec, q_rate: float, q_torque: float
) -> tuple[Mat, Mat, Mat]:
    """(F, B, Q) of x = [omega_B, tau_B] with input u = tau_rotors - omega x J omega (N m)."""
    Jinv = np.diag(1.0 / J_diag)
    F = np.eye(6)
    F[0:3, 3:6] = Jinv * dt_s
    B = np.zeros((6, 3))
    B[0:3, :] = Jinv * dt_s
    Q = np.diag([q_rate * dt_s] * 3 + [q_torque * dt_s] * 3)
    return F, B, Q


def rotational_measurement(r_gyro: float) -> tuple[Mat, Mat]:
    H = np.zeros((3, 6))
    H[:, 0:3] = np.eye(3)
    return H, np.eye(3) * r_gyro


def kalman_predict(x: Vec, P: Mat, F: Mat, Q: Mat, B: Mat, u: Vec) -> tuple[Vec, Mat]:
    """x = F x + B u, P = F P F^T + Q (filterpy's ``KalmanFilter.predict``)."""
    return F @ x + B @ u, F @ P @ F.T + Q


def kalman_update(x: Vec, P: Mat, z: Vec, H: Mat, R: Mat) -> tuple[Vec, Mat]:
    """Measurement update in the Joseph form, as filterpy's ``KalmanFilter.update``."""
    y = z - H @ x
    PHT = P @ H.T
    S = H @ PHT + R
    K = PHT @ np.linalg.inv(S)
    x = x + K @ y
    I_KH = np.eye(x.shape[0]) - K @ H
    return x, I_KH @ P @ I_KH.T + K @ R @ K.T


def steady_posterior_covariance(
    F: Mat, H: Mat, Q: Mat, R: Mat, tol: float = 1e-14, max_iter: int = 64
) -> Mat | None:
    """The covariance after an update once the Riccati recursion has converged, or None.

    The prior P- is the stabilizing solution of the filter's discrete algebraic Riccati
    equation P- = F P- F^T - F P- H^T (H P- H^T + R)^-1 H P- F^T + Q, i.e.
    P- = F P- (I + G P-)^-1 F^T + Q with G = H^T R^-1 H, found by the structure-preserving
    doubling algorithm (Chu, Fan, Lin 2005): A_0 = F^T, G_0 = G, H_0 = Q,
    W = I + G_k H_k, A_k+1 = A_k W^-1 A_k, G_k+1 = G_k + A_k W^-1 G_k A_k^T,
    H_k+1 = H_k + A_k^T H_k W^-1 A_k -> P- (quadratic convergence: ~10 iterations of 6x6 solves
    where the recursion itself needs hundreds of steps). Not scipy.linalg.solve_discrete_are:
    its LAPACK calls start OpenBLAS's worker threads, which then spin beside every later small
    product of the process (docs/PERFORMANCE.md, companion). The posterior is the Joseph
    form (I - K H) P- (I - K H)^T + K R K^T, K = P- H^T (H P- H^T + R)^-1, what filterpy's
    update leaves in ``kf.P``: a filter started there is stationary from its first step.
    None when the doubling does not converge (no stabilizing solution: an undetectable model).
    """
    n = F.shape[0]
    eye = np.eye(n)
    A = F.T.copy()
    G = H.T @ np.linalg.solve(R, H)
    X = Q.copy()
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging doubling: None below
        for _ in range(max_iter):
            W = eye + G @ X
            try:
                WA = np.linalg.solve(W, A)
                WG = np.linalg.solve(W, G)
            except np.linalg.LinAlgError:
                return None
            X_new = X + A.T @ X @ WA
            G = G + A @ WG @ A.T
            A = A @ WA
            if not (np.all(np.isfinite(X_new)) and np.all(np.isfinite(A))):
                return None
            done = float(np.abs(X_new - X).max()) <= tol * float(np.abs(X_new).max())
            X = X_new
            if done:
                break
        else:
            return None
    Pm = 0.5 * (X + X.T)
    K = Pm @ H.T @ np.linalg.inv(H @ Pm @ H.T + R)
    I_KH = eye - K @ H
    P: Mat = I_KH @ Pm @ I_KH.T + K @ R @ K.T
    return 0.5 * (P + P.T)


def accel_force_w(accel_b: Vec, thrust_n: float, R_W_B: Mat, m_kg: float) -> Vec:
    """f_raw = R (m a_imu_B - T e3): the external force the specific force implies (W)."""
    return R_W_B @ (m_kg * accel_b - thrust_n * E3)


def translational_input(thrust_n: float, R_W_B: Mat, m_kg: float, g: float) -> Vec:
    return R_W_B[:, 2] * (thrust_n / m_kg) - g * E3


def rotational_input(tau_rotors_b: Vec, omega_b: Vec, J_diag: Vec) -> Vec:
    return tau_rotors_b - cross3(omega_b, J_diag * omega_b)


# ---------------------------------------------------------------------------------------------
# Hybrid form: pure function


@dataclass(frozen=True)
class HybridState:
    force_w: Vec  # filtered external force F (W)
    e_l_b: Vec  # integrated momentum model e_L (B)
    torque_b: Vec  # tau_hat (B)


def hybrid_init(
    accel_b: Vec, omega_b: Vec, R_W_B: Mat, thrust_n: float, m_kg: float, J_diag: Vec
) -> HybridState:
    """Start on the first sample: F = f_raw, e_L = L (no torque yet)."""
    return HybridState(accel_force_w(accel_b, thrust_n, R_W_B, m_kg), J_diag * omega_b, np.zeros(3))


def hybrid_step(
    s: HybridState,
    accel_b: Vec,
    omega_b: Vec,
    R_W_B: Mat,
    thrust_n: float,
    tau_rotors_b: Vec,
    dt_s: float,
    m_kg: float,
    J_diag: Vec,
    k_force: float,
    k_torque: float,
) -> HybridState:
    """One step of Tomic's hybrid observer.

    Force: exact first-order lag (gain 1 - exp(-K_F dt), the ZOH form of dF/dt = K_F (f_raw - F)).
    Torque: momentum observer, e_L advanced with the previous tau_hat, then tau_hat = K_T (L - e_L).
    """
    f_raw = accel_force_w(accel_b, thrust_n, R_W_B, m_kg)
    a = 1.0 - math.exp(-k_force * dt_s)
    force_w = s.force_w + a * (f_raw - s.force_w)
    L = J_diag * omega_b
    e_l = s.e_l_b + dt_s * (cross3(L, omega_b) + tau_rotors_b + s.torque_b)
    return HybridState(force_w, e_l, k_torque * (L - e_l))


# ---------------------------------------------------------------------------------------------
# Stateful classes


class WrenchEstimate:
    """One observer output. Frames: W = NWU, B = FLU, E = end effector.

    ``force_w``: contact force on the vehicle, D and bias removed (W); ``torque_b``: contact
    torque on the vehicle, D and bias removed (B); ``force_e``: the force the tool exerts on
    the surface (E); ``raw_force_w``: the observer's own estimate (contains D and the bias).
    Stored as given (the observers give float tuples, ``*_floats``); the array attributes are
    made on first access (the node reads floats, and four arrays per estimate cost CPU).
    """

    __slots__ = ("_a", "force_e_floats", "force_w_floats", "raw_floats", "t_us", "torque_floats")

    def __init__(
        self,
        t_us: int,
        force_w: Vec | Sequence[float],
        torque_b: Vec | Sequence[float],
        force_e: Vec | Sequence[float],
        raw_force_w: Vec | Sequence[float],
    ) -> None:
        self.t_us = t_us
        self.force_w_floats = force_w
        self.torque_floats = torque_b
        self.force_e_floats = force_e
        self.raw_floats = raw_force_w
        self._a: dict[str, Vec] = {}

    def _array(self, name: str, v: Vec | Sequence[float]) -> Vec:
        a = self._a.get(name)
        if a is None:
            a = self._a[name] = np.array(v, dtype=float)
        return a

    @property
    def force_w(self) -> Vec:
        return self._array("f", self.force_w_floats)

    @property
    def torque_b(self) -> Vec:
        return self._array("t", self.torque_floats)

    @property
    def force_e(self) -> Vec:
        return self._array("e", self.force_e_floats)

    @property
    def raw_force_w(self) -> Vec:
        return self._array("r", self.raw_floats)

    @property
    def f_e_n(self) -> float:
        """Pushing force f_E along Z_E (N), >= 0 in contact."""
        return float(self.force_e_floats[2])

    def torque_w(self, R_W_B: Mat) -> Vec:
        """The contact torque in W (needs the attitude the estimate was made with)."""
        return R_W_B @ self.torque_b

    def __repr__(self) -> str:
        return (
            f"WrenchEstimate(t_us={self.t_us}, force_w={list(self.force_w_floats)}, "
            f"torque_b={list(self.torque_floats)}, force_e={list(self.force_e_floats)}, "
            f"raw_force_w={list(self.raw_floats)})"
        )


#: (accel_b, omega_b, vel_w, R_W_B): the wire telemetry in the internal frames.
BodyInputs = tuple[Vec, Vec, Vec, Mat]

F3 = tuple[float, float, float]


def _rows_ned_frd_to_R_W_B(q: Sequence[float]) -> list[list[float]]:
    """The rows of ``quat_ned_frd_to_R_W_B`` as floats (the same operations)."""
    w, x, y, z = float(q[0]), float(q[1]), -float(q[2]), -float(q[3])
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    return [
        [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
    ]


class Sample:
    """One sample in the internal frames as plain floats, shared by both observers (speed,
    issue 6: the node converts the wire telemetry once per control step).

    ``a``, ``w``, ``v``: accel_b, omega_b, vel_w; ``R``: R_W_B (a C-ordered array, kept for
    the two products that stay numpy's: its matmul sums in another order than a written-out
    dot product) and ``r``, its rows as floats; ``T``, ``tau``: the known rotor wrench;
    ``f_raw``: ``accel_force_w`` for the mass ``m``."""

    __slots__ = ("R", "T", "a", "f_raw", "m", "r", "tau", "v", "w")

    def __init__(
        self,
        a: F3,
        w: F3,
        v: F3,
        R: Mat,
        T: float,
        tau: F3,
        m_kg: float,
        r: list[list[float]] | None = None,
        f_raw: list[float] | None = None,
    ) -> None:
        self.a, self.w, self.v, self.R, self.T, self.tau = a, w, v, R, T, tau
        self.r = R.tolist() if r is None else r
        self.m = m_kg
        self.f_raw = self.force_for(m_kg) if f_raw is None else f_raw

    def force_for(self, m_kg: float) -> list[float]:
        """``accel_force_w``: R (m a - T e3), element-wise in floats, the product numpy's."""
        a0, a1, a2 = self.a
        T = self.T
        v = np.array([m_kg * a0 - T * 0.0, m_kg * a1 - T * 0.0, m_kg * a2 - T * 1.0])
        # R.dot: numpy's matmul of R @ v (the same BLAS product and bits, tested), faster
        f: list[float] = self.R.dot(v).tolist()
        return f


def sample_from_wire(
    accel_frd: Sequence[float],
    gyro_frd: Sequence[float],
    vel_ned: Sequence[float],
    q_ned_frd: Sequence[float],
    thrust_n: float,
    tau_b: Sequence[float],
    m_kg: float,
) -> Sample:
    """``body_inputs_from_wire`` and the rotor wrench as a ``Sample`` (the same bits;
    ``_rows_ned_frd_to_R_W_B`` and ``Sample.force_for`` written in line: once per step)."""
    a, g, v, q = accel_frd, gyro_frd, vel_ned, q_ned_frd
    w, x, y, z = float(q[0]), float(q[1]), -float(q[2]), -float(q[3])
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    r00, r01, r02 = 1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)
    r10, r11, r12 = s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)
    r20, r21, r22 = s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)
    R = np.array([r00, r01, r02, r10, r11, r12, r20, r21, r22]).reshape(3, 3)
    a0, a1, a2 = float(a[0]), -float(a[1]), -float(a[2])
    T = float(thrust_n)
    f_raw: list[float] = R.dot(
        np.array([m_kg * a0 - T * 0.0, m_kg * a1 - T * 0.0, m_kg * a2 - T * 1.0])
    ).tolist()
    return Sample(
        (a0, a1, a2),
        (float(g[0]), -float(g[1]), -float(g[2])),
        (float(v[0]), -float(v[1]), -float(v[2])),
        R,
        T,
        (float(tau_b[0]), float(tau_b[1]), float(tau_b[2])),
        m_kg,
        [[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]],
        f_raw,
    )


def body_inputs_from_wire(
    accel_frd: Vec, gyro_frd: Vec, vel_ned: Vec, q_ned_frd: Vec
) -> BodyInputs:
    """FRD / NED wire vectors -> FLU / NWU (y and z negated: the same bits as multiplying by
    (1, -1, -1)) and R_W_B. Both observers take the same inputs: the node converts once and
    passes the result to both (``body_inputs=``)."""
    a, g, v = accel_frd, gyro_frd, vel_ned
    return (
        np.array([float(a[0]), -float(a[1]), -float(a[2])]),
        np.array([float(g[0]), -float(g[1]), -float(g[2])]),
        np.array([float(v[0]), -float(v[1]), -float(v[2])]),
        quat_ned_frd_to_R_W_B(q_ned_frd),
    )


class _Inputs:
    """Wire -> internal conversion and the known rotor wrench, shared by both observers."""

    def __init__(self, scenario: Scenario) -> None:
        self.m = scenario.vehicle.mass_body_kg
        self.J = np.asarray(scenario.vehicle.inertia_kgm2, dtype=float)
        j0, j1, j2 = self.J.tolist()
        self.J_floats = (float(j0), float(j1), float(j2))
        self.g = scenario.world.gravity_m_s2
        self.arm = scenario.arm
        self._w_arm = self.arm.mass_kg * self.g  # m_E g
        self._alpha: tuple[float, float, float, float, float] | None = None
        self.rotors = RotorModel(scenario.vehicle)
        self.thrust_max = scenario.vehicle.thrust_max_n
        ob = scenario.companion.observer
        self.calibration_us = round(ob.calibration_s * 1e6)
        self.bias_f_b = np.zeros(3)
        self.bias_t_b = np.zeros(3)
        self._cal_f = np.zeros(3)
        self._cal_t = np.zeros(3)
        self._cal_n = 0
        self._cal_end_us: int | None = None
        self.calibrated = False
        self._over = 0
        self.last_t_us: int | None = None

    def convert(
        self,
        accel_frd: Vec,
        gyro_frd: Vec,
        vel_ned: Vec,
        q_ned_frd: Vec,
        motor_cmds: Vec | None,
        thrust_n: float | None,
        dt_s: float,
        rotor_wrench: tuple[float, Vec] | None = None,
        body_inputs: BodyInputs | None = None,
    ) -> tuple[Vec, Vec, Vec, Mat, float, Vec]:
        if body_inputs is None:
            body_inputs = body_inputs_from_wire(accel_frd, gyro_frd, vel_ned, q_ned_frd)
        accel_b, omega_b, vel_w, R = body_inputs
        if rotor_wrench is not None:
            T, tau = rotor_wrench  # computed once by the caller for both observers
        elif motor_cmds is not None:
            T, tau = self.rotors.step(np.asarray(motor_cmds, dtype=float), dt_s)
        elif thrust_n is not None:
            # No motor feedback: the commanded collective thrust, torques unknown (taken as 0,
            # so the torque estimate then also carries the attitude controller's torques).
            T, tau = float(thrust_n), np.zeros(3)
        else:
            raise ValueError("observer update needs motor_cmds or thrust_n")
        return accel_b, omega_b, vel_w, R, T, tau

    def sample(
        self,
        accel_frd: Vec,
        gyro_frd: Vec,
        vel_ned: Vec,
        q_ned_frd: Vec,
        motor_cmds: Vec | None,
        thrust_n: float | None,
        dt_s: float,
        rotor_wrench: tuple[float, Vec] | None,
        body_inputs: BodyInputs | None,
    ) -> Sample:
        """``convert`` as a ``Sample``."""
        a_b, w_b, v_w, R, T, tau = self.convert(
            accel_frd,
            gyro_frd,
            vel_ned,
            q_ned_frd,
            motor_cmds,
            thrust_n,
            dt_s,
            rotor_wrench,
            body_inputs,
        )
        a0, a1, a2 = np.asarray(a_b, dtype=float).tolist()
        w0, w1, w2 = np.asarray(w_b, dtype=float).tolist()
        v0, v1, v2 = np.asarray(v_w, dtype=float).tolist()
        u0, u1, u2 = np.asarray(tau, dtype=float).tolist()
        return Sample(
            (a0, a1, a2),
            (w0, w1, w2),
            (v0, v1, v2),
            np.ascontiguousarray(R, dtype=float),
            float(T),
            (u0, u1, u2),
            self.m,
        )

    def dt(self, t_us: int) -> float:
        dt = 0.0 if self.last_t_us is None else (t_us - self.last_t_us) * 1e-6
        self.last_t_us = t_us
        return dt

    def start_calibration(self, t_us: int) -> None:
        """Average the next calibration_s of estimates (hover, no contact) as the bias."""
        self._cal_f[:] = 0.0
        self._cal_t[:] = 0.0
        self._cal_n = 0
        self._cal_end_us = t_us + self.calibration_us
        self.calibrated = False

    @property
    def calibrating(self) -> bool:
        return self._cal_end_us is not None

    def finish(
        self, t_us: int, force_w: Vec, torque_b: Vec, R: Mat, alpha: float
    ) -> WrenchEstimate:
        """D, the calibration and the E frame (``finish_floats`` on arrays)."""
        f0, f1, f2 = np.asarray(force_w, dtype=float).tolist()
        t0, t1, t2 = np.asarray(torque_b, dtype=float).tolist()
        R = np.ascontiguousarray(R, dtype=float)
        return self.finish_floats(t_us, f0, f1, f2, t0, t1, t2, R, R.tolist(), alpha)

    def finish_floats(
        self,
        t_us: int,
        rf0: float,
        rf1: float,
        rf2: float,
        tb0: float,
        tb1: float,
        tb2: float,
        R: Mat,
        r: list[list[float]],
        alpha: float,
    ) -> WrenchEstimate:
        """D, the calibration and the E frame: ``arm_gravity_wrench``, ``contact_wrench`` and
        ``force_in_e`` written out in floats (this runs twice per control step). Element-wise
        steps and R^T f are plain floats (the same IEEE operations in the same order as
        numpy's); R @ bias stays numpy's (its matmul of a C-ordered matrix sums in another
        order than a written-out dot product). ``r``: the rows of R as floats."""
        w = self._w_arm
        al = self._alpha
        if al is None or al[0] != alpha:
            a = self.arm
            ca, sa = math.cos(alpha), math.sin(alpha)
            al = self._alpha = (alpha, ca, sa, -sa * a.cog_m, a.joint_offset_m + ca * a.cog_m)
        _, ca, sa, ry, rz = al
        # D force -m_E g e3 (W); in B it is -m_E g R^T e3 = -m_E g (R[2, 0], R[2, 1], R[2, 2]).
        r0, r1, r2 = r
        gx, gy, gz = -w * r2[0], -w * r2[1], -w * r2[2]
        # r_B x f_B with r_B = (0, ry, rz), subtracted from the torque estimate
        t0, t1, t2 = tb0 - (ry * gz - rz * gy), tb1 - rz * gx, tb2 - -ry * gx
        f0, f1, f2 = rf0, rf1, rf2 + w
        if self._cal_end_us is not None:
            # R^T f as sequential 3-term sums (numpy's product of the transposed view may sum
            # in another order, by the CPU's BLAS kernel: tested to rounding)
            self._cal_f += np.array(
                [
                    r0[0] * f0 + r1[0] * f1 + r2[0] * f2,
                    r0[1] * f0 + r1[1] * f1 + r2[1] * f2,
                    r0[2] * f0 + r1[2] * f1 + r2[2] * f2,
                ]
            )
            self._cal_t += np.array([t0, t1, t2])
            self._cal_n += 1
            if t_us >= self._cal_end_us:
                self.bias_f_b = self._cal_f / self._cal_n
                self.bias_t_b = self._cal_t / self._cal_n
                self._cal_end_us = None
                self.calibrated = True
        if self.calibrated:
            b0, b1, b2 = R.dot(self.bias_f_b).tolist()
            f0, f1, f2 = f0 - b0, f1 - b1, f2 - b2
            bt = self.bias_t_b
            t0, t1, t2 = t0 - float(bt[0]), t1 - float(bt[1]), t2 - float(bt[2])
        ff = f0 * f0 + f1 * f1 + f2 * f2
        if not math.isfinite(ff):
            raise ObserverDivergedError(
                f"wrench estimate not finite at t = {t_us} us: force_w = {[f0, f1, f2]}"
            )
        # Beyond any physical value for several samples in a row (a collision of the airframe
        # itself resolves within one plant tick and shows as a single huge sample).
        self._over = self._over + 1 if ff > DIVERGED_FORCE_N**2 else 0
        if self._over >= DIVERGED_SAMPLES:
            raise ObserverDivergedError(
                f"wrench estimate beyond {DIVERGED_FORCE_N:g} N for {DIVERGED_SAMPLES} samples "
                f"at t = {t_us} us: force_w = {[f0, f1, f2]}"
            )
        fb0 = r0[0] * f0 + r1[0] * f1 + r2[0] * f2
        fb1 = r0[1] * f0 + r1[1] * f1 + r2[1] * f2
        fb2 = r0[2] * f0 + r1[2] * f1 + r2[2] * f2
        # -(R_x(alpha)^T f_B): the force the tool exerts, in E.
        return WrenchEstimate(
            t_us,
            (f0, f1, f2),
            (t0, t1, t2),
            (-fb0, -(ca * fb1 + sa * fb2), -(-sa * fb1 + ca * fb2)),
            (rf0, rf1, rf2),
        )


class _SteadyGain:
    """Fixed-gain form of a converged filter: x = F x + B u; x += K (z - H x).

    With constant F, Q, H, R (a constant control period) the filter's covariance converges to
    its steady state within a few seconds, after which filterpy's full update only recomputes
    the same P and K. Once P has stopped changing (relative change below ``rtol`` for ``n``
    consecutive samples) the observer uses the converged K; any change of the sample period
    returns to the full filterpy update. The two agree to round-off (tested).

    ``step_floats`` is ``step`` written out for this module's models (F = I plus a diagonal
    upper-right block, B a diagonal upper block, H picking states): every product with an
    exact 0 or 1 is the same in any order, so only K (z - H x) stays numpy's product (the
    same bits as ``step``, tested). ``fast`` says the models have that form.
    """

    __slots__ = (
        "B",
        "F",
        "H",
        "K",
        "P_prev",
        "_pairs",
        "_x_floats",
        "_x_obj",
        "active",
        "bo",
        "count",
        "fast",
        "fo",
        "n",
        "rtol",
        "sel",
    )

    def __init__(self, n: int = 25, rtol: float = 1e-10) -> None:
        self.n = n
        self.rtol = rtol
        self.count = 0
        self.P_prev: Mat | None = None
        self.active = False
        self.fast = False
        self.fo: list[float] = []
        self.bo: list[float] = []
        self.sel: list[int] = []
        self._pairs: list[tuple[int, int]] = []
        self._x_obj: Mat | None = None
        self._x_floats: list[float] = []
        self.F = self.B = self.H = self.K = np.zeros((0, 0))

    def watch(self, kf: KalmanFilter) -> None:
        P = kf.P
        # ndarray methods: np.max's Python wrapper costs more than the 6x6 reduction
        if self.P_prev is not None and abs(P - self.P_prev).max() <= self.rtol * abs(P).max():
            self.count += 1
        else:
            self.count = 0
        self.P_prev = P.copy()
        if self.count >= self.n:
            self.F, self.B, self.H, self.K = kf.F, kf.B, kf.H, kf.K.copy()
            self.active = True
            self._structure()

    def _structure(self) -> None:
        F, B, H = self.F, self.B, self.H
        nx = F.shape[0]
        half = nx // 2
        self.fast = False
        if nx != 2 * half or B.shape != (nx, half) or H.shape[1] != nx:
            return
        self.fo = [float(F[i, half + i]) for i in range(half)]
        self.bo = [float(B[i, i]) for i in range(half)]
        self.sel = [int(np.argmax(H[i])) for i in range(H.shape[0])]
        self._pairs = list(enumerate(self.sel))
        F_exp = np.eye(nx)
        F_exp[:half, half:] = np.diag(self.fo)
        B_exp = np.zeros((nx, half))
        B_exp[:half, :] = np.diag(self.bo)
        H_exp = np.zeros(H.shape)
        H_exp[np.arange(H.shape[0]), self.sel] = 1.0
        self.fast = bool(
            half == 3
            and np.array_equal(F, F_exp)
            and np.array_equal(B, B_exp)
            and np.array_equal(H, H_exp)
        )

    def reset(self) -> None:
        self.active = False
        self.fast = False
        self.count = 0
        self.P_prev = None

    def step(self, kf: KalmanFilter, u: Mat, z: Mat) -> None:
        x = self.F @ kf.x + self.B @ u
        kf.x = x + self.K @ (z - self.H @ x)

    def step_floats(self, kf: KalmanFilter, u: Sequence[float], z: Sequence[float]) -> list[float]:
        """``step`` with u, z as floats; sets kf.x and returns it as floats."""
        x = kf.x
        if x is self._x_obj:
            x0, x1, x2, x3, x4, x5 = self._x_floats
        else:
            x0, x1, x2, x3, x4, x5 = x.ravel().tolist()
        f0, f1, f2 = self.fo
        b0, b1, b2 = self.bo
        # F x + B u (the lower rows of B u are exact zeros)
        p = [
            (x0 + f0 * x3) + b0 * u[0],
            (x1 + f1 * x4) + b1 * u[1],
            (x2 + f2 * x5) + b2 * u[2],
            x3 + 0.0,
            x4 + 0.0,
            x5 + 0.0,
        ]
        # K.dot of the 1-D residual: the product K @ y of the (n, 1) column (the same BLAS
        # product and bits, tested), without the column's overhead
        y = np.array([z[i] - p[j] for i, j in self._pairs])
        k0, k1, k2, k3, k4, k5 = self.K.dot(y).tolist()
        xn = [p[0] + k0, p[1] + k1, p[2] + k2, p[3] + k3, p[4] + k4, p[5] + k5]
        self._x_obj = kf.x = np.array(xn).reshape(6, 1)
        self._x_floats = xn
        return xn


class _Observer:
    """What both observers share: the input conversion (``_Inputs``) and its hover calibration."""

    io: _Inputs

    def start_calibration(self, t_us: int) -> None:
        self.io.start_calibration(t_us)

    @property
    def calibrating(self) -> bool:
        return self.io.calibrating

    @property
    def calibrated(self) -> bool:
        return self.io.calibrated

    @property
    def calibration_force_n(self) -> float:
        """The size of the force the hover calibration found in free air (N, 0 before it)."""
        return float(np.linalg.norm(self.io.bias_f_b))

    def update(
        self,
        t_us: int,
        accel_frd: Vec,
        gyro_frd: Vec,
        vel_ned: Vec,
        q_ned_frd: Vec,
        motor_cmds: Vec | None = None,
        thrust_n: float | None = None,
        joint_rad: float = 0.0,
        rotor_wrench: tuple[float, Vec] | None = None,
        body_inputs: BodyInputs | None = None,
    ) -> WrenchEstimate:
        """One sample. Known input: ``rotor_wrench`` (T N, tau_B N m) when given, else the
        motor commands through the rotor model, else the commanded collective thrust.
        ``body_inputs``: ``body_inputs_from_wire`` of the same telemetry, if the caller has it."""
        io = self.io
        dt = io.dt(t_us)
        smp = io.sample(
            accel_frd,
            gyro_frd,
            vel_ned,
            q_ned_frd,
            motor_cmds,
            thrust_n,
            dt,
            rotor_wrench,
            body_inputs,
        )
        return self._update(t_us, dt, smp, joint_rad)

    def update_sample(self, t_us: int, smp: Sample, joint_rad: float = 0.0) -> WrenchEstimate:
        """``update`` on a ``Sample`` (the node's hot path: one conversion for both)."""
        return self._update(t_us, self.io.dt(t_us), smp, joint_rad)

    def _update(self, t_us: int, dt: float, smp: Sample, joint_rad: float) -> WrenchEstimate:
        raise NotImplementedError


class KalmanWrenchObserver(_Observer):
    """The Kalman wrench observer on filterpy (two filters: translational W, rotational B).

    ``steady_state_gain`` (default on) switches each filter to its converged gain once the
    covariance has settled (see ``_SteadyGain``); off, every sample runs filterpy's full
    predict / update. ``stationary_start`` (default on): the covariances start, at the first
    filter step, from their converged value for that sample period
    (``steady_posterior_covariance``); off, from the first measurement's noise (R).
    """

    def __init__(
        self, scenario: Scenario, steady_state_gain: bool = True, stationary_start: bool = True
    ) -> None:
        self.io = _Inputs(scenario)
        self.steady_state_gain = steady_state_gain
        self.stationary_start = stationary_start
        self._ss_t = _SteadyGain()
        self._ss_r = _SteadyGain()
        ob = scenario.companion.observer
        self.cfg = ob
        self.kf_t = KalmanFilter(dim_x=6, dim_z=6, dim_u=3)
        self.kf_r = KalmanFilter(dim_x=6, dim_z=3, dim_u=3)
        self.kf_t.H, self.kf_t.R = translational_measurement(self.io.m, ob.r_accel, ob.r_velocity)
        self.kf_r.H, self.kf_r.R = rotational_measurement(ob.r_gyro)
        self._dt_cached: float | None = None
        self._stationary_pending = False  # set on the first sample: see _set_dt
        # The known inputs of the next prediction (ZOH), as floats.
        self._ut: list[float] = [0.0, 0.0, 0.0]
        self._ur: list[float] = [0.0, 0.0, 0.0]
        self.started = False

    @property
    def _u_t(self) -> Mat:
        """u of the translational filter as filterpy takes it, a (3, 1) column."""
        return np.array(self._ut).reshape(3, 1)

    @property
    def _u_r(self) -> Mat:
        return np.array(self._ur).reshape(3, 1)

    def _set_dt(self, dt: float) -> None:
        if dt == self._dt_cached:
            return
        self._ss_t.reset()
        self._ss_r.reset()
        c = self.cfg
        self.kf_t.F, self.kf_t.B, self.kf_t.Q = translational_model(
            dt, self.io.m, c.q_velocity, c.q_force
        )
        self.kf_r.F, self.kf_r.B, self.kf_r.Q = rotational_model(
            dt, self.io.J, c.q_rate, c.q_torque
        )
        self._dt_cached = dt
        if self._stationary_pending:
            # The first filter step: start both covariances at their converged value for this
            # sample period, so the gain is the steady one from the start (and _SteadyGain
            # engages after its n samples). Started at R instead, the velocity block takes
            # seconds of sim time to converge, all of it on filterpy's full predict / update,
            # several times the fixed-gain step's cost (tools/bench_companion.py).
            self._stationary_pending = False
            for kf in (self.kf_t, self.kf_r):
                P = steady_posterior_covariance(kf.F, kf.H, kf.Q, kf.R)
                if P is not None:
                    kf.P = P

    def _filter(
        self, kf: KalmanFilter, ss: _SteadyGain, u: list[float], z: Sequence[float]
    ) -> list[float]:
        """One predict / update of one filter; returns x as floats."""
        if ss.active:
            if ss.fast:
                return ss.step_floats(kf, u, z)
            ss.step(kf, np.array(u).reshape(3, 1), np.array(z).reshape(-1, 1))
        else:
            kf.predict(u=np.array(u).reshape(3, 1))
            kf.update(np.array(z).reshape(-1, 1))
            if self.steady_state_gain:
                ss.watch(kf)
        x: list[float] = kf.x.ravel().tolist()
        return x

    def _update(self, t_us: int, dt: float, smp: Sample, joint_rad: float) -> WrenchEstimate:
        io = self.io
        f_raw = smp.f_raw if smp.m == io.m else smp.force_for(io.m)
        v0, v1, v2 = smp.v
        w0, w1, w2 = smp.w
        if not self.started:
            # Start on the first sample: velocity and force as measured, the covariances those
            # measurements have (R); the first filter step (_set_dt) puts the converged ones.
            self.kf_t.x = np.array([v0, v1, v2, *f_raw]).reshape(6, 1)
            self.kf_t.P = np.diag([self.cfg.r_velocity] * 3 + [io.m**2 * self.cfg.r_accel] * 3)
            self.kf_r.x = np.array([w0, w1, w2, 0.0, 0.0, 0.0]).reshape(6, 1)
            self.kf_r.P = np.diag([self.cfg.r_gyro] * 3 + [1.0] * 3)
            self.started = True
            self._stationary_pending = self.stationary_start
            xt = self.kf_t.x.ravel().tolist()
            xr = self.kf_r.x.ravel().tolist()
        elif dt > 0.0:
            self._set_dt(dt)
            # Zero-order hold: the inputs of the previous sample drive the prediction.
            xt = self._filter(self.kf_t, self._ss_t, self._ut, [*f_raw, v0, v1, v2])
            xr = self._filter(self.kf_r, self._ss_r, self._ur, smp.w)
        else:
            xt = self.kf_t.x.ravel().tolist()
            xr = self.kf_r.x.ravel().tolist()
        # translational_input and rotational_input written out in floats (element-wise only:
        # the same operations, so the same bits).
        c = smp.T / io.m
        r = smp.r
        self._ut = [r[0][2] * c, r[1][2] * c, r[2][2] * c - io.g]
        J0, J1, J2 = io.J_floats
        l0, l1, l2 = J0 * w0, J1 * w1, J2 * w2
        ta0, ta1, ta2 = smp.tau
        self._ur = [ta0 - (w1 * l2 - w2 * l1), ta1 - (w2 * l0 - w0 * l2), ta2 - (w0 * l1 - w1 * l0)]
        return io.finish_floats(t_us, xt[3], xt[4], xt[5], xr[3], xr[4], xr[5], smp.R, r, joint_rad)


class HybridWrenchObserver(_Observer):
    """Tomic's hybrid observer (force from acceleration, torque from momentum).

    The state is kept as floats (``state`` builds the ``HybridState`` of arrays on demand)."""

    def __init__(self, scenario: Scenario) -> None:
        self.io = _Inputs(scenario)
        ob = scenario.companion.observer
        self.k_force = ob.force_gain
        self.k_torque = ob.torque_gain
        self._s: tuple[list[float], list[float], list[float]] | None = None
        self._tau_prev: F3 = (0.0, 0.0, 0.0)
        self._T_prev = 0.0
        self._gain_dt: float | None = None
        self._gain = 0.0

    @property
    def state(self) -> HybridState | None:
        if self._s is None:
            return None
        f, e, t = self._s
        return HybridState(np.array(f), np.array(e), np.array(t))

    @state.setter
    def state(self, s: HybridState | None) -> None:
        if s is None:
            self._s = None
            return
        self._s = (
            np.asarray(s.force_w, dtype=float).tolist(),
            np.asarray(s.e_l_b, dtype=float).tolist(),
            np.asarray(s.torque_b, dtype=float).tolist(),
        )

    def _step(self, smp: Sample, f_raw: list[float], dt: float) -> None:
        """``hybrid_step`` with the previous rotor torque: the same operations in the same
        order (tested bit for bit), in floats, and the force gain 1 - exp(-K_F dt) cached for
        the (constant) control period."""
        assert self._s is not None
        fp, ep, tp_hat = self._s
        if dt != self._gain_dt:
            self._gain_dt = dt
            self._gain = 1.0 - math.exp(-self.k_force * dt)
        a = self._gain
        f0, f1, f2 = f_raw
        p0, p1, p2 = fp
        force_w = [p0 + a * (f0 - p0), p1 + a * (f1 - p1), p2 + a * (f2 - p2)]
        J0, J1, J2 = self.io.J_floats
        w0, w1, w2 = smp.w
        l0, l1, l2 = J0 * w0, J1 * w1, J2 * w2
        u0, u1, u2 = self._tau_prev
        t0, t1, t2 = tp_hat
        e0, e1, e2 = ep
        # e_L += dt (L x omega + tau_rotors + tau_hat); tau_hat = K_T (L - e_L)
        e0 = e0 + dt * (((l1 * w2 - l2 * w1) + u0) + t0)
        e1 = e1 + dt * (((l2 * w0 - l0 * w2) + u1) + t1)
        e2 = e2 + dt * (((l0 * w1 - l1 * w0) + u2) + t2)
        k = self.k_torque
        self._s = (force_w, [e0, e1, e2], [k * (l0 - e0), k * (l1 - e1), k * (l2 - e2)])

    def _update(self, t_us: int, dt: float, smp: Sample, joint_rad: float) -> WrenchEstimate:
        io = self.io
        f_raw = smp.f_raw if smp.m == io.m else smp.force_for(io.m)
        if self._s is None:
            # hybrid_init: F = f_raw, e_L = L (no torque yet)
            J0, J1, J2 = io.J_floats
            w0, w1, w2 = smp.w
            self._s = (list(f_raw), [J0 * w0, J1 * w1, J2 * w2], [0.0, 0.0, 0.0])
        elif dt > 0.0:
            # The momentum integral uses the previous sample's rotor torque (ZOH, as the Kalman).
            self._step(smp, f_raw, dt)
        self._tau_prev = smp.tau
        f, _e, t = self._s
        return io.finish_floats(t_us, f[0], f[1], f[2], t[0], t[1], t[2], smp.R, smp.r, joint_rad)
