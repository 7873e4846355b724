"""A toy plant for whole missions (udt_sitl.companion.mission) without the plant, the autopilot or the
observer, shared by the mission tests.

The toy plant is a point mass m_t with the commanded attitude (first-order lag) and thrust, a
tool tip on the commanded joint, and a frictionless spring-damper surface; the "estimate" is
the true pushing force plus seeded noise.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_interface.frames import quat_ned_frd_to_w_b, quat_to_rot
from firmware_interface.scenario import Scenario
from udt_sitl.companion.mission import Mission, Phase, Request, Telemetry, plan_mission
from udt_sitl.companion.observer import rot_x

E3 = np.array([0.0, 0.0, 1.0])


#: The toy world's contact is a normal spring without friction, so (as the scenario documents
#: for surface.friction 0) the altitude loop must hold the tangential position in contact:
#: the contact altitude gains are the free-flight ones.
FRICTIONLESS = {
    "surface.friction": 0.0,
    "companion.z_kp_contact": 6.0,
    "companion.z_kd_contact": 4.0,
}


class ToyWorld:
    """Point-mass vehicle + rigid arm + spring-damper surface (mu = 0), 4 ms steps."""

    def __init__(self, s: Scenario, rng: np.random.Generator) -> None:
        self.s = s
        self.rng = rng
        self.m = s.mass_total_kg
        self.g = s.world.gravity_m_s2
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.T = 0.0
        self.alpha = 0.0
        self.alpha_cmd = 0.0
        self.armed = False
        self.mode = False
        self.cal_at: int | None = None
        self.t_us = 0
        self.n = np.asarray(s.surface.normal_w)
        self.point = np.asarray(s.surface.point_w)
        self.f_e = 0.0
        self.max_f = 0.0

    def tip(self) -> np.ndarray:
        a = self.s.arm
        R_E = self.R @ rot_x(self.alpha)
        return self.p + self.R @ (a.joint_offset_m * E3) + R_E @ (a.total_reach_m * E3)

    def step(self, q_ned_frd: np.ndarray, thrust_n: float, dt: float = 0.004) -> None:
        R_cmd = quat_to_rot(quat_ned_frd_to_w_b(q_ned_frd))
        # Attitude lag 30 ms: a crude stand-in for the autopilot's attitude loop.
        k = dt / 0.03
        self.R = self.R + k * (R_cmd - self.R)
        u, _, vt = np.linalg.svd(self.R)
        self.R = u @ vt
        T = thrust_n if self.armed else 0.0
        self.T += (dt / 0.02) * (T - self.T)
        # Servo slew at 180 deg/s.
        da = np.clip(self.alpha_cmd - self.alpha, -math.pi * dt, math.pi * dt)
        self.alpha += da
        f = self.T * self.R[:, 2] - self.m * self.g * E3
        pen = float(self.n @ (self.tip() - self.point))
        self.f_e = 0.0
        if pen > 0.0:
            pen_rate = float(self.n @ self.v)
            fn = max(0.0, 3000.0 * pen + 30.0 * pen_rate)
            self.f_e = fn
            f = f - fn * self.n
        self.max_f = max(self.max_f, self.f_e)
        self.v = self.v + dt * f / self.m
        self.p = self.p + dt * self.v
        if self.p[2] < 0.0:
            self.p[2] = 0.0
            self.v = np.zeros(3)
        self.t_us += round(dt * 1e6)

    def telemetry(self, est_noise: float = 0.02) -> Telemetry:
        cal = self.cal_at is not None and self.t_us - self.cal_at >= 2_000_000
        return Telemetry(
            self.t_us,
            self.p.copy(),
            self.v.copy(),
            self.R.copy(),
            armed=self.armed,
            mode_ok=self.mode,
            joint_rad=self.alpha,
            force_n=self.f_e + self.rng.normal(0.0, est_noise),
            calibrated=cal,
        )

    def apply(self, req: list[tuple[Request, float]]) -> None:
        for r, v in req:
            if r is Request.SET_MODE:
                self.mode = True
            elif r is Request.ARM and self.mode:
                self.armed = True
            elif r is Request.DISARM:
                self.armed = False
            elif r is Request.JOINT:
                self.alpha_cmd = v
            elif r is Request.CALIBRATE:
                self.cal_at = self.t_us


def fly(s: Scenario, seconds: float = 90.0, seed: int = 1, hook=None):
    rng = np.random.default_rng(seed)
    world = ToyWorld(s, rng)
    log: list[tuple[int, Phase, str]] = []
    mission = Mission(s, plan_mission(s), on_transition=lambda t, p, w: log.append((t, p, w)))
    hold_f: list[float] = []
    sp = None
    for k in range(int(seconds / 0.004)):
        if k % 5 == 0:  # 50 Hz control on a 250 Hz plant
            tel = world.telemetry()
            if hook is not None:
                hook(world, tel, mission)
            sp, req = mission.step(tel)
            world.apply(req)
            if mission.phase is Phase.HOLD:
                hold_f.append(world.f_e)
            if mission.done:
                break
        assert sp is not None
        world.step(sp.q_ned_frd, sp.thrust_n)
    return mission, world, log, np.array(hold_f)
