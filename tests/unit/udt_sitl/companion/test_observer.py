"""Wrench observers on synthetic signals (PHYSICS.md "Interaction force estimation").

Signals are generated with the observers' own body-mass model (m_B a_imu = T e3 + R^T F) so
the tests isolate the estimator; the static-equilibrium test instead feeds the accelerometer a
real vehicle would read at rest in contact, which checks D and the E-frame transform against
the paper's force model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from firmware_interface.frames import quat_w_b_to_ned_frd, rot_to_quat
from firmware_interface.scenario import load_case
from udt_sitl.companion import model
from udt_sitl.companion.observer import (
    HybridWrenchObserver,
    KalmanWrenchObserver,
    ObserverDivergedError,
    accel_force_w,
    arm_gravity_wrench,
    contact_wrench,
    force_in_e,
    kalman_predict,
    kalman_update,
    rot_x,
    rotational_input,
    rotational_measurement,
    rotational_model,
    steady_posterior_covariance,
    translational_input,
    translational_measurement,
    translational_model,
)

FLIP = np.array([1.0, -1.0, -1.0])
SC = load_case(3)
M_B = SC.vehicle.mass_body_kg
M_E = SC.arm.mass_kg
G = SC.world.gravity_m_s2
DT = 0.02  # the companion's control period (50 Hz), one HIGHRES_IMU per step
IMU_RATE = SC.sensors.imu_rate_hz
# PROTOCOLS.md sec. 1 noise densities, sampled at the IMU rate (sigma = density * sqrt(rate)).
SIG_ACC = SC.sensors.accel_noise_density * math.sqrt(IMU_RATE)
SIG_GYR = SC.sensors.gyro_noise_density * math.sqrt(IMU_RATE)
SIG_VEL = SC.sensors.gps_vel_noise_m_s


def synth(
    n: int,
    force_w_of_k,
    rng: np.random.Generator,
    R_W_B: np.ndarray,
    thrust_n: float,
    noise: bool = True,
    accel_bias_b: np.ndarray | None = None,
    torque_b_of_k=None,
):
    """Yield (t_us, accel_frd, gyro_frd, vel_ned, q_ned_frd) of the body-mass model."""
    v = np.zeros(3)
    w = np.zeros(3)
    J = np.asarray(SC.vehicle.inertia_kgm2)
    q = quat_w_b_to_ned_frd(rot_to_quat(R_W_B))
    bias = np.zeros(3) if accel_bias_b is None else accel_bias_b
    for k in range(n):
        F = force_w_of_k(k)
        tau = np.zeros(3) if torque_b_of_k is None else torque_b_of_k(k)
        a_b = (thrust_n * np.array([0, 0, 1.0]) + R_W_B.T @ F) / M_B + bias
        if noise:
            a_b = a_b + rng.normal(0.0, SIG_ACC, 3)
        gyr = w + (rng.normal(0.0, SIG_GYR, 3) if noise else 0.0)
        vel = v + (rng.normal(0.0, SIG_VEL, 3) if noise else 0.0)
        yield k * 20_000, a_b * FLIP, gyr * FLIP, vel * FLIP, q
        acc_w = (thrust_n * R_W_B[:, 2] + F) / M_B - G * np.array([0, 0, 1.0])
        v = v + DT * acc_w
        w = w + DT * (tau - np.cross(w, J * w)) / J


def hover_thrust() -> float:
    # Thrust that holds the body-mass model still against its own weight with D present.
    return M_B * G + M_E * G


def test_kalman_step_settles_and_rises_fast() -> None:
    # Fixture: level hover, the arm at alpha = -50 deg, a 2 N pushing force appearing at 1 s.
    rng = np.random.default_rng(7)
    alpha = math.radians(-50.0)
    R = np.eye(3)
    n_e = R @ rot_x(alpha) @ np.array([0.0, 0.0, 1.0])
    D, _ = arm_gravity_wrench(R, alpha, M_E, SC.arm.cog_m, SC.arm.joint_offset_m, G)
    k_step = 50

    def F(k: int) -> np.ndarray:
        return D + (-2.0 * n_e if k >= k_step else 0.0)

    obs = KalmanWrenchObserver(SC)
    f = []
    for t, a, g, v, q in synth(200, F, rng, R, hover_thrust()):
        f.append(obs.update(t, a, g, v, q, thrust_n=hover_thrust(), joint_rad=alpha).f_e_n)
    f = np.array(f)
    # Before contact the estimate is the IMU noise on m_B a (sigma ~ 0.02 N): no false contact
    # at the 0.3 N threshold.
    assert np.max(np.abs(f[5:k_step])) < 0.1
    # 63 % of the step within 0.3 s (brief / issue 5).
    rise = np.argmax(f[k_step:] >= 0.63 * 2.0) * DT
    assert f[k_step:].max() >= 1.26 and rise <= 0.3
    # Settled: the mean of the last 2 s within 0.02 N of 2 N (issue 5), the spread is the
    # accelerometer noise through m_B (about 0.02 N 1-sigma), well below the 0.1 N RMS goal.
    tail = f[-100:]
    assert abs(tail.mean() - 2.0) <= 0.02
    assert tail.std() < 0.05


def test_calibration_removes_body_bias() -> None:
    # An accelerometer bias (0.15 m/s^2, within the 0.196 turn-on bound) and a 3 % thrust-curve
    # error would show as a ~0.3 N force; the hover calibration removes them.
    rng = np.random.default_rng(3)
    alpha = math.radians(-50.0)
    R = rot_x(math.radians(-4.0))
    n_e = R @ rot_x(alpha) @ np.array([0.0, 0.0, 1.0])
    D, _ = arm_gravity_wrench(R, alpha, M_E, SC.arm.cog_m, SC.arm.joint_offset_m, G)
    bias = np.array([0.05, -0.15, 0.1])
    k_step = 200

    def F(k: int) -> np.ndarray:
        return D + (-2.0 * n_e if k >= k_step else 0.0)

    obs = KalmanWrenchObserver(SC)
    hyb = HybridWrenchObserver(SC)
    fk, fh = [], []
    T_true = hover_thrust()
    for t, a, g, v, q in synth(400, F, rng, R, T_true, accel_bias_b=bias):
        if t == 1_000_000:
            obs.start_calibration(t)
            hyb.start_calibration(t)
        fk.append(obs.update(t, a, g, v, q, thrust_n=1.03 * T_true, joint_rad=alpha).f_e_n)
        fh.append(hyb.update(t, a, g, v, q, thrust_n=1.03 * T_true, joint_rad=alpha).f_e_n)
    assert obs.calibrated and hyb.calibrated
    fk_a, fh_a = np.array(fk), np.array(fh)
    # Without calibration the bias would be > 0.1 N: check it was really there.
    assert abs(np.mean(fk_a[20:45])) > 0.1
    # After calibration, hover reads 0 and contact reads 2 N (same 0.02 N settle bound, plus the
    # calibration's own averaging error sigma/sqrt(100) ~ 0.002 N).
    assert abs(np.mean(fk_a[160:200])) < 0.02
    assert abs(np.mean(fk_a[-100:]) - 2.0) <= 0.02
    # Both forms agree in steady state (same inputs, both unbiased).
    assert abs(np.mean(fh_a[-100:]) - np.mean(fk_a[-100:])) < 0.02


def test_hybrid_force_is_first_order_lag() -> None:
    # Noise-free: F_k = f (1 - exp(-K t_k)) exactly (ZOH discretisation of dF/dt = K (f - F)).
    rng = np.random.default_rng(0)
    R = rot_x(math.radians(10.0))
    D, _ = arm_gravity_wrench(R, 0.0, M_E, SC.arm.cog_m, SC.arm.joint_offset_m, G)
    step = np.array([0.3, -1.0, 1.5])

    def F(k: int) -> np.ndarray:
        return D + (step if k >= 1 else 0.0)

    obs = HybridWrenchObserver(SC)
    K = SC.companion.observer.force_gain
    out = []
    for t, a, g, v, q in synth(60, F, rng, R, hover_thrust(), noise=False):
        out.append(obs.update(t, a, g, v, q, thrust_n=hover_thrust()).force_w)
    # The step is seen from sample 1 on; the lag starts from F = 0 at sample 0.
    k = np.arange(60)
    expected = np.outer(np.where(k >= 1, 1.0 - np.exp(-K * DT * (k - 1) - K * DT), 0.0), step)
    # Float round-off only: the lag is computed in closed form per step.
    assert_allclose(np.array(out), expected, atol=1e-9)
    # Bandwidth K: 63 % of the step reached at t = 1/K after the step.
    k63 = 1 + int(np.ceil(1.0 / (K * DT))) - 1
    assert np.all(np.abs(out[k63]) >= 0.63 * np.abs(step) - 1e-9)


def test_hybrid_torque_follows_momentum_lag() -> None:
    rng = np.random.default_rng(0)
    R = np.eye(3)
    # About one principal axis, so the gyroscopic term omega x J omega stays exactly zero.
    tau = np.array([0.02, 0.0, 0.0])
    obs = HybridWrenchObserver(SC)
    out = []
    for t, a, g, v, q in synth(
        80, lambda k: np.zeros(3), rng, R, M_B * G, noise=False, torque_b_of_k=lambda k: tau
    ):
        out.append(obs.update(t, a, g, v, q, thrust_n=M_B * G).torque_b)
    K = SC.companion.observer.torque_gain
    # The D torque of the arm at alpha = 0 is zero (link straight up); the estimate is
    # tau (1 - (1 - K dt)^k) for the forward-Euler momentum integral, i.e. a first-order lag
    # with bandwidth K up to the discretisation (K dt = 0.16).
    k = np.arange(80)
    expected = np.outer(1.0 - (1.0 - K * DT) ** k, tau)
    # Float round-off only (the generator and the observer integrate the same Euler step).
    assert_allclose(np.array(out), expected, atol=1e-12)
    assert_allclose(out[-1], tau, rtol=1e-5)


def test_pure_and_class_kalman_agree() -> None:
    # The filterpy class and the pure functions run the same numbers: agree to 1e-12.
    rng = np.random.default_rng(11)
    R = rot_x(math.radians(-8.0))
    T = hover_thrust()
    ob = SC.companion.observer
    J = np.asarray(SC.vehicle.inertia_kgm2)
    obs = KalmanWrenchObserver(SC)
    Ft, Bt, Qt = translational_model(DT, M_B, ob.q_velocity, ob.q_force)
    Ht, Rt = translational_measurement(M_B, ob.r_accel, ob.r_velocity)
    Fr, Br, Qr = rotational_model(DT, J, ob.q_rate, ob.q_torque)
    Hr, Rr = rotational_measurement(ob.r_gyro)
    xt = Pt = xr = Pr = None
    first_step = True
    ut = ur = np.zeros(3)
    tau_rot = np.zeros(3)
    for t, a, g, v, q in synth(100, lambda k: np.array([0.0, 1.0, -0.8]) * (k > 30), rng, R, T):
        est = obs.update(t, a, g, v, q, thrust_n=T)
        a_b, w_b, v_w = a * FLIP, g * FLIP, v * FLIP
        z_f = accel_force_w(a_b, T, R, M_B)
        if xt is None:
            xt = np.concatenate([v_w, z_f])
            Pt = np.diag([ob.r_velocity] * 3 + [M_B**2 * ob.r_accel] * 3)
            xr = np.concatenate([w_b, np.zeros(3)])
            Pr = np.diag([ob.r_gyro] * 3 + [1.0] * 3)
        else:
            if first_step:
                # the stationary start: the converged covariances at the first filter step
                Pt = steady_posterior_covariance(Ft, Ht, Qt, Rt)
                Pr = steady_posterior_covariance(Fr, Hr, Qr, Rr)
                first_step = False
            xt, Pt = kalman_predict(xt, Pt, Ft, Qt, Bt, ut)
            xt, Pt = kalman_update(xt, Pt, np.concatenate([z_f, v_w]), Ht, Rt)
            xr, Pr = kalman_predict(xr, Pr, Fr, Qr, Br, ur)
            xr, Pr = kalman_update(xr, Pr, w_b, Hr, Rr)
        ut = translational_input(T, R, M_B, G)
        ur = rotational_input(tau_rot, w_b, J)
        assert_allclose(est.raw_force_w, xt[3:6], rtol=0, atol=1e-12)
        assert_allclose(obs.kf_t.P, Pt, rtol=0, atol=1e-12)
        assert_allclose(obs.kf_r.x[:, 0], xr, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("beta_deg", "roll_deg"),
    [(-60.0, -10.0), (-30.0, -5.0), (-90.0, -20.0), (60.0, 10.0), (30.0, 12.0), (90.0, 15.0)],
)
def test_static_contact_reads_model_force(beta_deg: float, roll_deg: float) -> None:
    # A vehicle at rest in contact in the paper's pose: the accelerometer reads R^T g e3, the
    # rotors give the model's T_sum. The estimate (D removed, in E) must be the model's f_E,
    # with both signs of beta / phi / alpha.
    beta, phi = math.radians(beta_deg), math.radians(roll_deg)
    pose = model.pose_for_roll(beta, phi, (M_B + M_E) * G)
    alpha = float(pose.alpha)
    R = rot_x(phi)
    a_b = R.T @ np.array([0.0, 0.0, G])
    q = quat_w_b_to_ned_frd(rot_to_quat(R))
    for cls in (KalmanWrenchObserver, HybridWrenchObserver):
        obs = cls(SC)
        for k in range(200):
            est = obs.update(
                k * 20_000,
                a_b * FLIP,
                np.zeros(3),
                np.zeros(3),
                q,
                thrust_n=float(pose.thrust_n),
                joint_rad=alpha,
            )
        # Noise-free: only filter convergence error remains (1e-6 N is far below any use).
        assert_allclose(est.f_e_n, float(pose.force_n), atol=1e-6)
        # The pushing force is along Z_E only: no tangential component (Task 1, tool normal).
        assert_allclose(est.force_e[:2], 0.0, atol=1e-6)
        # In W the surface pushes the vehicle back along -n, n = R_x(beta) e3.
        n = rot_x(beta) @ np.array([0.0, 0.0, 1.0])
        assert_allclose(est.force_w, -float(pose.force_n) * n, atol=1e-6)


@pytest.mark.parametrize("alpha_deg", [-75.0, -50.0, 0.0, 30.0, 70.0])
@pytest.mark.parametrize("roll_deg", [-15.0, 0.0, 12.0])
def test_arm_gravity_torque_is_paper_D(alpha_deg: float, roll_deg: float) -> None:
    # D = [0, 0, -m_E g, -m_E g l_GE, 0, 0]: l_GE is the horizontal (y) lever of the link's
    # centre of gravity from the body CoG, computed here by hand from the geometry.
    a, p = math.radians(alpha_deg), math.radians(roll_deg)
    jo, cg = SC.arm.joint_offset_m, SC.arm.cog_m
    # Joint at R_x(phi) (jo e3); link CoG along R_x(phi + alpha) e3: y of R_x(t) e3 is -sin t.
    l_ge = -jo * math.sin(p) - cg * math.sin(p + a)
    R = rot_x(p)
    f_w, t_b = arm_gravity_wrench(R, a, M_E, cg, jo, G)
    assert_allclose(f_w, [0.0, 0.0, -M_E * G], atol=1e-15)
    t_w = R @ t_b
    assert_allclose(t_w, [-M_E * G * l_ge, 0.0, 0.0], atol=1e-12)


def test_force_in_e_sign() -> None:
    # Tool along Z_E pushing up into a ceiling: the ceiling pushes the vehicle down (-z),
    # f_E = +3 N. With alpha = 90 deg Z_E is -y_W: a push along +y_W on the vehicle is f_E = 3.
    assert_allclose(force_in_e(np.array([0, 0, -3.0]), np.eye(3), 0.0), [0, 0, 3.0], atol=1e-12)
    assert_allclose(
        force_in_e(np.array([0, 3.0, 0]), np.eye(3), math.pi / 2), [0, 0, 3.0], atol=1e-12
    )


def test_divergence_raises() -> None:
    obs = KalmanWrenchObserver(SC)
    with pytest.raises(ObserverDivergedError):
        obs.update(
            0,
            np.array([0, 0, np.nan]),
            np.zeros(3),
            np.zeros(3),
            np.array([1.0, 0, 0, 0]),
            thrust_n=7.0,
        )


def test_steady_state_gain_matches_full_filter() -> None:
    # The fixed-gain shortcut after covariance convergence gives the full filterpy result to
    # round-off, and it really engages (not a vacuous comparison).
    rng = np.random.default_rng(5)
    fast, full = KalmanWrenchObserver(SC), KalmanWrenchObserver(SC, steady_state_gain=False)
    R = rot_x(math.radians(-6.0))
    T = hover_thrust()
    for t, a, g, v, q in synth(1000, lambda k: np.array([0.0, 0.5, -0.3]) * (k > 600), rng, R, T):
        ea = fast.update(t, a, g, v, q, thrust_n=T, joint_rad=-0.8)
        eb = full.update(t, a, g, v, q, thrust_n=T, joint_rad=-0.8)
        # Round-off of a handful of 6x6 products on ~10 N values.
        assert_allclose(ea.force_w, eb.force_w, rtol=0, atol=1e-12)
        assert_allclose(ea.torque_b, eb.torque_b, rtol=0, atol=1e-12)
    assert fast._ss_t.active and fast._ss_r.active
    assert not full._ss_t.active


def test_finish_matches_pure_functions() -> None:
    # The float fast path of D / bias / E equals contact_wrench + force_in_e.
    rng = np.random.default_rng(9)
    obs = KalmanWrenchObserver(SC)
    io = obs.io
    io.bias_f_b = np.array([0.01, -0.02, 0.05])
    io.bias_t_b = np.array([0.001, 0.002, -0.003])
    io.calibrated = True
    a = SC.arm
    for _ in range(20):
        R = quat_to_R(rng.normal(size=4))
        alpha = rng.uniform(-1.4, 1.4)
        f_w, t_b = rng.normal(size=3), rng.normal(size=3) * 0.1
        est = io.finish(0, f_w, t_b, R, alpha)
        d_f, d_t = arm_gravity_wrench(R, alpha, a.mass_kg, a.cog_m, a.joint_offset_m, G)
        f, t = contact_wrench(f_w, t_b, R, d_f, d_t, io.bias_f_b, io.bias_t_b)
        assert_allclose(est.force_w, f, atol=1e-14)
        assert_allclose(est.torque_b, t, atol=1e-14)
        assert_allclose(est.force_e, force_in_e(f, R, alpha), atol=1e-14)


def quat_to_R(q: np.ndarray) -> np.ndarray:
    from firmware_interface.frames import quat_to_rot

    return quat_to_rot(q / np.linalg.norm(q))


def _rounding_equal(got: object, ref: object, scale: float) -> None:
    # Where the reference is one of numpy's small products (R.T @ f, the 3-term dots of the
    # bias and E-frame steps) numpy hands it to OpenBLAS, whose kernel is chosen per CPU
    # (Haswell, SkylakeX, ...) and picks the summation order and FMA; the float forms sum in
    # sequence. They then agree to the rounding of a 3-term dot and a rotation: 16 eps of the
    # vector's size (|sum| <= sqrt(3) |f| per dot, each step rounding at most ~3 eps).
    assert_allclose(got, ref, rtol=0.0, atol=16.0 * np.finfo(float).eps * max(scale, 1e-300))


def test_float_forms_are_the_reference_forms_bit_for_bit() -> None:
    # The observers' hot paths are written out in floats (speed, issue 6); where the reference
    # forms are element-wise (hybrid_step, translational_input, rotational_input, the D step)
    # they must give the very bits, not merely close numbers. Where the reference is one of
    # numpy's BLAS products (bias, E frame) the order of the sum belongs to the CPU's BLAS
    # kernel: there they agree to rounding (_rounding_equal). A run on one machine is
    # deterministic either way (its summary is compared run against run).
    from udt_sitl.companion.observer import _Inputs, body_inputs_from_wire, hybrid_init, hybrid_step

    rng = np.random.default_rng(23)
    J = np.asarray(SC.vehicle.inertia_kgm2, dtype=float)
    ob = SC.companion.observer
    hyb = HybridWrenchObserver(SC)
    kal = KalmanWrenchObserver(SC)
    ref = None
    tau_prev = np.zeros(3)
    io_ref = _Inputs(SC)
    f_max = 0.0
    for k in range(300):
        t = 20_000 * (k + 1)
        a = rng.normal(0.0, 2.0, 3) + np.array([0.0, 0.0, -G])
        w = rng.normal(0.0, 0.5, 3)
        v = rng.normal(0.0, 0.3, 3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        T, tau = float(rng.uniform(5.0, 12.0)), rng.normal(0.0, 0.05, 3)
        alpha = float(rng.uniform(-1.0, 1.0))
        body = body_inputs_from_wire(a, g := w, v, q)
        a_b, w_b, v_w, R = body
        assert np.array_equal(a_b, a * FLIP) and np.array_equal(v_w, v * FLIP)
        assert np.array_equal(w_b, g * FLIP)
        if k == 100:
            hyb.start_calibration(t)
            io_ref.start_calibration(t)
        est = hyb.update(t, a, w, v, q, rotor_wrench=(T, tau), joint_rad=alpha, body_inputs=body)
        kal.update(t, a, w, v, q, rotor_wrench=(T, tau), joint_rad=alpha)
        if ref is None:
            ref = hybrid_init(a_b, w_b, R, T, M_B, J)
        else:
            ref = hybrid_step(
                ref, a_b, w_b, R, T, tau_prev, DT, M_B, J, ob.force_gain, ob.torque_gain
            )
        tau_prev = tau
        assert hyb.state is not None
        assert np.array_equal(hyb.state.force_w, ref.force_w)
        assert np.array_equal(hyb.state.e_l_b, ref.e_l_b)
        assert np.array_equal(hyb.state.torque_b, ref.torque_b)
        assert np.array_equal(kal._u_t[:, 0], translational_input(T, R, M_B, G))
        assert np.array_equal(kal._u_r[:, 0], rotational_input(tau, w_b, J))
        # finish(): D, bias and E frame against the array forms
        d_f, d_t = arm_gravity_wrench(
            R, alpha, SC.arm.mass_kg, SC.arm.cog_m, SC.arm.joint_offset_m, G
        )
        # the reference calibration runs on the reference numbers
        if io_ref.calibrating:
            f_cal = ref.force_w - d_f
            io_ref._cal_f += R.T @ f_cal
            io_ref._cal_t += ref.torque_b - d_t
            io_ref._cal_n += 1
            if io_ref._cal_end_us is not None and t >= io_ref._cal_end_us:
                io_ref.bias_f_b = io_ref._cal_f / io_ref._cal_n
                io_ref.bias_t_b = io_ref._cal_t / io_ref._cal_n
                io_ref._cal_end_us = None
        bias_f = io_ref.bias_f_b if hyb.io.calibrated else np.zeros(3)
        bias_t = io_ref.bias_t_b if hyb.io.calibrated else np.zeros(3)
        f_ref, t_ref = contact_wrench(ref.force_w, ref.torque_b, R, d_f, d_t, bias_f, bias_t)
        f_size = float(np.linalg.norm(ref.force_w - d_f))
        f_max = max(f_max, f_size)  # the bias is a mean of R^T f over the calibration
        if hyb.io.calibrated:
            _rounding_equal(hyb.io.bias_f_b, io_ref.bias_f_b, f_max)
            assert np.array_equal(hyb.io.bias_t_b, io_ref.bias_t_b)
            _rounding_equal(est.force_w, f_ref, 2.0 * f_max)
        else:
            assert np.array_equal(est.force_w, f_ref)
        assert np.array_equal(est.torque_b, t_ref)
        # the E frame as the array form of finish() computes it (R^T f, then R_x(alpha)^T)
        fb = R.T @ f_ref
        ca, sa = math.cos(alpha), math.sin(alpha)
        fe_ref = -np.array([fb[0], ca * fb[1] + sa * fb[2], -sa * fb[1] + ca * fb[2]])
        _rounding_equal(est.force_e, fe_ref, 2.0 * f_max)
        assert_allclose(est.force_e, force_in_e(f_ref, R, alpha), atol=1e-12)
    assert hyb.io.calibrated


def test_steady_gain_float_step_is_the_array_step_bit_for_bit() -> None:
    # _SteadyGain.step_floats (the hot path) against _SteadyGain.step (numpy's products) on
    # converged filters of both kinds: the very same bits, and the fast form really engages.
    from udt_sitl.companion.observer import _SteadyGain

    rng = np.random.default_rng(31)
    obs = KalmanWrenchObserver(SC, steady_state_gain=False)
    R = rot_x(math.radians(-4.0))
    T = hover_thrust()
    for t, a, g, v, q in synth(600, lambda k: np.zeros(3), rng, R, T):
        obs.update(t, a, g, v, q, thrust_n=T)
    for kf, nz in ((obs.kf_t, 6), (obs.kf_r, 3)):
        ss = _SteadyGain()
        ss.F, ss.B, ss.H, ss.K = kf.F, kf.B, kf.H, kf.K.copy()
        ss._structure()
        assert ss.fast
        x0 = kf.x.copy()
        for _ in range(50):
            u = rng.normal(size=3).tolist()
            z = rng.normal(0.0, 3.0, nz).tolist()
            kf.x = x0.copy()
            ss.step(kf, np.array(u).reshape(3, 1), np.array(z).reshape(nz, 1))
            ref = kf.x.copy()
            kf.x = x0.copy()
            out = ss.step_floats(kf, u, z)
            assert np.array_equal(kf.x, ref)
            assert out == ref[:, 0].tolist()
            x0 = ref


def test_sample_path_is_the_update_path_bit_for_bit() -> None:
    # The node's path (sample_from_wire + update_sample, one conversion for both observers)
    # gives the bits of update() with the wire arrays, both observers, through calibration.
    from udt_sitl.companion.observer import sample_from_wire

    rng = np.random.default_rng(37)
    pairs = [
        (KalmanWrenchObserver(SC), KalmanWrenchObserver(SC)),
        (HybridWrenchObserver(SC), HybridWrenchObserver(SC)),
    ]
    for k in range(700):
        t = 20_000 * (k + 1)
        a = rng.normal(0.0, 0.5, 3) + np.array([0.0, 0.0, -G])
        w, v = rng.normal(0.0, 0.2, 3), rng.normal(0.0, 0.2, 3)
        q = rng.normal(size=4) * 0.1 + np.array([1.0, 0.0, 0.0, 0.0])
        q /= np.linalg.norm(q)
        T, tau = float(rng.uniform(6.0, 10.0)), rng.normal(0.0, 0.02, 3)
        smp = sample_from_wire(a.tolist(), w.tolist(), v.tolist(), q.tolist(), T, tau, M_B)
        for ref_obs, fast_obs in pairs:
            if k == 200:
                ref_obs.start_calibration(t)
                fast_obs.start_calibration(t)
            e1 = ref_obs.update(t, a, w, v, q, rotor_wrench=(T, tau), joint_rad=-0.7)
            e2 = fast_obs.update_sample(t, smp, -0.7)
            for name in ("force_w", "torque_b", "force_e", "raw_force_w"):
                assert np.array_equal(getattr(e1, name), getattr(e2, name)), name
    assert pairs[0][1].calibrated and pairs[0][1]._ss_t.fast and pairs[0][1]._ss_r.fast


def test_stationary_start_is_a_fixed_point_and_changes_no_force() -> None:
    # The covariance the filters start from (at their first step) is the Riccati recursion's
    # fixed point: filterpy's predict + update leave it where it is (1e-12 relative: round-off
    # of 6x6 products), so the fixed gain engages after its 25 steady samples (not after the
    # ~366 the velocity block needs from R to 1e-10).
    ob = SC.companion.observer
    F, B, Q = translational_model(DT, M_B, ob.q_velocity, ob.q_force)
    H, Rm = translational_measurement(M_B, ob.r_accel, ob.r_velocity)
    P = steady_posterior_covariance(F, H, Q, Rm)
    assert P is not None
    # against the plain recursion (filterpy's predict + update as pure functions) run from R
    # for 1500 steps (~37 decades of its slowest mode): round-off. scipy's solve_discrete_are
    # is not the reference here: it starts OpenBLAS's spinning threads in the test process.
    Pp = Rm.copy()
    for _ in range(1500):
        _, Pp = kalman_predict(np.zeros(6), Pp, F, Q, B, np.zeros(3))
        _, Pp = kalman_update(np.zeros(6), Pp, np.zeros(6), H, Rm)
    assert_allclose(P, Pp, rtol=0, atol=1e-12 * float(np.abs(P).max()))
    _, P_pred = kalman_predict(np.zeros(6), P, F, Q, B, np.zeros(3))
    _, P_next = kalman_update(np.zeros(6), P_pred, np.zeros(6), H, Rm)
    assert_allclose(P_next, P, rtol=1e-12, atol=1e-12 * float(np.abs(P).max()))
    # No stabilizing solution (H sees nothing, F unstable): None, the caller keeps its P.
    assert (
        steady_posterior_covariance(2.0 * np.eye(2), np.zeros((1, 2)), np.eye(2), np.eye(1)) is None
    )
    rng = np.random.default_rng(5)
    R = rot_x(math.radians(-6.0))
    T = hover_thrust()
    fast = KalmanWrenchObserver(SC)
    ref = KalmanWrenchObserver(SC, steady_state_gain=False, stationary_start=False)
    engaged = None
    for k, (t, a, g, v, q) in enumerate(
        synth(400, lambda k: np.array([0.0, 0.5, -0.3]) * (k > 200), rng, R, T)
    ):
        ea = fast.update(t, a, g, v, q, thrust_n=T, joint_rad=-0.8)
        eb = ref.update(t, a, g, v, q, thrust_n=T, joint_rad=-0.8)
        # Against the filter started at R: the force block of P starts within 0.3 % of its
        # converged value anyway; the velocity block, which does differ, reaches the force
        # estimate through a gain of ~7e-6. 1e-6 N is four orders below the accelerometer's
        # noise on the force (~0.016 N per sample). The torque (~1e-6 N m apart in the first
        # steps, then 0): 1e-5 N m is two orders below the estimate's own noise (~1.5e-3 N m).
        assert_allclose(ea.force_w, eb.force_w, rtol=0, atol=1e-6)
        assert_allclose(ea.torque_b, eb.torque_b, rtol=0, atol=1e-5)
        if engaged is None and fast._ss_t.active and fast._ss_r.active:
            engaged = k
    # first sample: start; 1 + 25 filter steps with an unchanged covariance
    assert engaged == 26
