"""The plant: quadrotor + 1-DoF arm + work surface in PyBullet, with sensors and ground truth.

PHYSICS.md ("System", "Ground truth") and PROTOCOLS.md section 1 (sensor units and rates).
One ``step`` is one sensor period (``scenario.substeps`` physics steps at ``physics.rate_hz``),
a named pipeline per physics step:

    motor commands -> rotor speeds (first-order lag, up/down constants, limits)
    -> body wrench (thrust k_f Omega^2 along +Z_B, drag moment k_m Omega^2 about Z_B, linear drag)
    -> PyBullet (gravity, contacts, joint servo) -> truth -> sensors

Rotors are not bodies: the sum of the four rotor forces applied at their hubs is applied as one
force and one torque about the base's centre of gravity (the same wrench, two API calls instead
of eight; ``body_wrench_b`` is the pure function, for observers and tests).

Accelerometer (the choice the brief asks to justify). PyBullet integrates semi-implicitly:
v_{k+1} = v_k + h M^-1 (f_ext + f_gravity + J^T lambda) with the contact and joint impulses
lambda solved in the same step, then x_{k+1} = x_k + h v_{k+1}. So the engine's own velocity
change over a step, divided by h, is exactly the acceleration from *every* force including the
contact and joint-reaction impulses, and the mean over a sensor period is (v_end - v_start)/T.
Specific force = R^T (a - g); R is taken (normalised linear interpolation of the quaternion) at
the period's mean force-evaluation time (the forces of step k act at configuration k), which is
second-order accurate in omega T and exact at constant attitude. This is not "differencing a
GPS-like velocity": it is the integrator's own velocity, contact impulses included, verified at
rest ([0, 0, -g] FRD), in free fall (0) and at hover (``tests/unit/sim/test_plant.py``).

Internal substeps (``physics.internal_substeps``, default on; PHYSICS.md "System"). An advance
of n physics steps is one ``stepSimulation`` call with the engine set to ``fixedTimeStep = n h``,
``numSubSteps = n``: Bullet then runs n internal steps of h = 1 / rate_hz, each with its own
collision detection, contact and joint-motor (servo) solve; gravity and the external forces
applied before the call act in every internal step and are cleared after the last. Checked
against n separate calls in ``tests/unit/sim/test_plant_substeps.py``: bit-identical under gravity
and ground contact, exact time for any step count. What changes is the rotor wrench: it is held
over the advance at the mean of the n per-step values of the first-order lag (same impulse as n
separate steps: the velocity at the end of a period agrees to ~1e-15 after a collective step,
the position by the lag's ramp inside a period, ~2.5e-6 m after 0.5 s of a +10 % step, the
attitude to ~1e-5 rad after a roll pulse; holding the lag's end-of-period value instead would
overshoot a step's first-period thrust increment by ~54 %, its start value would miss all of it). A body-frame force is turned into W once per
call, at the period's first attitude, so it is pre-rotated by half the period's attitude change
(omega_b (n - 1) h / 2) to act at the mean attitude of the n steps, as n separate steps would.
Two PyBullet conversions use the *call's* time step, not the internal one, and are undone here:
contact forces (impulse / fixedTimeStep: scaled by n in ``_contact``) and the joint motor's
torque limit (impulse limit = force x fixedTimeStep: given as torque_max / n). The truth and
sensors are read once per period either way, and the contact wrench is the last internal
step's (the contact manifold after the call; the summary averages it over seconds). Why: one
Python-to-engine round trip per period instead of three per physics step, which saves the
engine calls' Python overhead while Bullet's own work stays (``tools/bench_plant.py`` against
``--per-step``; docs/PERFORMANCE.md). Off: one call per physics step (the reference path).
Bullet's fixed-step accumulator must consume exactly n h per call; a step count whose n h / n
is not exact in binary (checked at set-up) falls back to n calls of one internal step, and so
does an advance length other than the engine's until it has repeated ``_SWITCH_AFTER`` times
(ArduPilot frames of 2 and 3 steps would otherwise re-set the engine and the servo every
frame, costing more than it saves).

Time: ``time_us`` is the clock of the whole system (integer microseconds); nothing here reads
the wall clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from firmware_interface.scenario import Scenario, ScenarioError
from sim.model import WorldIds, load_world, rotor_positions_b
from sim.sensors import SensorSuite

__all__ = ["Plant", "PlantError", "Truth", "body_wrench_b"]

#: internal substeps: an advance length other than the engine's is stepped one call per step
#: until it has come this many times in a row (ArduPilot's 400 Hz frames alternate 2 and 3
#: steps: re-setting the engine and the servo limit every frame costs more than it saves)
_SWITCH_AFTER = 8

#: below this sum of rotor speeds (rad/s) with every rotor commanded off, the rotors count as
#: stopped (the exponential spin-down never reaches 0 exactly)
_IDLE_OMEGA = 1e-3

_ZERO3 = (0.0, 0.0, 0.0)


class PlantError(RuntimeError):
    """The physics engine could not be set up or stepped."""


@dataclass(slots=True)
class Truth:
    """Ground truth after the last advance. Internal frames: W = NWU, B = FLU, E = end effector.

    Vectors are tuples of floats (cheap to update every tick); ``R_W_B`` gives a numpy matrix.
    """

    time_us: int = 0
    pos_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_w_b: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # (w, x, y, z)
    rot_w_b: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # row-major
    omega_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    alpha_b: tuple[float, float, float] = (0.0, 0.0, 0.0)  # angular acceleration, B
    specific_force_b: tuple[float, float, float] = (0.0, 0.0, 0.0)  # what an ideal IMU reads
    rotor_omega: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # rad/s, PX4 order
    thrust_n: float = 0.0
    force_w: tuple[float, float, float] = (0.0, 0.0, 0.0)  # tool on the surface, W
    contact: int = 0  # number of tool-tip contact points with the surface
    contact_point_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The joint state and what needs it (``joint_rad``, ``joint_rate_rad_s``, ``force_e``: the
    # properties below) are read from the engine when first asked for after an advance, not
    # every tick: the query is a PyBullet call and its readers (the 50 Hz joint sensor and
    # truth records, the status line) skip most ticks. The joint does not move until the
    # plant's next advance, reset or place, which drop an unread query first, so a late read
    # gives the numbers an eager one would.
    _joint_rad: float = 0.0
    _joint_rate_rad_s: float = 0.0
    _force_e: tuple[float, float, float] = (0.0, 0.0, 0.0)  # force_w in E; z = f_E
    _joint_query: Callable[[], None] | None = field(default=None, repr=False, compare=False)

    def _settle(self) -> None:
        query = self._joint_query
        if query is not None:
            self._joint_query = None
            query()

    @property
    def joint_rad(self) -> float:
        """Arm joint angle alpha (rad)."""
        if self._joint_query is not None:
            self._settle()
        return self._joint_rad

    @joint_rad.setter
    def joint_rad(self, value: float) -> None:
        self._settle()
        self._joint_rad = value

    @property
    def joint_rate_rad_s(self) -> float:
        """Arm joint rate (rad/s)."""
        if self._joint_query is not None:
            self._settle()
        return self._joint_rate_rad_s

    @joint_rate_rad_s.setter
    def joint_rate_rad_s(self, value: float) -> None:
        self._settle()
        self._joint_rate_rad_s = value

    @property
    def force_e(self) -> tuple[float, float, float]:
        """The tool's force on the surface in E; z = f_E (N)."""
        if self._joint_query is not None:
            self._settle()
        return self._force_e

    @force_e.setter
    def force_e(self, value: tuple[float, float, float]) -> None:
        self._settle()
        self._force_e = value

    @property
    def R_W_B(self) -> np.ndarray:
        return np.array(self.rot_w_b, dtype=float).reshape(3, 3)

    @property
    def roll_rad(self) -> float:
        r = self.rot_w_b
        return math.atan2(r[7], r[8])

    @property
    def f_e_n(self) -> float:
        """Pushing force along the tool axis Z_E (the paper's f_E)."""
        return self.force_e[2]


