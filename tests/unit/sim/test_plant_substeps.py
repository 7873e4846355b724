"""Internal substeps (sim.plant, ``physics.internal_substeps``): one stepSimulation per advance
must be the same physics as one call per 1 ms step (PHYSICS.md "System"): gravity, contacts and
the servo solved every internal step, the right amount of time per advance (ArduPilot's 400 Hz
frames = 2 and 3 steps), the rotor wrench held at its per-step mean."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest

from firmware_interface.scenario import Scenario, load_case
from sim.plant import Plant

G = 9.80665


def _scenario(internal: bool, **over: object) -> Scenario:
    base: dict[str, object] = {
        "sensors.noise": False,
        "sensors.bias": False,
        "physics.internal_substeps": internal,
    }
    base.update(over)
    return load_case(3).override(base)


def _hover(sc: Scenario) -> tuple[float, float]:
    """(rotor speed, motor command) of hover."""
    v = sc.vehicle
    w = math.sqrt(sc.mass_total_kg * sc.world.gravity_m_s2 / (4.0 * v.k_f))
    return w, (w - v.omega_min_rad_s) / (v.omega_max_rad_s - v.omega_min_rad_s)


def _fly(
    internal: bool, cmd: Callable[[int], Sequence[float]], servo: float, ticks: int
) -> np.ndarray:
    """Hover at 5 m, then ticks sensor periods of cmd(k) x hover; rows of truth + accel."""
    sc = _scenario(internal)
    plant = Plant(sc, np.random.default_rng(3))
    try:
        w, c = _hover(sc)
        plant.place([0.0, 0.0, 5.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w] * 4)
        rows = []
        for k in range(ticks):
            plant.step([c * f for f in cmd(k)], servo)
            tr = plant.truth
            rows.append((*tr.pos_w, *tr.vel_w, *tr.omega_b, tr.joint_rad, *plant.sensors.accel_frd))
        return np.array(rows)
    finally:
        plant.close()


def test_gravity_and_ground_contact_are_bit_identical_to_per_step_calls() -> None:
    # nothing but gravity and the box-plane contact: Bullet does the same arithmetic whether
    # the four 1 ms steps come from one call or four, so the states are equal to the last bit
    runs = []
    for internal in (False, True):
        plant = Plant(_scenario(internal), np.random.default_rng(3))
        try:
            plant.place([0.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0], 0.0)
            rows = []
            for _ in range(250):  # 1 s: 0.3 s of fall from 0.5 m, the landing, at rest
                plant.step([0.0] * 4, 0.0)
                rows.append((*plant.truth.pos_w, *plant.truth.vel_w, *plant.sensors.accel_frd))
            runs.append(rows)
        finally:
            plant.close()
    assert runs[0] == runs[1]
    # it did land (not vacuous): on the ground (CoG at the body's half-height 0.03 m, tilted a
    # little after the drop) and the ground reaction shows in the accelerometer
    assert runs[1][-1][2] < 0.05 and abs(runs[1][-1][8]) > 0.5 * G


@pytest.mark.parametrize("pattern", [(2, 3), (1,), (5, 1, 4)])
def test_advances_of_any_step_count_take_exactly_their_time(pattern: tuple[int, ...]) -> None:
    # ArduPilot's JSON frames: 400 Hz at 1 kHz physics = 2, 3, 2, 3 ... steps per frame; every
    # advance must be exactly n steps of 1 ms (Bullet's fixed-step accumulator must not drop or
    # add a step), so free fall gives v = -g t to float rounding (1e-12 relative) and the same
    # bits as one call per step
    plants = [Plant(_scenario(i), np.random.default_rng(3)) for i in (False, True)]
    try:
        for p in plants:
            p.place([0.0, 0.0, 200.0], [1.0, 0.0, 0.0, 0.0], 0.0)
        for k in range(300):
            n = pattern[k % len(pattern)]
            for p in plants:
                p.advance(n)
            assert plants[0].truth.vel_w == plants[1].truth.vel_w
        p = plants[1]
        steps = sum(pattern[k % len(pattern)] for k in range(300))
        assert p.steps == steps and p.time_us == steps * 1000
        t = p.time_us * 1e-6
        assert p.truth.vel_w[2] == pytest.approx(-G * t, rel=1e-12)
        # free fall: the accelerometer reads 0 whatever the advance length (1e-9 m/s^2 rounding)
        np.testing.assert_allclose(p.sensors.accel_frd, [0.0, 0.0, 0.0], atol=1e-9)
        # varying lengths are stepped one call per step (re-setting the engine every frame would
        # cost more than it saves); a length that keeps coming gets the engine set to it again
        assert p._engine_n == 1
        for _ in range(10):
            for q in plants:
                q.advance(4)
        assert p._engine_n == 4 and plants[0].truth.vel_w == p.truth.vel_w
        assert p.truth.vel_w[2] == pytest.approx(-G * p.time_us * 1e-6, rel=1e-12)
    finally:
        for p in plants:
            p.close()


def test_rotor_wrench_held_at_its_mean_is_the_per_step_physics() -> None:
    # A roll-torque pulse then a yaw/roll chirp, both ways. The held wrench has the same impulse
    # per period, so velocities agree to ~1e-6 (the order-(omega T)^2 attitude terms); the
    # position differs by the ramp of the motor lag inside a period (< 1e-5 m over 0.5 s)
    def cmd(k: int) -> list[float]:
        if k < 10:
            return [1.05, 0.95, 0.95, 1.05]
        s, c = 0.05 * math.sin(0.3 * k), 0.03 * math.cos(0.2 * k)
        return [1.1 + s, 1.1 - s, 1.1 + c, 1.1 - c]

    a = _fly(False, cmd, 0.0, 125)
    b = _fly(True, cmd, 0.0, 125)
    assert np.abs(a[:, 6:9]).max() > 0.05  # it did rotate (rad/s) and climb: not vacuous
    assert a[-1, 2] > 5.1
    np.testing.assert_allclose(b[:, 0:3], a[:, 0:3], rtol=0, atol=1e-5)  # position, m
    np.testing.assert_allclose(b[:, 3:6], a[:, 3:6], rtol=0, atol=2e-5)  # velocity, m/s
    np.testing.assert_allclose(b[:, 6:9], a[:, 6:9], rtol=0, atol=5e-5)  # omega, rad/s
    # accelerometer: 1e-3 m/s^2, far below its noise (0.04 m/s^2 rms at 250 Hz)
    np.testing.assert_allclose(b[:, 10:13], a[:, 10:13], rtol=0, atol=1e-3)


def test_servo_is_solved_every_internal_step_with_its_torque_limit() -> None:
    # a +45 deg servo step in hover: the joint motor runs every 1 ms with its own torque limit
    # (PyBullet would scale the limit by the 4 ms call otherwise: a 4x stiffer servo, 3 mrad off)
    a = _fly(False, lambda k: [1.0] * 4, 0.5, 125)
    b = _fly(True, lambda k: [1.0] * 4, 0.5, 125)
    assert a[-1, 9] == pytest.approx(math.radians(45.0), abs=0.01)  # it moved
    np.testing.assert_allclose(b[:, 9], a[:, 9], rtol=0, atol=1e-6)  # joint, rad
    np.testing.assert_allclose(b[:, 6:9], a[:, 6:9], rtol=0, atol=1e-3)  # reaction on omega
    # the arm's reaction shows in the accelerometer during the slew: 0.05 m/s^2 of ~1 m/s^2
    np.testing.assert_allclose(b[:, 10:13], a[:, 10:13], rtol=0, atol=0.05)


def test_step_count_bullet_cannot_take_exactly_falls_back_to_one_call_per_step() -> None:
    # no real rate trips the exactness check (100 Hz .. 10 kHz are all exact), so mark n = 4 as
    # inexact: the plant must then step 4 calls of one internal step, the per-step physics
    a = _fly(False, lambda k: [1.05, 0.95, 0.95, 1.05], 0.3, 50)
    sc = _scenario(True)
    plant = Plant(sc, np.random.default_rng(3))
    try:
        plant._exact_n[4] = False
        plant.reset()  # the engine is set up on reset: now for one step per call
        w, c = _hover(sc)
        plant.place([0.0, 0.0, 5.0], [1.0, 0.0, 0.0, 0.0], 0.0, [w] * 4)
        for _ in range(50):
            plant.step([c * 1.05, c * 0.95, c * 0.95, c * 1.05], 0.3)
        assert plant._engine_n == 1
        tr = plant.truth
        assert tr.pos_w == tuple(a[-1, 0:3]) and tr.omega_b == tuple(a[-1, 6:9])
    finally:
        plant.close()
