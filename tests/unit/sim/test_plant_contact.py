"""True contact wrench of the plant against the static-equilibrium model (PHYSICS.md, paper
Sec. III) and PyBullet's contact sign conventions (sim.plant._contact)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb
import pytest

from firmware_interface.scenario import Scenario, load_case
from sim.plant import Plant
from sim.testing import HoldController, contact_pose
from udt_sitl.companion import model


def _scenario(beta_deg: float, mu: float, internal_substeps: bool = True) -> Scenario:
    return load_case(3).override(
        {
            "sensors.noise": False,
            "sensors.bias": False,
            "surface.friction": mu,
            "surface.beta_deg": beta_deg,
            "physics.internal_substeps": internal_substeps,
        }
    )


def _hold(plant: Plant, roll: float, alpha: float, seconds: float, z_rate: float = 0.0):
    """Place the tool on the surface and hold (roll, z) for a while; yields truth per tick."""
    sc = plant.scenario
    pos, quat = contact_pose(plant, roll, alpha)
    g_t = sc.mass_total_kg * sc.world.gravity_m_s2
    w = math.sqrt(g_t / math.cos(roll) / (4.0 * sc.vehicle.k_f))
    plant.place(pos, quat, alpha, [w] * 4)
    ctl = HoldController(plant, roll, pos[2], pos[0])
    servo = alpha / math.radians(sc.arm.servo_range_deg)
    dt = plant.substeps * plant.dt_s
    for _ in range(round(seconds / dt)):
        ctl.z_m += z_rate * dt
        plant.step(ctl(plant.truth), servo)
        yield plant.truth


@pytest.mark.parametrize(
    ("beta_deg", "phi_deg", "internal_substeps"),
    [(-60.0, -10.0, True), (60.0, 15.0, True), (-90.0, -20.0, True), (-60.0, -10.0, False)],
)
def test_held_pose_contact_force_matches_static_equilibrium(
    beta_deg: float, phi_deg: float, internal_substeps: bool
) -> None:
    # both physics paths (one engine call per sensor period, or per physics step) must give it
    sc = _scenario(beta_deg, 0.0, internal_substeps)
    plant = Plant(sc, np.random.default_rng(1))
    try:
        beta, phi = math.radians(beta_deg), math.radians(phi_deg)
        alpha = float(model.k_s(beta)) * (abs(beta) - abs(phi))
        rows, accel, thrust = [], [], []
        for k, tr in enumerate(_hold(plant, phi, alpha, 6.0)):
            if k >= 5 * 250:  # the last second, after the hold loops settled
                rows.append((*tr.force_w, *tr.force_e, tr.roll_rad, tr.contact))
                accel.append(plant.sensors.accel_frd)
                thrust.append(tr.thrust_n)
        a = np.array(rows)
        # The accelerometer includes the contact force (through the joint): held still it reads
        # g, although the rotor thrust alone would give T_sum / m_t = G_t sin(beta0) /
        # sin(alpha0) / m_t > g (8.4 to 9.1 N here, 10.4 to 12 m/s^2); 0.5 % for the hold loops'
        # residual motion and the sensor noise averaged over 250 samples
        g = sc.world.gravity_m_s2
        assert float(np.linalg.norm(np.mean(accel, axis=0))) == pytest.approx(g, rel=0.005)
        assert np.mean(thrust) / sc.mass_total_kg > 1.05 * g
        assert np.all(a[:, 7] >= 1)  # never lost contact while held
        f_w, f_e, roll = a[:, 0:3].mean(0), a[:, 3:6].mean(0), a[:, 6].mean()
        g_t = sc.mass_total_kg * sc.world.gravity_m_s2
        # with mu = 0 force balance alone gives f = G_t sin(phi0) / sin(beta0 - phi0) at the roll
        # actually held, so compare at the held roll (it is within 0.01 deg of phi_d anyway)
        assert roll == pytest.approx(phi, abs=math.radians(0.05))
        f_model = float(model.forward(beta, roll, g_t)[0])
        # 1 %: the brief's bound; what is left is the hold loops' residual motion
        assert f_e[2] == pytest.approx(f_model, rel=0.01)
        # mu = 0: the force on the surface is along its normal n (frictionless contact)
        n = np.array(sc.surface.normal_w)
        np.testing.assert_allclose(f_w, f_model * n, rtol=0, atol=0.01 * f_model)
        # tool normal to the surface (Task 1): no force across the tool axis in E
        np.testing.assert_allclose(f_e[:2], 0.0, atol=0.01 * f_model)
    finally:
        plant.close()


def test_friction_on_the_surface_points_along_the_tool_sliding_direction() -> None:
    # A wall (beta = -90, n = +y): pressed with roll -20 deg and sliding down at 5 cm/s with
    # mu = 0.5, the tip drags the surface down: the friction force ON the surface is along -z and,
    # sliding, its size is mu times the normal force (Coulomb, kinetic).
    sc = _scenario(-90.0, 0.5)
    plant = Plant(sc, np.random.default_rng(1))
    try:
        phi = math.radians(-20.0)
        alpha = -(math.radians(90.0) - abs(phi))
        rows = []
        for k, tr in enumerate(_hold(plant, phi, alpha, 3.0, z_rate=-0.05)):
            if k >= 2 * 250 and tr.contact:
                rows.append(tr.force_w)
        f = np.array(rows).mean(0)
        assert f[1] > 0.5  # pressing into the wall (+y)
        assert f[2] < 0.0  # dragged downwards
        # kinetic Coulomb friction: |f_t| = mu f_n (2 %: PyBullet's friction cone is solved per
        # iteration and the slide speed wobbles with the hold loop)
        assert abs(f[2]) == pytest.approx(0.5 * f[1], rel=0.02)
    finally:
        plant.close()


def test_no_contact_reports_zero_wrench_and_materials_are_set() -> None:
    plant = Plant(_scenario(-60.0, 0.3), np.random.default_rng(1))
    try:
        plant.step([0.0] * 4, 0.0)
        assert plant.truth.contact == 0 and plant.truth.force_w == (0.0, 0.0, 0.0)
        ids, cid = plant.ids, plant.client
        # Bullet multiplies the two bodies' coefficients: tip 1.0 x surface mu = mu
        assert pb.getDynamicsInfo(ids.body, ids.arm_link, physicsClientId=cid)[1] == 1.0
        assert pb.getDynamicsInfo(ids.surface, -1, physicsClientId=cid)[1] == pytest.approx(0.3)
        info = pb.getDynamicsInfo(ids.body, -1, physicsClientId=cid)
        assert info[2] == pytest.approx((0.007, 0.007, 0.012))  # inertia from the scenario
    finally:
        plant.close()


def _held_depth_and_force(k: float) -> tuple[float, float]:
    """Penetration (m, > 0 into the surface) and normal force after 4 s held at case 3's pose."""
    sc = _scenario(-60.0, 0.0).override({"arm.tip_stiffness_n_m": k})
    plant = Plant(sc, np.random.default_rng(1))
    try:
        phi = math.radians(-10.0)
        alpha = -(math.radians(60.0) - abs(phi))
        for _tr in _hold(plant, phi, alpha, 4.0):
            pass
        ids, cid = plant.ids, plant.client
        cps = pb.getContactPoints(ids.surface, ids.body, -1, ids.arm_link, physicsClientId=cid)
        assert len(cps) == 1
        f_n = float(np.dot(plant.truth.force_w, sc.surface.normal_w))
        return -float(cps[0][8]), f_n
    finally:
        plant.close()


