"""PyBullet model of the aerial manipulator and its world (PHYSICS.md "System", Assumption 1).

Everything numeric comes from the ``Scenario``; the URDF is generated from it at start and
carries geometry and inertia only. Nothing is ever read back out of the URDF by index: the
code keeps the ids it created (``WorldIds``).

Frames: PyBullet's world is W (NWU, z up), the base link is the body frame B (FLU) with its
origin at the body's centre of gravity. The arm link's frame is the joint frame: origin on the
joint axis at ``arm.joint_offset_m`` on +Z_B, rotated by alpha about +X_B, so alpha = 0 points
the link along +Z_B and the end-effector frame E has z_E along the link.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass

import pybullet as pb

from firmware_interface.scenario import Scenario

__all__ = ["WorldIds", "build_urdf", "load_world", "rotor_positions_b"]


def rotor_positions_b(scenario: Scenario) -> list[tuple[float, float, float]]:
    """Rotor hub positions in B (FLU) from the FRD bearings, PX4 order M1..M4.

    A bearing psi in FRD points at (cos psi, sin psi) in (forward, right); right is -y in FLU.
    """
    v = scenario.vehicle
    out = []
    for psi_deg in v.rotor_yaw_deg_frd:
        psi = math.radians(psi_deg)
        out.append(
            (v.rotor_arm_m * math.cos(psi), -v.rotor_arm_m * math.sin(psi), v.rotor_height_m)
        )
    return out


def build_urdf(scenario: Scenario) -> str:
    """The vehicle's URDF text: base (body), one revolute joint about X, the link with its tip."""
    v, a = scenario.vehicle, scenario.arm
    jx, jy, jz = v.inertia_kgm2
    bx, by, bz = v.body_size_m
    m_e, length, r = a.mass_kg, a.length_m, a.link_radius_m
    # uniform rod about its own centre (the CoG): m L^2 / 12 across, m r^2 / 2 along
    i_across = m_e * (length * length / 12.0 + r * r / 4.0)
    i_along = 0.5 * m_e * r * r
    lo, hi = math.radians(a.alpha_min_deg), math.radians(a.alpha_max_deg)
    rate = math.radians(a.servo_rate_max_dps)
    return f"""<?xml version="1.0"?>
<robot name="udt_quadrotor_arm">
  <link name="body">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{v.mass_body_kg!r}"/>
      <inertia ixx="{jx!r}" iyy="{jy!r}" izz="{jz!r}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="{bx!r} {by!r} {bz!r}"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="{2 * v.rotor_arm_m!r} {bx * 0.4!r} {bz * 0.3!r}"/></geometry>
    </visual>
  </link>
  <link name="arm">
    <inertial>
      <origin xyz="0 0 {a.cog_m!r}" rpy="0 0 0"/>
      <mass value="{m_e!r}"/>
      <inertia ixx="{i_across!r}" iyy="{i_across!r}" izz="{i_along!r}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 {length / 2!r}" rpy="0 0 0"/>
      <geometry><cylinder radius="{r!r}" length="{length!r}"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 {length!r}" rpy="0 0 0"/>
      <geometry><sphere radius="{a.tip_radius_m!r}"/></geometry>
    </collision>
  </link>
  <joint name="arm_joint" type="revolute">
    <parent link="body"/>
    <child link="arm"/>
    <origin xyz="0 0 {a.joint_offset_m!r}" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="{lo!r}" upper="{hi!r}" effort="{a.servo_torque_max_nm!r}" velocity="{rate!r}"/>
    <dynamics damping="0" friction="0"/>
  </joint>
</robot>
"""


@dataclass(frozen=True)
class WorldIds:
    client: int
    body: int
    arm_link: int  # the link index of the arm (its only collision shape is the tool tip)
    arm_joint: int
    surface: int
    ground: int | None