def body_wrench_b(
    rotor_omega: Sequence[float],
    rotor_pos_b: Sequence[tuple[float, float, float]],
    rotor_ccw: Sequence[bool],
    k_f: float,
    k_m: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(force, torque) in B (FLU) about the CoG from the rotor speeds.

    Thrust T_i = k_f Omega_i^2 along +Z_B at r_i gives r_i x T_i e3 = (y_i T_i, -x_i T_i, 0);
    a counter-clockwise rotor (seen from above) pushes the body clockwise: tau_z = -k_m Omega^2.
    """
    fz = tx = ty = tz = 0.0
    for w, (x, y, _z), ccw in zip(rotor_omega, rotor_pos_b, rotor_ccw, strict=True):
        t = k_f * w * w
        fz += t
        tx += y * t
        ty -= x * t
        tz += (-k_m if ccw else k_m) * w * w
    return (0.0, 0.0, fz), (tx, ty, tz)


class Plant:
    """The simulated vehicle. ``step`` advances one sensor period; ``truth`` and ``sensors`` follow."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator, gui: bool = False) -> None:
        self.scenario = scenario
        rate = scenario.physics.rate_hz
        if abs(1e6 / rate - round(1e6 / rate)) > 1e-9:
            raise ScenarioError(
                "physics.rate_hz", rate, "must give a whole number of microseconds per step"
            )
        self.dt_s = 1.0 / rate
        self.dt_us = round(1e6 / rate)
        self.substeps = scenario.substeps
        v = scenario.vehicle
        self._k_f = v.k_f
        self._k_m = v.k_m
        self._omega_min = v.omega_min_rad_s
        self._omega_max = v.omega_max_rad_s
        self._a_up = 1.0 - math.exp(-self.dt_s / v.tau_up_s) if v.tau_up_s > 0.0 else 1.0
        self._a_down = 1.0 - math.exp(-self.dt_s / v.tau_down_s) if v.tau_down_s > 0.0 else 1.0
        self._drag = v.linear_drag_n_per_m_s
        self.rotor_pos_b = rotor_positions_b(scenario)
        self.rotor_ccw = v.rotor_ccw
        # hub x, y and drag-moment sign x k_m per rotor, unpacked once (used every tick)
        (x0, y0, _), (x1, y1, _), (x2, y2, _), (x3, y3, _) = self.rotor_pos_b
        s0, s1, s2, s3 = (-v.k_m if ccw else v.k_m for ccw in self.rotor_ccw)
        self._geom = (x0, y0, x1, y1, x2, y2, x3, y3, s0, s1, s2, s3)
        a = scenario.arm
        self._alpha_min = math.radians(a.alpha_min_deg)
        self._alpha_max = math.radians(a.alpha_max_deg)
        self._servo_range = math.radians(a.servo_range_deg)
        self._servo_rate = math.radians(a.servo_rate_max_dps)
        self._g = scenario.world.gravity_m_s2
        self._internal = scenario.physics.internal_substeps
        self._exact_n: dict[int, bool] = {}  # n -> Bullet's accumulator takes n h in n steps
        self._engine_n = 0  # the engine's numSubSteps now (0 = variable step, load_world's)
        self._client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self._client < 0:
            raise PlantError("could not connect to a PyBullet physics server")
        (sensor_rng,) = rng.spawn(1)  # the sensors' own stream: the caller's rng is left alone
        self.sensors = SensorSuite(scenario, sensor_rng)
        self.truth = Truth()
        self.ids: WorldIds
        self.reset()

    # ---- lifecycle ----
    def reset(self) -> None:
        """Rebuild the world: vehicle at rest on the ground at the origin, rotors stopped, t = 0."""
        self.truth._joint_query = None  # the world is rebuilt: an unread joint query is void
        self.ids = load_world(self.scenario, self._client)
        cid = self._client
        self._body = self.ids.body
        self._arm = self.ids.arm_joint
        self._surface = self.ids.surface
        self._engine_n = 0
        self._last_n = 0  # the last advance's step count and how many times in a row
        self._same_n = 0
        self._servo_target = math.nan
        self._servo_cmd = math.nan  # the command whose target that is (none)
        if self._internal:
            self._configure_engine(self.substeps if self._exact(self.substeps) else 1)
        self._idle = False
        self._set_idle(True)
        self.set_servo(0.0)
        self._omega: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._omega_target = [0.0, 0.0, 0.0, 0.0]
        self.steps = 0
        self.time_us = 0
        self.sensors.reset()
        _pos, orn = pb.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        self._q_prev = (orn[3], orn[0], orn[1], orn[2])
        self._v_prev = (0.0, 0.0, 0.0)
        self._omega_b_prev = (0.0, 0.0, 0.0)
        self._update_truth(0)

    def place(
        self,
        pos_w: Sequence[float],
        quat_w_b: Sequence[float],
        joint_rad: float,
        rotor_omega: Sequence[float] | None = None,
    ) -> None:
        """Put the vehicle at rest at a pose (tests, scripted starts); time does not change.

        quat_w_b is (w, x, y, z). The servo target follows the joint angle so it holds there.
        """
        self.truth._joint_query = None  # the joint is reset: an unread query is void
        cid = self._client
        w, x, y, z = (float(c) for c in quat_w_b)
        pb.resetBasePositionAndOrientation(
            self._body, [float(c) for c in pos_w], [x, y, z, w], physicsClientId=cid
        )
        pb.resetBaseVelocity(self._body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)
        pb.resetJointState(self._body, self._arm, float(joint_rad), 0.0, physicsClientId=cid)
        self._wake()
        self._servo_target = math.nan
        self._servo_cmd = math.nan  # the command whose target that is (none)
        self.set_servo(joint_rad / self._servo_range)
        if rotor_omega is not None:
            w0, w1, w2, w3 = (float(c) for c in rotor_omega)
            self._omega = (w0, w1, w2, w3)
            self._omega_target = [w0, w1, w2, w3]
        self._q_prev = (w, x, y, z)
        self._v_prev = (0.0, 0.0, 0.0)
        self._omega_b_prev = (0.0, 0.0, 0.0)
        self._update_truth(0)

    def tip_position_w(self) -> tuple[float, float, float]:
        """Centre of the tool-tip sphere in W (from the current joint and base state)."""
        a = self.scenario.arm
        r = self.truth.rot_w_b
        al = self.truth.joint_rad
        # tip in B: joint offset on +Z_B plus the link along R_x(alpha) e3
        tb = (0.0, -math.sin(al) * a.length_m, a.joint_offset_m + math.cos(al) * a.length_m)
        p = self.truth.pos_w
        return (
            p[0] + r[0] * tb[0] + r[1] * tb[1] + r[2] * tb[2],
            p[1] + r[3] * tb[0] + r[4] * tb[1] + r[5] * tb[2],
            p[2] + r[6] * tb[0] + r[7] * tb[1] + r[8] * tb[2],
        )

    def close(self) -> None:
        if self._client >= 0:
            self.truth._settle()  # the last joint query, while the engine is there
            pb.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def client(self) -> int:
        return self._client

    # ---- commands ----
    def set_motors(self, motor_cmd: Sequence[float]) -> None:
        """Commands c in [0, 1], PX4 order; omega = omega_min + c (omega_max - omega_min), c <= 0 stops."""
        lo, hi = self._omega_min, self._omega_max
        span = hi - lo
        # not c > 0 is also NaN: a disarmed or broken command stops the rotor (written out for
        # the four rotors: this runs every tick)
        c0, c1, c2, c3 = motor_cmd[0], motor_cmd[1], motor_cmd[2], motor_cmd[3]
        self._omega_target = [
            0.0 if not c0 > 0.0 else (hi if c0 >= 1.0 else lo + c0 * span),
            0.0 if not c1 > 0.0 else (hi if c1 >= 1.0 else lo + c1 * span),
            0.0 if not c2 > 0.0 else (hi if c2 >= 1.0 else lo + c2 * span),
            0.0 if not c3 > 0.0 else (hi if c3 >= 1.0 else lo + c3 * span),
        ]

    def set_servo(self, servo_cmd: float) -> None:
        """Servo command in [-1, 1] -> alpha target = cmd * servo_range, clamped to the joint limits."""
        if servo_cmd == self._servo_cmd:
            return  # the same command as the last (most ticks): the same target, nothing to do
        self._servo_cmd = servo_cmd
        c = servo_cmd if servo_cmd == servo_cmd else 0.0
        c = -1.0 if c < -1.0 else (1.0 if c > 1.0 else c)
        target = min(self._alpha_max, max(self._alpha_min, c * self._servo_range))
        if target != self._servo_target:
            self._servo_target = target
            self._send_servo()
            if self._idle:
                self._wake()  # a sleeping body would not see its joint motor's new target

    def _send_servo(self) -> None:
        """The joint motor command for the current target.

        PyBullet turns the torque limit into an impulse limit per solve with the *call's* time
        step (``fixedTimeStep``), while the motor is solved in every internal step of 1 / rate_hz:
        with n internal substeps the limit is given as torque_max / n, so that the impulse per
        internal step is torque_max h (found as a 4x stiffer servo otherwise).
        """
        a = self.scenario.arm
        n_int = self._engine_n if self._engine_n > 1 else 1
        pb.setJointMotorControl2(
            self._body,
            self._arm,
            pb.POSITION_CONTROL,
            targetPosition=self._servo_target,
            targetVelocity=0.0,
            positionGain=a.servo_kp,
            velocityGain=a.servo_kd,
            force=a.servo_torque_max_nm / n_int,
            maxVelocity=self._servo_rate,
            physicsClientId=self._client,
        )

    # ---- sleeping (the engine's deactivation) ----
    def _set_idle(self, idle: bool) -> None:
        """Allow PyBullet to put the vehicle to sleep only while every rotor is stopped.

        A body at rest for the engine's sleep timeout (2 s) is frozen and costs almost nothing
        to step (resting on the ground the contact solve is most of a step's cost). Rotor forces
        do not wake a sleeping body and could balance to rest (armed idle on the ground), so
        sleeping is disabled, and the body woken, whenever a rotor spins or is commanded to.
        """
        self._idle = idle
        state = (
            pb.ACTIVATION_STATE_ENABLE_SLEEPING
            if idle
            else pb.ACTIVATION_STATE_WAKE_UP | pb.ACTIVATION_STATE_DISABLE_SLEEPING
        )
        pb.changeDynamics(self._body, -1, activationState=state, physicsClientId=self._client)

    def _wake(self) -> None:
        pb.changeDynamics(
            self._body,
            -1,
            activationState=pb.ACTIVATION_STATE_WAKE_UP,
            physicsClientId=self._client,
        )

    # ---- internal substeps ----
    def _exact(self, n: int) -> bool:
        """Does Bullet's fixed-step accumulator turn a call of n h into exactly n steps of h?

        btDiscreteDynamicsWorld::stepSimulation(T, n, T / n) adds T to its local time, takes
        int(local / (T / n)) steps and keeps the remainder. Starting from 0 (a fresh world), an
        exact quotient n and a zero remainder keep it at 0 forever, for any mix of such n.
        """
        ok = self._exact_n.get(n)
        if ok is None:
            t = n * self.dt_s
            f = t / n
            ok = n >= 1 and int(t / f) == n and t - n * f == 0.0
            self._exact_n[n] = ok
        return ok

    def _configure_engine(self, n: int) -> None:
        """One stepSimulation = n internal steps of 1 / rate_hz (fixed-step mode, n >= 1)."""
        pb.setPhysicsEngineParameter(
            fixedTimeStep=n * self.dt_s, numSubSteps=n, physicsClientId=self._client
        )
        self._engine_n = n
        if self._servo_target == self._servo_target:  # a target is set: its limit depends on n
            self._send_servo()

    # ---- stepping ----
    def step(self, motor_cmd: Sequence[float], servo_cmd: float) -> None:
        """Apply the commands and advance one sensor period (``substeps`` physics steps)."""
        self.set_motors(motor_cmd)
        self.set_servo(servo_cmd)
        self.advance(self.substeps)

    def advance(self, n_steps: int) -> None:
        """Advance n physics steps with the current commands, then update truth and sensors."""
        if n_steps < 1:
            raise ValueError(f"advance needs at least one physics step, got {n_steps}")
        self.truth._joint_query = None  # the joint moves on: an unread query is void
        w0, w1, w2, w3 = self._omega
        t0, t1, t2, t3 = self._omega_target
        idle = (
            t0 == 0.0 and t1 == 0.0 and t2 == 0.0 and t3 == 0.0 and w0 + w1 + w2 + w3 < _IDLE_OMEGA
        )
        if idle != self._idle:
            self._set_idle(idle)
        if idle:
            # stopped rotors: no rotor wrench (k_f * 1e-3^2 would be 1e-11 N), only drag
            w0 = w1 = w2 = w3 = 0.0
            self._omega = (0.0, 0.0, 0.0, 0.0)
        fx = fy = fzd = 0.0
        if self._drag > 0.0:
            # linear drag from the last truth (held over the period): R^T (-c v_W)
            r = self.truth.rot_w_b
            vx, vy, vz = self.truth.vel_w
            c = -self._drag
            fx = c * (r[0] * vx + r[3] * vy + r[6] * vz)
            fy = c * (r[1] * vx + r[4] * vy + r[7] * vz)
            fzd = c * (r[2] * vx + r[5] * vy + r[8] * vz)
        # k physics steps per stepSimulation call: all n (internal substeps) or one
        k = 1
        if self._internal:
            if n_steps == self._last_n:
                self._same_n += 1
            else:
                self._last_n, self._same_n = n_steps, 1
            if n_steps == self._engine_n:
                k = n_steps
            elif self._same_n >= _SWITCH_AFTER and self._exact(n_steps):
                self._configure_engine(n_steps)
                k = n_steps
            elif self._engine_n != 1:
                self._configure_engine(1)
        # (the engine's functions and the rotor geometry are fetched below for the path that uses
        # them: the held path, every tick in flight, needs none of them here)
        cid = self._client
        if idle:
            for _ in range(n_steps // k):
                if fx or fy or fzd:
                    pb.applyExternalForce(
                        self._body, -1, (fx, fy, fzd), (0.0, 0.0, 0.0), pb.LINK_FRAME, cid
                    )
                pb.stepSimulation(cid)
            self.steps += n_steps
            self.time_us = self.steps * self.dt_us
            self._update_truth(n_steps)
            return
        if k > 1:
            self._advance_held(n_steps, fx, fy, fzd)
            return
        body = self._body
        apply_force = pb.applyExternalForce
        apply_torque = pb.applyExternalTorque
        step_sim = pb.stepSimulation
        link_frame = pb.LINK_FRAME
        origin = (0.0, 0.0, 0.0)
        kf = self._k_f
        a_up, a_dn = self._a_up, self._a_down
        x0, y0, x1, y1, x2, y2, x3, y3, s0, s1, s2, s3 = self._geom
        # physicsClientId passed positionally in this loop (cid is the client id): keyword
        # parsing has a cost per call and this loop makes three calls per physics step
        for _ in range(n_steps):
            w0 += (t0 - w0) * (a_up if t0 > w0 else a_dn)
            w1 += (t1 - w1) * (a_up if t1 > w1 else a_dn)
            w2 += (t2 - w2) * (a_up if t2 > w2 else a_dn)
            w3 += (t3 - w3) * (a_up if t3 > w3 else a_dn)
            q0, q1, q2, q3 = w0 * w0, w1 * w1, w2 * w2, w3 * w3
            T0, T1, T2, T3 = kf * q0, kf * q1, kf * q2, kf * q3
            apply_force(body, -1, (fx, fy, T0 + T1 + T2 + T3 + fzd), origin, link_frame, cid)
            apply_torque(
                body,
                -1,
                (
                    y0 * T0 + y1 * T1 + y2 * T2 + y3 * T3,
                    -(x0 * T0 + x1 * T1 + x2 * T2 + x3 * T3),
                    s0 * q0 + s1 * q1 + s2 * q2 + s3 * q3,
                ),
                link_frame,
                cid,
            )
            step_sim(cid)
        self._omega = (w0, w1, w2, w3)
        self.steps += n_steps
        self.time_us = self.steps * self.dt_us
        self._update_truth(n_steps)

    def _advance_held(self, n: int, fx: float, fy: float, fzd: float) -> None:
        """n physics steps in one engine call: the rotor wrench held at its mean over them.

        The lag runs per physics step as in the per-step path; the force and torque applied are
        the means of the n per-step values (the same impulse), pre-rotated by
        dth = omega_b (n - 1) h / 2 so that, turned into W at the first attitude R_0, they act
        at R_0 (I + [dth]x) ~ the mean of R_0 .. R_{n-1} (f_B' = f_B + dth x f_B).
        """
        cid = self._client
        kf = self._k_f
        a_up, a_dn = self._a_up, self._a_down
        w0, w1, w2, w3 = self._omega
        t0, t1, t2, t3 = self._omega_target
        x0, y0, x1, y1, x2, y2, x3, y3, s0, s1, s2, s3 = self._geom
        m0 = m1 = m2 = m3 = 0.0  # sums of Omega_i^2 over the n steps
        for _ in range(n):
            w0 += (t0 - w0) * (a_up if t0 > w0 else a_dn)
            w1 += (t1 - w1) * (a_up if t1 > w1 else a_dn)
            w2 += (t2 - w2) * (a_up if t2 > w2 else a_dn)
            w3 += (t3 - w3) * (a_up if t3 > w3 else a_dn)
            m0 += w0 * w0
            m1 += w1 * w1
            m2 += w2 * w2
            m3 += w3 * w3
        inv_n = 1.0 / n
        T0, T1, T2, T3 = kf * m0 * inv_n, kf * m1 * inv_n, kf * m2 * inv_n, kf * m3 * inv_n
        fz = T0 + T1 + T2 + T3 + fzd
        tx = y0 * T0 + y1 * T1 + y2 * T2 + y3 * T3
        ty = -(x0 * T0 + x1 * T1 + x2 * T2 + x3 * T3)
        tz = (s0 * m0 + s1 * m1 + s2 * m2 + s3 * m3) * inv_n
        h = 0.5 * (n - 1) * self.dt_s
        ob = self.truth.omega_b
        dx, dy, dz = ob[0] * h, ob[1] * h, ob[2] * h
        pb.applyExternalForce(
            self._body,
            -1,
            (fx + dy * fz - dz * fy, fy + dz * fx - dx * fz, fz + dx * fy - dy * fx),
            (0.0, 0.0, 0.0),
            pb.LINK_FRAME,
            cid,
        )
        pb.applyExternalTorque(
            self._body,
            -1,
            (tx + dy * tz - dz * ty, ty + dz * tx - dx * tz, tz + dx * ty - dy * tx),
            pb.LINK_FRAME,
            cid,
        )
        pb.stepSimulation(cid)
        self._omega = (w0, w1, w2, w3)
        self.steps += n
        self.time_us = self.steps * self.dt_us
        self._update_truth(n)

    def _update_truth(self, n_steps: int) -> None:
        # One pass in plain floats: this runs every tick, so every call or tuple saved here
        # counts. Positional physicsClientId (cid), as in advance().
        cid = self._client
        body = self._body
        tr = self.truth
        pos, orn = pb.getBasePositionAndOrientation(body, cid)
        vel, omw = pb.getBaseVelocity(body, cid)
        qx, qy, qz, qw = orn
        r = _rot(qw, qx, qy, qz)
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
        wx, wy, wz = omw
        obx = r0 * wx + r3 * wy + r6 * wz
        oby = r1 * wx + r4 * wy + r7 * wz
        obz = r2 * wx + r5 * wy + r8 * wz
        ob = (obx, oby, obz)
        vx, vy, vz = vel
        if n_steps > 0:
            inv_t = 1.0 / (n_steps * self.dt_s)
            vp = self._v_prev
            ax, ay, az = (vx - vp[0]) * inv_t, (vy - vp[1]) * inv_t, (vz - vp[2]) * inv_t
            acc = (ax, ay, az)
            op = self._omega_b_prev
            tr.alpha_b = ((obx - op[0]) * inv_t, (oby - op[1]) * inv_t, (obz - op[2]) * inv_t)
            # the attitude at the period's mean force-evaluation time (steps 0..n-1)
            f = (n_steps - 1) / (2.0 * n_steps)
            pw, px, py, pz = self._q_prev
            if pw * qw + px * qx + py * qy + pz * qz < 0.0:
                pw, px, py, pz = -pw, -px, -py, -pz
            if f > 0.0:
                pw = pw + f * (qw - pw)
                px = px + f * (qx - px)
                py = py + f * (qy - py)
                pz = pz + f * (qz - pz)
            m0, m1, m2, m3, m4, m5, m6, m7, m8 = _rot(pw, px, py, pz)
            az += self._g  # a - g_W with g_W = (0, 0, -g)
            tr.specific_force_b = (
                m0 * ax + m3 * ay + m6 * az,
                m1 * ax + m4 * ay + m7 * az,
                m2 * ax + m5 * ay + m8 * az,
            )
        else:
            acc = (0.0, 0.0, 0.0)
            tr.alpha_b = acc
            g = self._g
            tr.specific_force_b = (
                r0 * 0.0 + r3 * 0.0 + r6 * g,
                r1 * 0.0 + r4 * 0.0 + r7 * g,
                r2 * 0.0 + r5 * 0.0 + r8 * g,
            )
        q = (qw, qx, qy, qz)
        self._v_prev = vel
        self._q_prev = q
        self._omega_b_prev = ob
        tr.time_us = self.time_us
        tr.pos_w = pos
        tr.vel_w = vel
        tr.acc_w = acc
        tr.quat_w_b = q
        tr.rot_w_b = r
        tr.omega_b = ob
        w = self._omega
        tr.rotor_omega = w
        w0, w1, w2, w3 = w
        tr.thrust_n = self._k_f * (w0 * w0 + w1 * w1 + w2 * w2 + w3 * w3)
        self._contact()
        tr._joint_query = self._query_joint
        self.sensors.update(
            self.time_us,
            n_steps * self.dt_s if n_steps > 0 else self.substeps * self.dt_s,
            pos,
            vel,
            r,
            q,
            tr.specific_force_b,
            ob,
        )

    def _query_joint(self) -> None:
        """The deferred joint query of the last truth update (``Truth._joint_query``)."""
        tr = self.truth
        alpha, rate = pb.getJointState(self._body, self._arm, self._client)[:2]
        tr._joint_rad = alpha
        tr._joint_rate_rad_s = rate
        if not tr.contact:
            tr._force_e = _ZERO3
            return
        # E = B rotated by alpha about X_B: f_E = R_x(alpha)^T R^T f_W
        r = tr.rot_w_b
        fx, fy, fz = tr.force_w
        bx = r[0] * fx + r[3] * fy + r[6] * fz
        by = r[1] * fx + r[4] * fy + r[7] * fz
        bz = r[2] * fx + r[5] * fy + r[8] * fz
        ca, sa = math.cos(alpha), math.sin(alpha)
        tr._force_e = (bx, ca * by + sa * bz, -sa * by + ca * bz)

    def _contact(self) -> None:
        """Contact wrench the tool tip exerts on the surface, from the last physics step.

        Queried as (A = surface, B = vehicle arm link): PyBullet's contactNormalOnB points from B
        towards A, and normalForce * contactNormalOnB is the force on A, i.e. on the surface.
        The lateral friction pairs have the opposite sense: f1 * dir1 + f2 * dir2 is the force on
        B, so the surface gets minus that (both checked in ``tests/unit/sim/test_plant_contact.py``:
        a tip sliding down a wall drags the wall down).

        PyBullet reports a contact force as the last solve's impulse divided by its *call's*
        time step (``fixedTimeStep``), not by the internal step that produced the impulse: with
        n internal substeps that is n h, so the forces are scaled by n back to impulse / h (the
        last internal step's force; found at 1/4 of the static-equilibrium value otherwise).
        """
        tr = self.truth
        # (bodyA, bodyB, linkIndexA, linkIndexB, physicsClientId) positionally, as in advance()
        cps = pb.getContactPoints(self._surface, self._body, -1, self._arm, self._client)
        if not cps:
            tr.force_w = _ZERO3
            tr.contact = 0
            return
        fx = fy = fz = px = py = pz = 0.0
        for c in cps:  # summed as PyBullet reports them, scaled once below
            # one unpack of the 14 fields: p on the surface (A), n its normal, fn the normal
            # force, f1 / f2 the friction forces along d1 / d2
            _f, _a, _b, _la, _lb, p, _pb, n, _d, fn, f1, d1, f2, d2 = c
            n0, n1, n2 = n
            a0, a1, a2 = d1
            b0, b1, b2 = d2
            fx += fn * n0 - f1 * a0 - f2 * b0
            fy += fn * n1 - f1 * a1 - f2 * b1
            fz += fn * n2 - f1 * a2 - f2 * b2
            p0, p1, p2 = p
            px += p0
            py += p1
            pz += p2
        k = len(cps)
        n_int = self._engine_n
        if n_int > 1:
            fx, fy, fz = fx * n_int, fy * n_int, fz * n_int
        tr.contact = k
        tr.contact_point_w = (px / k, py / k, pz / k)
        tr.force_w = (fx, fy, fz)


def _rot(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    """Row-major rotation matrix of a quaternion (normalised here)."""
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0.0 else 0.0
    return (
        1.0 - s * (y * y + z * z),
        s * (x * y - w * z),
        s * (x * z + w * y),
        s * (x * y + w * z),
        1.0 - s * (x * x + z * z),
        s * (y * z - w * x),
        s * (x * z - w * y),
        s * (y * z + w * x),
        1.0 - s * (x * x + y * y),
    )