@pytest.mark.parametrize("k", [3.0e3, 1.0e4, 1.0e5])
def test_compliant_tip_obeys_its_spring_law(k: float) -> None:
    # The tip is a spring-damper (arm.tip_stiffness_n_m): held still, it sinks f_n / k deeper
    # than the rigid contact does (Bullet keeps a rigid contact at its slop, 1e-5 m, not 0).
    # 1 %: the hold loops' residual motion (their force changes by < 0.1 % over the last second)
    rigid_depth, rigid_f = _held_depth_and_force(0.0)
    depth, f_n = _held_depth_and_force(k)
    assert f_n == pytest.approx(rigid_f, rel=0.001)  # the statics do not depend on compliance
    assert depth - rigid_depth == pytest.approx(f_n / k, rel=0.01)


def test_tip_contact_parameters_reach_the_engine() -> None:
    sc = _scenario(-60.0, 0.3)
    plant = Plant(sc, np.random.default_rng(1))
    try:
        ids, cid = plant.ids, plant.client
        info = pb.getDynamicsInfo(ids.body, ids.arm_link, physicsClientId=cid)
        k = sc.arm.tip_stiffness_n_m
        # (contact damping, contact stiffness) are fields 8 and 9; c = 2 zeta sqrt(k m_t)
        assert info[9] == k
        assert info[8] == pytest.approx(
            2.0 * sc.arm.tip_damping_ratio * math.sqrt(k * sc.mass_total_kg)
        )
        # the body box keeps Bullet's rigid contact (-1: no stiffness set) for the ground
        assert pb.getDynamicsInfo(ids.body, -1, physicsClientId=cid)[8:10] == (-1.0, -1.0)
    finally:
        plant.close()
