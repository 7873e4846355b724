"""The plant's physics (sim.plant): accelerometer at rest / free fall / hover, rotor geometry and
spin signs, motor lag, servo, surface placement (PHYSICS.md, PROTOCOLS.md section 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_interface.scenario import Scenario, load_case
from sim.model import rotor_positions_b
from sim.plant import Plant, body_wrench_b

G = 9.80665


def _scenario(**over: object) -> Scenario:
    base = {"sensors.noise": False, "sensors.bias": False}
    base.update(over)
    return load_case(3).override(base)


@pytest.fixture
def plant() -> Plant:
    p = Plant(_scenario(), np.random.default_rng(7))
    yield p
    p.close()


def _hover_omega(sc: Scenario) -> float:
    return math.sqrt(sc.mass_total_kg * sc.world.gravity_m_s2 / (4.0 * sc.vehicle.k_f))


def test_time_advances_one_sensor_period_per_step(plant: Plant) -> None:
    # PROTOCOLS.md section 1: one HIL_SENSOR period (4000 us at 250 Hz) per lockstep step,
    # made of scenario.substeps physics steps at 1 kHz.
    assert plant.substeps == 4 and plant.time_us == 0
    plant.step([0.0] * 4, 0.0)
    assert plant.time_us == 4000 and plant.truth.time_us == 4000 and plant.steps == 4


def test_accelerometer_at_rest_reads_minus_g_frd(plant: Plant) -> None:
    for _ in range(100):
        plant.step([0.0] * 4, 0.0)
    tr = plant.truth
    # resting on the ground box: the contact force is all that holds it; tolerance 1e-4 m/s^2
    # covers the solver's residual penetration correction (observed ~1e-6)
    np.testing.assert_allclose(plant.sensors.accel_frd, [0.0, 0.0, -G], atol=1e-4)
    np.testing.assert_allclose(tr.pos_w[2], 0.03, atol=1e-3)  # body half-height, resting level
    assert tr.contact == 0


def test_accelerometer_in_free_fall_reads_zero(plant: Plant) -> None:
    plant.place([0.0, 0.0, 20.0], [1.0, 0.0, 0.0, 0.0], 0.0)
    for _ in range(50):
        plant.step([0.0] * 4, 0.0)
    # nothing but gravity acts: exact up to float rounding of v differences (1e-9 m/s^2)
    np.testing.assert_allclose(plant.sensors.accel_frd, [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(plant.truth.acc_w, [0.0, 0.0, -G], atol=1e-9)
    assert plant.truth.vel_w[2] == pytest.approx(-G * 0.2, rel=1e-9)  # 50 ticks = 0.2 s


def test_hover_thrust_equals_weight_and_no_acceleration(plant: Plant) -> None:
    sc = plant.scenario
    w_h = _hover_omega(sc)
    c = (w_h - sc.vehicle.omega_min_rad_s) / (
        sc.vehicle.omega_max_rad_s - sc.vehicle.omega_min_rad_s
    )
    plant.place([0.0, 0.0, 2.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w_h] * 4)
    for _ in range(250):
        plant.step([c] * 4, 0.0)
    tr = plant.truth
    weight = sc.mass_total_kg * G
    assert tr.thrust_n == pytest.approx(weight, rel=1e-12)  # command inverts k_f Omega^2 exactly
    # balanced: only float rounding accelerates it (1e-9 m/s^2) over one second
    np.testing.assert_allclose(tr.acc_w, [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(tr.pos_w, [0.0, 0.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(plant.sensors.accel_frd, [0.0, 0.0, -G], atol=1e-9)


def test_rotor_positions_follow_px4_quad_x() -> None:
    pos = np.array(rotor_positions_b(load_case(1)))
    a = 0.17 / math.sqrt(2.0)
    # PROTOCOLS.md: M1 front-right, M2 rear-left, M3 front-left, M4 rear-right (FLU: right = -y)
    np.testing.assert_allclose(pos[:, :2], [[a, -a], [-a, a], [a, a], [-a, -a]], atol=1e-12)


def test_body_wrench_signs() -> None:
    sc = load_case(1)
    pos = rotor_positions_b(sc)
    kf, km = sc.vehicle.k_f, sc.vehicle.k_m
    # faster CCW rotors (M1, M2) push the body clockwise seen from above: tau_z < 0 in FLU
    _, tau = body_wrench_b([500.0, 500.0, 400.0, 400.0], pos, sc.vehicle.rotor_ccw, kf, km)
    assert tau[2] == pytest.approx(-km * 2 * (500.0**2 - 400.0**2), rel=1e-12)
    # faster right-side rotors (M1, M4) lift the right side: negative roll about +X_FLU
    f, tau = body_wrench_b([500.0, 400.0, 400.0, 500.0], pos, sc.vehicle.rotor_ccw, kf, km)
    assert (
        tau[0] < 0.0
        and abs(tau[1]) < 1e-12
        and f[2] == pytest.approx(kf * 2 * (500.0**2 + 400.0**2))
    )


def test_plant_yaw_and_roll_respond_with_the_right_sign(plant: Plant) -> None:
    sc = plant.scenario
    w_h = _hover_omega(sc)
    c = w_h / sc.vehicle.omega_max_rad_s
    plant.place([0.0, 0.0, 5.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w_h] * 4)
    for _ in range(10):
        plant.step([c * 1.1, c * 1.1, c * 0.9, c * 0.9], 0.0)
    assert plant.truth.omega_b[2] < -0.01  # CCW rotors faster: clockwise from above
    plant.place([0.0, 0.0, 5.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w_h] * 4)
    for _ in range(10):
        plant.step([c * 1.05, c * 0.95, c * 0.95, c * 1.05], 0.0)
    assert plant.truth.omega_b[0] < -0.01  # right side up: negative roll


def test_motor_lag_first_order_up_and_down(plant: Plant) -> None:
    sc = plant.scenario
    w_max = sc.vehicle.omega_max_rad_s
    plant.place([0.0, 0.0, 50.0], [1.0, 0.0, 0.0, 0.0], 0.0)
    plant.step([0.5] * 4, 0.0)  # 4 ms of lag towards 419 rad/s with tau_up = 12.5 ms
    expect = 0.5 * w_max * (1.0 - (1.0 - (1.0 - math.exp(-0.001 / 0.0125))) ** 4)
    assert plant.truth.rotor_omega[0] == pytest.approx(expect, rel=1e-12)
    w0 = plant.truth.rotor_omega[0]
    plant.step([0.0] * 4, 0.0)  # spin down with tau_down = 25 ms: disarmed zeros stop the rotors
    assert plant.truth.rotor_omega[0] == pytest.approx(w0 * math.exp(-0.004 / 0.025), rel=1e-12)
    plant.step([2.0, float("nan"), -1.0, 1.0], 0.0)  # limits: saturate, NaN and negative stop
    tr = plant.truth.rotor_omega
    assert tr[0] == pytest.approx(tr[3]) and tr[1] < w0 and tr[2] < w0


def test_servo_tracks_command_within_limits(plant: Plant) -> None:
    plant.place([0.0, 0.0, 50.0], [1.0, 0.0, 0.0, 0.0], 0.0)
    for _ in range(250):  # 1 s, in free fall (no gravity torque on the link)
        plant.step([0.0] * 4, -0.5)
    # servo_range 90 deg: -0.5 -> -45 deg; the position loop settles to 1e-3 rad within 1 s
    assert plant.truth.joint_rad == pytest.approx(math.radians(-45.0), abs=1e-3)
    plant.place([0.0, 0.0, 50.0], [1.0, 0.0, 0.0, 0.0], 0.0)
    rates = []
    for _ in range(25):
        plant.step([0.0] * 4, 1.0)
        rates.append(plant.truth.joint_rate_rad_s)
    # the slew rate limit (180 deg/s) caps the joint speed (0.5 % for the motor's constraint slack)
    assert max(abs(r) for r in rates) <= math.radians(180.0) * 1.005


@pytest.mark.parametrize("beta", [-90.0, -60.0, -30.0, -5.0, 0.0, 5.0, 30.0, 60.0, 90.0])
def test_take_off_point_is_on_the_vehicle_side(beta: float) -> None:
    sc = _scenario(**{"surface.beta_deg": beta})
    s = sc.surface
    n, p = np.array(s.normal_w), np.array(s.point_w)
    # the vehicle (origin, with the arm up to 0.6 m) must be below the surface plane: n.(x - p) < 0
    for x in ([0.0, 0.0, 0.0], [0.0, 0.0, 0.6]):
        assert float(n @ (np.array(x) - p)) < -0.2
    plant = Plant(sc, np.random.default_rng(0))
    try:
        for _ in range(25):
            plant.step([0.0] * 4, 0.0)
        assert plant.truth.contact == 0  # the tool does not start in contact
        assert plant.truth.pos_w[2] == pytest.approx(0.03, abs=1e-3)
    finally:
        plant.close()


def test_same_seed_same_sensors_and_reset_restarts() -> None:
    sc = load_case(3)
    a, b = Plant(sc, np.random.default_rng(5)), Plant(sc, np.random.default_rng(5))
    try:
        for _ in range(30):
            a.step([0.3] * 4, 0.1)
            b.step([0.3] * 4, 0.1)
        assert (
            a.sensors.accel_frd == b.sensors.accel_frd and a.sensors.gyro_frd == b.sensors.gyro_frd
        )
        c = Plant(sc, np.random.default_rng(6))
        c.step([0.3] * 4, 0.1)
        assert c.sensors.imu.accel_bias != a.sensors.imu.accel_bias  # another seed, other noise
        c.close()
        a.reset()
        assert a.time_us == 0 and a.truth.rotor_omega == (0.0, 0.0, 0.0, 0.0)
        assert a.truth.pos_w[2] == pytest.approx(0.03, abs=1e-3)
    finally:
        a.close()
        b.close()


def test_resting_vehicle_sleeps_and_wakes_on_motor_and_servo_commands(plant: Plant) -> None:
    for _ in range(750):  # 3 s at rest, rotors off: past the engine's 2 s sleep timeout
        plant.step([0.0] * 4, 0.0)
    z_rest = plant.truth.pos_w[2]
    # asleep: frozen exactly; the accelerometer still reads the ground reaction (-g in FRD)
    plant.step([0.0] * 4, 0.0)
    assert plant.truth.pos_w[2] == z_rest and plant.truth.vel_w == (0.0, 0.0, 0.0)
    # 1e-5: the body settled with a ~1e-7 rad tilt, so g leaks ~1e-6 into x and y
    np.testing.assert_allclose(plant.sensors.accel_frd, [0.0, 0.0, -G], atol=1e-5)
    # a servo command moves the joint of a sleeping vehicle
    for _ in range(100):
        plant.step([0.0] * 4, 0.5)
    assert plant.truth.joint_rad == pytest.approx(math.radians(45.0), abs=0.02)
    for _ in range(750):
        plant.step([0.0] * 4, 0.5)
    # full thrust wakes it and it lifts off
    for _ in range(50):
        plant.step([1.0] * 4, 0.5)
    assert plant.truth.pos_w[2] > z_rest + 0.05 and plant.truth.vel_w[2] > 0.5


def test_armed_idle_thrust_below_weight_never_freezes_the_vehicle(plant: Plant) -> None:
    # rotors spinning (PX4's armed idle) but too weak to lift: the body rests under rotor forces,
    # which do not wake a sleeping body, so sleeping must stay off while rotors spin
    for _ in range(750):
        plant.step([0.3] * 4, 0.0)
    for _ in range(50):
        plant.step([1.0] * 4, 0.0)
    assert plant.truth.vel_w[2] > 0.5


def test_deferred_joint_state_equals_the_engine_after_each_advance(plant: Plant) -> None:
    # The joint state (and force_e) is queried when first read after an advance (sim.plant
    # Truth): read late, read never (the next advance drops the query) or read after close, it
    # must be exactly what the engine held right after that advance. Exact equality: the same
    # engine state read twice.
    import pybullet as pb

    plant.place([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], 0.2, [_hover_omega(plant.scenario)] * 4)
    seen = []
    for k in range(30):
        plant.step([0.5] * 4, 0.6)  # the servo drives the joint: it moves every tick
        ref = pb.getJointState(plant._body, plant._arm, plant.client)[:2]
        if k % 3 == 0:  # skipped reads: those queries are dropped unread
            plant.set_servo(0.6)  # commands between advance and read do not move the joint
            assert (plant.truth.joint_rad, plant.truth.joint_rate_rad_s) == ref
            seen.append(ref[0])
    assert len(set(seen)) == len(seen)  # the joint did move: the reads are not all the same
    plant.step([0.5] * 4, 0.6)
    ref = pb.getJointState(plant._body, plant._arm, plant.client)[:2]
    plant.close()
    assert (plant.truth.joint_rad, plant.truth.joint_rate_rad_s) == ref  # settled by close()