def _surface_pose(
    scenario: Scenario,
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Centre and orientation (x, y, z, w) of the plate whose lower face holds point_w."""
    s = scenario.surface
    n = s.normal_w
    p = s.point_w
    half = 0.5 * s.thickness_m
    centre = (p[0] + half * n[0], p[1] + half * n[1], p[2] + half * n[2])
    b = s.beta_rad
    return centre, (math.sin(b / 2), 0.0, 0.0, math.cos(b / 2))


def body_rest_height_m(scenario: Scenario) -> float:
    """Height of the CoG when the body box rests level on the ground."""
    return 0.5 * scenario.vehicle.body_size_m[2]


def load_world(scenario: Scenario, client: int) -> WorldIds:
    """Create the ground, the surface and the vehicle in a connected PyBullet client."""
    cid = client
    pb.resetSimulation(physicsClientId=cid)
    pb.setGravity(0.0, 0.0, -scenario.world.gravity_m_s2, physicsClientId=cid)
    pb.setTimeStep(1.0 / scenario.physics.rate_hz, physicsClientId=cid)
    pb.setPhysicsEngineParameter(
        numSolverIterations=scenario.physics.solver_iterations,
        numSubSteps=0,
        physicsClientId=cid,
    )

    ground: int | None = None
    if scenario.world.ground:
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        ground = pb.createMultiBody(0.0, plane, physicsClientId=cid)
        pb.changeDynamics(ground, -1, lateralFriction=1.0, restitution=0.0, physicsClientId=cid)

    s = scenario.surface
    box = pb.createCollisionShape(
        pb.GEOM_BOX,
        halfExtents=[0.5 * s.size_m, 0.5 * s.size_m, 0.5 * s.thickness_m],
        physicsClientId=cid,
    )
    vis = pb.createVisualShape(
        pb.GEOM_BOX,
        halfExtents=[0.5 * s.size_m, 0.5 * s.size_m, 0.5 * s.thickness_m],
        rgbaColor=[0.6, 0.6, 0.7, 0.6],
        physicsClientId=cid,
    )
    centre, orn = _surface_pose(scenario)
    surface = pb.createMultiBody(
        0.0, box, vis, basePosition=centre, baseOrientation=orn, physicsClientId=cid
    )
    pb.changeDynamics(
        surface,
        -1,
        lateralFriction=s.friction,
        spinningFriction=0.0,
        rollingFriction=0.0,
        restitution=s.restitution,
        physicsClientId=cid,
    )

    fd, path = tempfile.mkstemp(prefix="udt_vehicle_", suffix=".urdf")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(build_urdf(scenario))
        body = pb.loadURDF(
            path,
            [0.0, 0.0, body_rest_height_m(scenario)],
            [0.0, 0.0, 0.0, 1.0],
            flags=pb.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
    finally:
        os.unlink(path)
    arm_link = 0  # the URDF above has exactly one joint; its child is link 0
    for link in (-1, arm_link):
        # PyBullet's default multibody damping (0.04) would be a drag nobody asked for
        pb.changeDynamics(
            body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=cid
        )
        # Bullet combines friction and restitution as products: the vehicle's 1.0 leaves the
        # other body's value (surface.friction = mu, surface.restitution) in charge. (Separate
        # call: PyBullet drops some settings silently when mixed with the damping ones.)
        pb.changeDynamics(
            body,
            link,
            lateralFriction=1.0,
            spinningFriction=0.0,
            rollingFriction=0.0,
            restitution=1.0 if link == arm_link else 0.0,
            physicsClientId=cid,
        )
    a = scenario.arm
    if a.tip_stiffness_n_m > 0.0:
        # A compliant tool tip (spring-damper normal contact; Bullet turns k and c into the
        # contact's ERP and CFM each step). PyBullet's default rigid contact, pressed with a
        # steady force, settles into a period-2 limit cycle of the solver: the normal impulse
        # alternates by ~0.14 N from one 1 ms step to the next around the right mean, and a
        # truth sampled at a step shows +-8 % at 0.85 N (sim/README.md "Contact").
        pb.changeDynamics(
            body,
            arm_link,
            contactStiffness=a.tip_stiffness_n_m,
            contactDamping=a.tip_damping_n_s_m(scenario.mass_total_kg),
            physicsClientId=cid,
        )
    return WorldIds(cid, body, arm_link, arm_link, surface, ground)
