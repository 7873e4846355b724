"""The interaction mission as an explicit state machine on sim time (paper Sec. IV; issue 5).

    WAIT_HEARTBEAT -> STREAM -> OFFBOARD -> ARM -> TAKEOFF -> SET_JOINT -> GOTO_APPROACH
      -> APPROACH -> CONTACT -> INTERACT -> HOLD -> RETREAT -> LAND -> DISARM -> DONE

Abort paths (link lost, force over ``mission.force_limit_n``, estimate diverging / non-finite,
contact lost during the interaction, no contact within ``mission.contact_timeout_s``) go
RETREAT -> LAND -> DISARM -> ABORTED (straight to ABORTED before take-off). Every transition is
reported with its sim time and the reason through ``on_transition``.

The mission is pure logic: ``Mission.step(Telemetry)`` returns the attitude + thrust setpoint
and the discrete requests of this control step (mode, arm, disarm, joint, calibration); the node
(``udt_sitl.companion.offboard``) turns them into MAVLink through the autopilot's dialect. It never reads
the wall clock: every duration is measured on the autopilot's time stamps.

Control per phase (``udt_sitl.companion.controller``):

* free flight (TAKEOFF .. APPROACH, RETREAT, LAND): the baseline altitude thrust T_base with the
  free-flight integrator, and tilt from a PD on the horizontal position error towards a moving
  reference (straight segments at a set speed), yaw 0;
* APPROACH: the reference moves along +n at ``approach_speed_m_s`` from the approach point and
  goes ``APPROACH_OVERSHOOT_M`` past the planned contact, so the position loop presses the tool
  on until the estimated force crosses ``contact_threshold_n`` (the paper's switch);
* CONTACT: the altitude reference is latched at the contact altitude (the z loop then holds the
  tangential position, the surface tangent having a z component for beta != 0); the roll ramps
  from the position loop's value to the desired phi_d while the contact feedforward
  f_E^d cos(beta0) ramps in (T_1);
* INTERACT and HOLD: roll phi_d held, T_int = T_1 + u_f / (e3 . R e3) with the force PID on the
  estimate; yaw follows the vehicle and pitch holds the CoG along the heading (the pivot
  about the tool tip: see ``_yaw_pitch_in_contact``).

Why the approach does not hold phi_d in free flight: at a fixed roll the thrust has a
horizontal component T sin(phi) that only the surface can balance, so a vehicle holding phi_d
off the surface accelerates at g tan(phi_d) (1.7 m/s^2 for 10 deg) into it; the position loop
keeps the approach speed instead, and the roll goes to phi_d once the surface takes the load.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from firmware_interface.scenario import Scenario
from udt_sitl.companion import model
from udt_sitl.companion.controller import (
    ForcePidState,
    ZIntegrator,
    attitude_setpoint,
    force_pid_step,
    joint_and_roll,
    normalized_thrust,
    thrust_baseline,
    thrust_interaction,
    thrust_interaction_ff,
    tilt_factor,
    tilt_from_position,
)
from udt_sitl.companion.model import rot_x

Vec = NDArray[np.float64]

__all__ = [
    "Mission",
    "MissionPlan",
    "MissionPlanError",
    "Phase",
    "Request",
    "Setpoint",
    "Telemetry",
    "plan_mission",
]

E3 = np.array([0.0, 0.0, 1.0])
_ZERO3 = (0.0, 0.0, 0.0)

#: The approach is a guarded move: the reference goes along n from the approach point until
#: the observer sees contact, at most mission.approach_guard_m past the planned contact (the
#: surface may be nearer or farther than planned by the position estimate's error), and for at
#: most mission.contact_timeout_s. Once the tool stops on the surface the reference keeps going
#: and the position loop pushes with m_t xy_kp d (0.3 m past the tip: ~0.46 N, 3x the switch).
CLIMB_SPEED_M_S = 0.5
TRANSIT_SPEED_M_S = 0.4
LAND_SPEED_M_S = 0.4
ROLL_RAMP_S = 1.0  # CONTACT: roll from the position loop's value to phi_d
ROLL_REACHED = 0.9  # CONTACT ends once the roll has come this fraction of the way to phi_d
CONTACT_ROLL_TIMEOUT_US = 4_000_000  # ... or after this long in CONTACT
JOINT_TOL_RAD = math.radians(2.0)
JOINT_SETTLE_US = 1_000_000  # let the vehicle settle after the joint moved, before calibrating
JOINT_NO_FEEDBACK_US = 4_000_000  # without ARM_JOINT telemetry, assume the joint got there
#: An autopilot STATUSTEXT this recent goes into an abort line
STATUS_RECENT_US = 2_000_000
RETRY_US = 1_000_000  # re-send a mode / arm / disarm / joint request this often
JOINT_STEP_US = 100_000  # while SET_JOINT ramps the joint, a new command this often
POS_TOL_M = 0.08
VEL_TOL_M_S = 0.15
#: A segment's end counts as reached within POS_TOL_M, or within POS_TOL_LOOSE_M once the
#: vehicle has been there POS_LOOSE_AFTER_US: a GPS-aided estimate wanders by a few centimetres
#: to a decimetre (EKF2 / EKF3 fusing 0.2-0.5 m GPS noise), and nothing downstream needs better:
#: the approach is a guarded move that finds the surface.
POS_TOL_LOOSE_M = 0.25
POS_LOOSE_AFTER_US = 3_000_000
CONTACT_SAMPLES = 3  # consecutive estimates over the threshold (rejects a single noisy sample)
#: Consecutive estimates over force_limit_n before aborting: a rigid contact resolves the impact
#: in one physics step (m v / dt ~ 100 N for 1 ms), which one IMU sample may catch; a force that
#: lasts 60 ms is a real over-force.
FORCE_LIMIT_SAMPLES = 3
#: The set force must leave this share of mission.force_limit_n free: the estimate's noise and
#: the force loop's settle overshoot ride on f_E^d, and 3 samples over the limit abort the run.
FORCE_LIMIT_HEADROOM = 0.9
CONTACT_LOST_US = 500_000  # below half the threshold this long in INTERACT / HOLD = lost
SLIDE_LIMIT_M = 0.25  # INTERACT / HOLD: the body this far from where contact began = slid off
SETTLE_US = 1_000_000  # INTERACT -> HOLD once the force error stayed small this long
SETTLE_TIMEOUT_US = 8_000_000
GOTO_TIMEOUT_US = 30_000_000
TAKEOFF_TIMEOUT_US = 30_000_000
SET_JOINT_TIMEOUT_US = 20_000_000
OFFBOARD_TIMEOUT_US = 30_000_000
#: ARM waits for the parameters' read-back and the autopilot's first local position (ArduPilot
#: sends LOCAL_POSITION_NED only once EKF3 has an origin from GPS, ~40 s after boot).
ARM_TIMEOUT_US = 120_000_000
DISARM_TIMEOUT_US = 15_000_000
DISARM_FORCE_AFTER_US = 3_000_000
RETREAT_TIMEOUT_US = 15_000_000
LAND_TIMEOUT_US = 20_000_000
LANDED_Z_M = 0.06  # above the take-off altitude
Z_INTEGRATOR_LIMIT_N = 2.0
#: In contact the pitch holds the CoG along the heading (``_yaw_pitch_in_contact``); 8 deg is
#: ~1.4 m/s^2, far more than the pivot needs, and keeps the out-of-plane thrust well inside
#: the tip's friction cone (tan 8 deg T ~ 1 N at mu f_n ~ 1 N only transiently).
CONTACT_PITCH_MAX_RAD = math.radians(8.0)
#: No integral on that hold: its sign depends on the geometry. On a wall (tip beside the CoG) a
#: force along the heading swings the CoG about the tip's vertical axis the same way; under a
#: ceiling (tip above) the commanded pitch itself swings the pinned CoG the other way
#: (x = -L theta), so an integral winds up (seen for beta = +20 deg as a 20 deg yaw drift). The
#: P-only hold is stable in both (static loop gain L xy_kp / g ~ 0.1 there).


class Phase(StrEnum):
    WAIT_HEARTBEAT = "WAIT_HEARTBEAT"
    STREAM = "STREAM"
    OFFBOARD = "OFFBOARD"
    ARM = "ARM"
    TAKEOFF = "TAKEOFF"
    SET_JOINT = "SET_JOINT"
    GOTO_APPROACH = "GOTO_APPROACH"
    APPROACH = "APPROACH"
    CONTACT = "CONTACT"
    INTERACT = "INTERACT"
    HOLD = "HOLD"
    RETREAT = "RETREAT"
    LAND = "LAND"
    DISARM = "DISARM"
    DONE = "DONE"
    ABORTED = "ABORTED"


FINAL = (Phase.DONE, Phase.ABORTED)
PRE_FLIGHT = (Phase.WAIT_HEARTBEAT, Phase.STREAM, Phase.OFFBOARD, Phase.ARM)
IN_CONTACT = (Phase.CONTACT, Phase.INTERACT, Phase.HOLD)
FORCE_LOOP = (Phase.INTERACT, Phase.HOLD)
#: The phases flown on the free-flight laws, and those that command zero thrust (sets: one
#: membership test per control step).
FREE_FLIGHT = frozenset(
    (
        Phase.TAKEOFF,
        Phase.SET_JOINT,
        Phase.GOTO_APPROACH,
        Phase.APPROACH,
        Phase.RETREAT,
        Phase.LAND,
    )
)
GROUNDED = frozenset((Phase.DISARM, *FINAL, *PRE_FLIGHT))


class MissionPlanError(ValueError):
    """The scenario's mission cannot be flown (the message says why)."""


class Request(StrEnum):
    SET_MODE = "set_mode"  # enter OFFBOARD (PX4) / GUIDED_NOGPS (ArduPilot)
    ARM = "arm"
    DISARM = "disarm"
    JOINT = "joint"  # value: alpha (rad)
    CALIBRATE = "calibrate"  # start the observers' hover calibration


@dataclass(frozen=True)
class MissionPlan:
    """The interaction pose and the approach geometry, fixed before take-off. Frame W (NWU)."""

    beta_rad: float
    roll_rad: float  # signed, k_s phi0
    alpha_rad: float  # signed, k_s (beta0 - phi0)
    force_n: float
    thrust_n: float
    normal_w: Vec
    point_w: Vec
    body_contact_w: Vec
    approach_w: Vec
    #: where the vehicle rests before take-off (W): the plant's world is anchored there, as a
    #: lab surveys the surface from the take-off mark. The autopilot's local frame (its origin
    #: from its first GPS fix, or wherever its EKF started) is mapped onto W at arming.
    start_w: Vec = field(default_factory=lambda: np.zeros(3))

    def describe(self) -> str:
        return (
            f"beta {math.degrees(self.beta_rad):.1f} deg, roll {math.degrees(self.roll_rad):.2f} deg, "
            f"alpha {math.degrees(self.alpha_rad):.2f} deg, f_E^d {self.force_n:.4f} N, "
            f"T_sum^d {self.thrust_n:.4f} N"
        )


def plan_mission(s: Scenario) -> MissionPlan:
    """The pose for the requested force or roll (``udt_sitl.companion.model``), and where to fly.

    Raises the model's typed ``ModelError`` (singular, infeasible, over the thrust limit) or
    ``MissionPlanError`` before anything flies.
    """
    m = s.mission
    beta = s.surface.beta_rad
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    t_max = m.max_thrust_fraction * s.vehicle.thrust_max_n
    if m.force_n is not None:
        pose = model.pose_for_force(beta, m.force_n, g_t, t_max)
    elif m.roll_deg is not None:
        pose = model.pose_for_roll(beta, math.radians(m.roll_deg), g_t, t_max)
    else:
        raise MissionPlanError("the scenario gives neither mission.force_n nor mission.roll_deg")
    if pose.force_n > FORCE_LIMIT_HEADROOM * m.force_limit_n:
        raise MissionPlanError(
            f"the pose needs f_E^d = {pose.force_n:.2f} N, more than "
            f"{FORCE_LIMIT_HEADROOM:.0%} of mission.force_limit_n = {m.force_limit_n:g} N, the "
            "abort limit: the settle overshoot would trip it (ask for less force, or raise the limit)"
        )
    alpha, roll = joint_and_roll(beta, abs(float(pose.roll)))
    a = s.arm
    if not math.radians(a.alpha_min_deg) <= alpha <= math.radians(a.alpha_max_deg):
        raise MissionPlanError(
            f"the pose needs the joint at {math.degrees(alpha):.2f} deg, outside the arm's limits "
            f"[{a.alpha_min_deg}, {a.alpha_max_deg}] deg"
        )
    if abs(math.degrees(alpha)) > a.servo_range_deg:
        raise MissionPlanError(
            f"the pose needs the joint at {math.degrees(alpha):.2f} deg, beyond the servo range "
            f"+-{a.servo_range_deg} deg"
        )
    n = np.asarray(s.surface.normal_w, dtype=float)
    point = np.asarray(s.surface.point_w, dtype=float)
    # Tip = p_B + R_B (joint_offset e3) + R_E (length + tip_radius) e3 with R_E e3 = n at the
    # desired pose (Task 1: beta = phi + alpha).
    body = point - a.total_reach_m * n - rot_x(roll) @ (a.joint_offset_m * E3)
    approach = body - m.approach_standoff_m * n
    if approach[2] < m.takeoff_alt_m * 0.5:
        raise MissionPlanError(
            f"the approach point {approach.round(3).tolist()} m is too low (z < half the take-off height)"
        )
    start = np.array([0.0, 0.0, 0.5 * s.vehicle.body_size_m[2]])  # resting level on the ground
    return MissionPlan(
        beta,
        roll,
        alpha,
        float(pose.force_n),
        float(pose.thrust_n),
        n,
        point,
        body,
        approach,
        start,
    )


@dataclass(slots=True)
class Telemetry:
    """What the mission knows at one control step, internal frames (W = NWU, B = FLU)."""

    t_us: int
    pos_w: Vec
    vel_w: Vec
    R_W_B: NDArray[np.float64]
    armed: bool = False
    mode_ok: bool = False  # the autopilot reports the offboard / guided mode
    link_ok: bool = True  # heartbeat alive on sim time
    heartbeat_seen: bool = True
    # LOCAL_POSITION_NED received: ArduPilot sends it only once its EKF has an origin, PX4 once
    # its local position is valid; arming before that would fly on a frozen position
    position_seen: bool = True
    joint_rad: float | None = None
    force_n: float = 0.0  # the loop's estimate f_E along Z_E (N)
    estimate_ok: bool = True
    calibrated: bool = False
    #: the force the hover calibration removed (N): the free-air check before the approach
    calibration_force_n: float = 0.0
    #: the firmware parameters the run needs have been read back with their values (PARAM_VALUE)
    params_ok: bool = True
    #: why not, when a value read back differs or none came ("" while waiting)
    params_error: str = ""
    #: what ARM is waiting for (the abort line of its timeout says it)
    waiting_for: str = ""
    #: the autopilot's mode by name, and its last STATUSTEXT (for the abort line of a disarm or
    #: mode change the companion did not ask for)
    mode: str = ""
    last_status: str = ""
    last_status_t_us: int = -1


@dataclass(slots=True)
class Setpoint:
    q_ned_frd: Vec
    thrust_n: float
    thrust_norm: float
    roll_rad: float
    pitch_rad: float
    alpha_rad: float
    force_des_n: float


@dataclass
class _Segment:
    """A straight reference from p0 to p1 at a speed, started at t0 (sim time)."""

    p0: Vec
    p1: Vec
    speed: float
    t0_us: int
    length: float = field(init=False)
    direction: Vec = field(init=False)

    def __post_init__(self) -> None:
        d = self.p1 - self.p0
        self.length = float(np.linalg.norm(d))
        self.direction = d / self.length if self.length > 1e-9 else np.zeros(3)

    def at(self, t_us: int) -> tuple[list[float], list[float], bool]:
        """(reference position, velocity, arrived) as floats (the element-wise array steps)."""
        s = self.speed * max(0, t_us - self.t0_us) * 1e-6
        if s >= self.length:
            return self.p1.tolist(), [0.0, 0.0, 0.0], True
        p0, p1, p2 = self.p0.tolist()
        d0, d1, d2 = self.direction.tolist()
        v = self.speed
        return [p0 + s * d0, p1 + s * d1, p2 + s * d2], [v * d0, v * d1, v * d2], False


TransitionHook = Callable[[int, Phase, str], None]


class Mission:
    """The state machine. ``step`` once per control period; read ``phase``, ``aborted``."""

    def __init__(
        self,
        scenario: Scenario,
        plan: MissionPlan,
        autopilot: str = "px4",
        on_transition: TransitionHook | None = None,
    ) -> None:
        self.s = scenario
        self.plan = plan
        self.autopilot = autopilot
        self.c = scenario.companion
        self.m = scenario.mission
        self.g = scenario.world.gravity_m_s2
        self.m_b = scenario.vehicle.mass_body_kg
        self.m_t = scenario.mass_total_kg
        self.t_max = scenario.vehicle.thrust_max_n
        self.tilt_max = math.radians(self.c.tilt_max_deg)
        self.on_transition = on_transition
        self.phase = Phase.WAIT_HEARTBEAT
        self.transitions: list[tuple[int, str, str]] = []
        self.aborted = False
        self.abort_reason = ""
        self._t_phase = 0
        self._t_last: int | None = None
        self._t_retry = -(10**12)
        self._seg: _Segment | None = None
        self._home: Vec | None = None
        self._hold_xy: Vec | None = None
        self._zint = ZIntegrator(self.c.z_ki, Z_INTEGRATOR_LIMIT_N)
        self._pid = ForcePidState()
        self._z_contact = 0.0
        self._p_contact = np.zeros(3)
        self._tip_contact = np.zeros(3)
        self._roll_start = 0.0
        self._last_roll = 0.0
        self._over = 0
        self._over_limit = 0
        self._t_low: int | None = None
        self._t_ok: int | None = None
        self._t_joint_ok: int | None = None
        self._calib_requested = False
        self._t_calib = 0
        self._joint_cmd = 0.0
        self._t_joint_step = 0
        self._landed_since: int | None = None
        self.contact_t_us: int | None = None
        #: W - (the autopilot's local frame), fixed at arming (None before)
        self.offset_w: Vec | None = None
        self._t_arrived: int | None = None

    # -- bookkeeping ---------------------------------------------------------------------------

    @property
    def joint_cmd_rad(self) -> float:
        """The joint angle last commanded (0 until SET_JOINT)."""
        return self._joint_cmd

    @property
    def done(self) -> bool:
        return self.phase in FINAL

    def _go(self, t_us: int, phase: Phase, why: str) -> None:
        self.phase = phase
        self._t_phase = t_us
        self._t_retry = -(10**12)
        self.transitions.append((t_us, phase.value, why))
        if self.on_transition is not None:
            self.on_transition(t_us, phase, why)

    def _abort(self, tel: Telemetry, why: str) -> None:
        if self.aborted or self.done:
            return
        if tel.last_status and 0 <= tel.t_us - tel.last_status_t_us <= STATUS_RECENT_US:
            # what the autopilot said just before (a stranger's command, a failsafe): its
            # HEARTBEAT, at 1 Hz, tells of a mode change long after the vehicle has reacted
            why += (
                f"; {(tel.t_us - tel.last_status_t_us) * 1e-6:.2f} s before, the autopilot "
                f"said: {tel.last_status!r}"
            )
        self.aborted = True
        self.abort_reason = why
        if self.phase in PRE_FLIGHT or not tel.armed:
            self._go(tel.t_us, Phase.DISARM if tel.armed else Phase.ABORTED, f"abort: {why}")
        elif self.phase in (Phase.LAND, Phase.DISARM):
            self.transitions.append(
                (tel.t_us, self.phase.value, f"abort: {why} (already {self.phase})")
            )
        else:
            self._start_retreat(tel, f"abort: {why}")

    def _retry(self, t_us: int) -> bool:
        if t_us - self._t_retry >= RETRY_US:
            self._t_retry = t_us
            return True
        return False

    def _elapsed(self, t_us: int) -> int:
        return t_us - self._t_phase

    # -- control laws --------------------------------------------------------------------------

    def _free_flight(
        self,
        tel: Telemetry,
        ref: list[float],
        vref: list[float],
        dt: float,
        pos: list[float],
        vel: list[float],
    ) -> tuple[float, float, float]:
        """``pos``, ``vel``: tel.pos_w, tel.vel_w as floats (the control laws on floats)."""
        c = self.c
        roll, pitch = tilt_from_position(
            [ref[0] - pos[0], ref[1] - pos[1], ref[2] - pos[2]],
            [vref[0] - vel[0], vref[1] - vel[1], vref[2] - vel[2]],
            _ZERO3,
            c.xy_kp,
            c.xy_kd,
            self.g,
            self.tilt_max,
        )
        z_err = ref[2] - pos[2]
        integ = self._zint.step(z_err, dt) if tel.armed else self._zint.value_n
        T = thrust_baseline(
            pos[2],
            vel[2],
            ref[2],
            vref[2],
            0.0,
            tilt_factor(tel.R_W_B),
            self.m_b,
            self.m_t,
            self.g,
            c.z_kp,
            c.z_kd,
            integ,
        )
        return T, roll, pitch

    def _yaw_pitch_in_contact(self, tel: Telemetry) -> tuple[float, float]:
        """(yaw, pitch) while in contact: yaw follows the vehicle, pitch holds the CoG.

        Pinned at the tool tip, a rotation about the tip's vertical axis moves neither the
        normal force nor friction nor gravity, and the thrust's horizontal part (along the arm)
        keeps pointing through the tip: the pivot is neutral. Holding a fixed yaw *setpoint*
        makes it unstable: the autopilot corrects a yaw error partly by tilting (the geometric
        error of a rolled attitude has a body-y part, and roll/pitch are 4-10x stiffer than yaw),
        so the thrust keeps its world azimuth while the arm turns, and a push towards the
        surface from behind a pinned tip is a buckling strut, yaw stiffness -f_h L_h
        (~ -1 N m/rad for 2 N at 0.48 m against the 0.24 N m/rad of the yaw loop; seen as an
        exponential yaw run-away on the vertical wall). So the yaw setpoint is the estimated
        yaw (the autopilot keeps only its yaw-rate damping), and the pivot is held where the
        physics gives authority: a horizontal force at the CoG along the heading has the lever
        L_h about the tip (T theta L_h, ~30x the rotors' yaw torque), so a PD on the CoG's
        position along the heading (the free-flight gains; the pinned CoG moves like a free
        one, effective mass m_t + J_zz / L_h^2) gives the pitch, limited to
        ``CONTACT_PITCH_MAX_RAD``. The tip needs friction only for the small x force."""
        R = tel.R_W_B
        yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
        hx, hy = math.cos(yaw), math.sin(yaw)
        e = self._p_contact - tel.pos_w
        e_h = hx * float(e[0]) + hy * float(e[1])
        v_h = hx * float(tel.vel_w[0]) + hy * float(tel.vel_w[1])
        a_h = self.c.xy_kp * e_h - self.c.xy_kd * v_h
        pitch = math.atan2(a_h, self.g)
        pitch = min(CONTACT_PITCH_MAX_RAD, max(-CONTACT_PITCH_MAX_RAD, pitch))
        return yaw, pitch

    def _tip_w(self, tel: Telemetry) -> Vec:
        """The tool tip's centre (W) from the estimated pose and the joint (as in plan_mission:
        p_B + R_B joint_offset e3 + R_B R_x(alpha) (length + tip_radius) e3)."""
        a = self.s.arm
        alpha = tel.joint_rad if tel.joint_rad is not None else self._joint_cmd
        R = tel.R_W_B
        arm_b = a.joint_offset_m * E3 + rot_x(alpha) @ (a.total_reach_m * E3)
        return tel.pos_w + R @ arm_b

    def _contact_thrust(self, tel: Telemetry, ff_fraction: float) -> float:
        """T_1 with the latched contact altitude and the contact
        altitude gains (``companion.z_kp_contact``: the surface holds the tip there, and the
        full altitude PD would only feed the altitude estimate's error into the force)."""
        c = self.c
        kp, kd = (c.z_kp_contact, c.z_kd_contact) if self.phase in IN_CONTACT else (c.z_kp, c.z_kd)
        return thrust_interaction_ff(
            float(tel.pos_w[2]),
            float(tel.vel_w[2]),
            self._z_contact,
            0.0,
            0.0,
            tilt_factor(tel.R_W_B),
            self.m_b,
            self.m_t,
            self.g,
            kp,
            kd,
            ff_fraction * self.plan.force_n,
            abs(self.plan.beta_rad),
        ) + self._zint.value_n / tilt_factor(tel.R_W_B)

    # -- transitions with set-up -------------------------------------------------------------

    def _start_segment(self, tel: Telemetry, p1: Vec, speed: float) -> None:
        self._seg = _Segment(tel.pos_w.copy(), np.asarray(p1, dtype=float), speed, tel.t_us)

    def _start_retreat(self, tel: Telemetry, why: str) -> None:
        self._go(tel.t_us, Phase.RETREAT, why)
        self._start_segment(
            tel, tel.pos_w - self.m.retreat_m * self.plan.normal_w, 2.0 * self.m.approach_speed_m_s
        )

    # -- the step ----------------------------------------------------------------------------

    def step(self, tel: Telemetry) -> tuple[Setpoint, list[tuple[Request, float]]]:
        t = tel.t_us
        dt = 0.0 if self._t_last is None else max(0.0, (t - self._t_last) * 1e-6)
        self._t_last = t
        req: list[tuple[Request, float]] = []
        if self.offset_w is not None:
            tel.pos_w = tel.pos_w + self.offset_w
        self._checks(tel)
        ph = self.phase
        force_des = 0.0
        T, roll, pitch, yaw = 0.0, 0.0, 0.0, 0.0

        if ph is Phase.WAIT_HEARTBEAT:
            if tel.heartbeat_seen:
                self._go(t, Phase.STREAM, "autopilot heartbeat received")
        elif ph is Phase.STREAM:
            if self._elapsed(t) >= self.m.setpoint_lead_s * 1e6:
                self._go(t, Phase.OFFBOARD, f"setpoints streamed for {self.m.setpoint_lead_s:g} s")
        elif ph is Phase.OFFBOARD:
            if tel.mode_ok:
                self._go(t, Phase.ARM, "autopilot reports the offboard mode")
            elif self._elapsed(t) > OFFBOARD_TIMEOUT_US:
                self._abort(
                    tel,
                    f"the autopilot did not enter its offboard mode within {OFFBOARD_TIMEOUT_US // 10**6} s of asking",
                )
            elif self._retry(t):
                req.append((Request.SET_MODE, 0.0))
        elif ph is Phase.ARM:
            if tel.armed:
                if self.s.sensors.position_source == "mocap":
                    # the autopilot's local frame is the lab's (the mocap pose it fuses): W
                    self.offset_w = np.zeros(3)
                else:
                    # the local frame onto W: the vehicle rests at start_w (see MissionPlan)
                    self.offset_w = self.plan.start_w - tel.pos_w
                    tel.pos_w = self.plan.start_w.copy()
                self._home = tel.pos_w.copy()
                self._go(t, Phase.TAKEOFF, "autopilot reports armed")
                self._start_segment(tel, self._home + self.m.takeoff_alt_m * E3, CLIMB_SPEED_M_S)
            elif not tel.mode_ok:
                self._go(t, Phase.OFFBOARD, "offboard mode lost before arming")
            elif tel.params_error:
                self._abort(tel, tel.params_error)
            elif self._elapsed(t) > ARM_TIMEOUT_US:
                self._abort(
                    tel,
                    f"not armed within {ARM_TIMEOUT_US // 10**6} s: {tel.waiting_for or 'the autopilot refused to arm'}",
                )
            elif (
                tel.position_seen
                and tel.params_ok
                and t >= self.m.arm_not_before_s * 1e6
                and self._retry(t)
            ):
                req.append((Request.ARM, 0.0))

        ph = self.phase
        if ph in FREE_FLIGHT:
            assert self._seg is not None
            ref, vref, arrived = self._seg.at(t)
            pos, vel = tel.pos_w.tolist(), tel.vel_w.tolist()
            T, roll, pitch = self._free_flight(tel, ref, vref, dt, pos, vel)
            self._last_roll = roll
            self._free_flight_transitions(tel, ref, arrived, req, pos, vel)
        elif ph in IN_CONTACT:
            T, roll, pitch, yaw, force_des = self._contact_step(tel, dt)
        ph = self.phase
        if ph in GROUNDED:
            T, roll, pitch, yaw = 0.0, 0.0, 0.0, 0.0
            if ph is Phase.DISARM:
                if not tel.armed:
                    self._go(
                        t,
                        Phase.ABORTED if self.aborted else Phase.DONE,
                        "autopilot reports disarmed",
                    )
                elif self._elapsed(t) > DISARM_TIMEOUT_US and not self.aborted:
                    self._abort(
                        tel, f"the autopilot did not disarm within {DISARM_TIMEOUT_US // 10**6} s"
                    )
                elif self._retry(t):
                    # On the ground with zero thrust: after DISARM_FORCE_AFTER_US of refusals
                    # the disarm is forced. ArduCopter refuses a plain one in GUIDED_NOGPS for
                    # good: its land detector needs the throttle mix at minimum, which that
                    # mode never sets while no descent is demanded (Attitude.cpp
                    # update_throttle_mix), so it never reports land_complete.
                    force = self._elapsed(t) >= DISARM_FORCE_AFTER_US
                    req.append((Request.DISARM, 1.0 if force else 0.0))

        T = min(self.t_max, max(0.0, T))
        sp = Setpoint(
            attitude_setpoint(roll, pitch, yaw),
            T,
            normalized_thrust(T, self.t_max, self.autopilot),
            roll,
            pitch,
            self._joint_cmd,
            force_des,
        )
        return sp, req

    def _checks(self, tel: Telemetry) -> None:
        """The abort conditions that hold in every flying phase."""
        if self.done or self.aborted:
            return
        if self.phase is Phase.WAIT_HEARTBEAT:
            return
        if not tel.link_ok:
            self._abort(tel, "link lost: no autopilot heartbeat within the timeout (sim time)")
            return
        if self.phase in PRE_FLIGHT:
            return
        if self.phase not in (Phase.LAND, Phase.DISARM) and (not tel.armed or not tel.mode_ok):
            # in flight the companion asked for neither: another system's command (unsigned
            # links obey anyone), a pilot taking over, or the autopilot's own failsafe
            what = "disarmed" if not tel.armed else f"left its offboard mode for {tel.mode or '?'}"
            self._abort(
                tel,
                f"the autopilot {what} at {tel.t_us * 1e-6:.2f} s in {self.phase.value} without "
                "the companion asking (another system's command or its failsafe)",
            )
            return
        if not tel.estimate_ok or not math.isfinite(tel.force_n):
            self._abort(tel, "wrench estimate diverged (non-finite or beyond any physical value)")
            return
        # Sustained over-force only: an impact is resolved within one plant tick and shows as a
        # single IMU sample (m v / 4 ms ~ 30 N at the approach speed).
        self._over_limit = self._over_limit + 1 if tel.force_n > self.m.force_limit_n else 0
        if self._over_limit >= FORCE_LIMIT_SAMPLES:
            self._abort(
                tel,
                f"estimated force {tel.force_n:.2f} N over the limit {self.m.force_limit_n:g} N "
                f"for {FORCE_LIMIT_SAMPLES} samples",
            )

    def _free_flight_transitions(
        self,
        tel: Telemetry,
        ref: list[float],
        arrived: bool,
        req: list[tuple[Request, float]],
        pos: list[float],
        vel: list[float],
    ) -> None:
        t = tel.t_us
        ph = self.phase
        e0, e1, e2 = ref[0] - pos[0], ref[1] - pos[1], ref[2] - pos[2]
        v0, v1, v2 = vel
        # |e|, |v| as numpy's dot of 3 elements sums them (in order)
        err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        still = speed < VEL_TOL_M_S
        if not arrived:
            self._t_arrived = None
        elif self._t_arrived is None:
            self._t_arrived = t
        loose = self._t_arrived is not None and t - self._t_arrived >= POS_LOOSE_AFTER_US
        settled = arrived and err < (POS_TOL_LOOSE_M if loose else POS_TOL_M) and still
        seen = f"{err:.2f} m from it at {speed:.2f} m/s (estimate)"
        if ph is Phase.TAKEOFF:
            if settled:
                self._go(t, Phase.SET_JOINT, f"at take-off height {self.m.takeoff_alt_m:g} m")
                self._t_joint_step = t
            elif self._elapsed(t) > TAKEOFF_TIMEOUT_US:
                self._abort(
                    tel,
                    f"take-off height {self.m.takeoff_alt_m:g} m not held within {TAKEOFF_TIMEOUT_US // 10**6} s: {seen}",
                )
        elif ph is Phase.SET_JOINT:
            ramp_us = abs(self.plan.alpha_rad) / math.radians(self.m.joint_rate_dps) * 1e6
            if self._elapsed(t) > SET_JOINT_TIMEOUT_US + ramp_us:
                j = (
                    "no joint feedback"
                    if tel.joint_rad is None
                    else f"joint at {math.degrees(tel.joint_rad):.1f} deg"
                )
                c = "calibrated" if tel.calibrated else "observer not calibrated"
                self._abort(
                    tel,
                    f"joint at {math.degrees(self.plan.alpha_rad):.1f} deg and calibration not done within {(SET_JOINT_TIMEOUT_US + ramp_us) * 1e-6:.1f} s: {j}, {c}",
                )
            else:
                self._set_joint(tel, req)
        elif ph is Phase.GOTO_APPROACH:
            if settled:
                self._go(t, Phase.APPROACH, "at the approach point")
                end = (
                    self.plan.approach_w
                    + (self.m.approach_standoff_m + self.m.approach_guard_m) * self.plan.normal_w
                )
                self._start_segment(tel, end, self.m.approach_speed_m_s)
                self._seg.p0 = self.plan.approach_w.copy()  # type: ignore[union-attr]
                self._over = 0
            elif self._elapsed(t) > GOTO_TIMEOUT_US:
                self._abort(
                    tel, f"approach point not reached within {GOTO_TIMEOUT_US // 10**6} s: {seen}"
                )
        elif ph is Phase.APPROACH:
            thr = self.c.contact_threshold_n
            # No contact is possible before the tip has covered half the standoff at the
            # approach speed (the segment never goes faster); the start of the approach itself
            # (the vehicle tilting into the acceleration) gives the estimate a transient of up
            # to ~0.4 N for 40-80 ms, which must not read as the touch.
            early = (
                self._elapsed(t) < 0.5e6 * self.m.approach_standoff_m / self.m.approach_speed_m_s
            )
            over = tel.force_n > thr and not early
            self._over = self._over + 1 if over else 0
            if self._over >= CONTACT_SAMPLES:
                self._z_contact = float(tel.pos_w[2])
                self._p_contact = tel.pos_w.copy()
                self._tip_contact = self._tip_w(tel)
                self._roll_start = self._last_roll
                self._pid = ForcePidState()
                self.contact_t_us = t
                self._go(
                    t, Phase.CONTACT, f"estimated force {tel.force_n:.3f} N > threshold {thr:g} N"
                )
            elif self._elapsed(t) > self.m.contact_timeout_s * 1e6:
                moved = float((tel.pos_w - self.plan.approach_w) @ self.plan.normal_w)
                self._abort(
                    tel,
                    f"no contact within {self.m.contact_timeout_s:g} s of approach: expected it "
                    f"{self.m.approach_standoff_m:g} m along the normal (guard "
                    f"{self.m.approach_standoff_m + self.m.approach_guard_m:g} m), moved {moved:.2f} m, "
                    f"estimated force {tel.force_n:.3f} N under the {thr:g} N threshold",
                )
        elif ph is Phase.RETREAT:
            if settled or self._elapsed(t) > RETREAT_TIMEOUT_US:
                why = "retreated" if settled else "retreat timed out"
                self._go(t, Phase.LAND, why)
                assert self._home is not None
                target = np.array([tel.pos_w[0], tel.pos_w[1], self._home[2] - 0.2])
                self._start_segment(tel, target, LAND_SPEED_M_S)
        elif ph is Phase.LAND:
            assert self._home is not None
            low = tel.pos_w[2] - self._home[2] < LANDED_Z_M and abs(float(tel.vel_w[2])) < 0.1
            if low:
                self._landed_since = t if self._landed_since is None else self._landed_since
            else:
                self._landed_since = None
            if self._landed_since is not None and t - self._landed_since >= 500_000:
                self._go(t, Phase.DISARM, "landed")
            elif self._elapsed(t) > LAND_TIMEOUT_US:
                self._go(t, Phase.DISARM, "land timed out: disarming")

    def _set_joint(self, tel: Telemetry, req: list[tuple[Request, float]]) -> None:
        t = tel.t_us
        target = self.plan.alpha_rad
        if self._joint_cmd != target:
            # the command ramps at mission.joint_rate_dps, one step each JOINT_STEP_US
            if t - self._t_joint_step >= JOINT_STEP_US:
                step = math.radians(self.m.joint_rate_dps) * JOINT_STEP_US * 1e-6
                d = target - self._joint_cmd
                self._joint_cmd = (
                    target if abs(d) <= step else self._joint_cmd + math.copysign(step, d)
                )
                self._t_joint_step = t
                self._t_retry = t
                req.append((Request.JOINT, self._joint_cmd))
            return
        if tel.joint_rad is not None:
            reached = abs(tel.joint_rad - target) < JOINT_TOL_RAD
        else:
            reached = t - self._t_joint_step > JOINT_NO_FEEDBACK_US
        if not reached:
            self._t_joint_ok = None
            if self._retry(t):
                req.append((Request.JOINT, self._joint_cmd))
            return
        if self._t_joint_ok is None:
            self._t_joint_ok = t
        if not self._calib_requested and t - self._t_joint_ok >= JOINT_SETTLE_US:
            req.append((Request.CALIBRATE, 0.0))
            self._calib_requested = True
            self._t_calib = t
        if self._calib_requested and tel.calibrated and t > self._t_calib:
            bound = self.m.free_air_force_max_n
            if tel.calibration_force_n > bound:
                self._abort(
                    tel,
                    f"the hover calibration found {tel.calibration_force_n:.2f} N in free air, over "
                    f"mission.free_air_force_max_n = {bound:g} N: the thrust map (newtons to the "
                    "autopilot's normalized thrust, the firmware's thrust model) or the mass "
                    "disagrees with the hover",
                )
                return
            self._go(
                t,
                Phase.GOTO_APPROACH,
                f"joint at {math.degrees(self.plan.alpha_rad):.1f} deg, observer calibrated",
            )
            self._start_segment(tel, self.plan.approach_w, TRANSIT_SPEED_M_S)

    def _contact_step(self, tel: Telemetry, dt: float) -> tuple[float, float, float, float, float]:
        t = tel.t_us
        ph = self.phase
        c = self.c
        yaw, pitch = self._yaw_pitch_in_contact(tel)
        if ph is Phase.CONTACT:
            s_t = min(1.0, self._elapsed(t) / (ROLL_RAMP_S * 1e6))
            roll = self._roll_start + s_t * (self.plan.roll_rad - self._roll_start)
            # The contact feedforward follows the roll the vehicle has reached, not only the
            # ramp's clock: pinned at the tip the roll pivot is slow (PX4's gains, tuned for
            # free flight, take seconds), and a thrust ahead of the roll pushes the tool up
            # the surface instead of into it.
            R = tel.R_W_B
            roll_now = math.atan2(float(R[2, 1]), float(R[2, 2]))
            span = self.plan.roll_rad - self._roll_start
            s_r = (
                1.0
                if abs(span) < 1e-3
                else min(1.0, max(0.0, (roll_now - self._roll_start) / span))
            )
            s = min(s_t, s_r)
            T = self._contact_thrust(tel, s)
            reached = s_r >= ROLL_REACHED
            if s_t >= 1.0 and (reached or self._elapsed(t) > CONTACT_ROLL_TIMEOUT_US):
                why = (
                    f"roll at phi_d = {math.degrees(self.plan.roll_rad):.2f} deg"
                    if reached
                    else f"roll {math.degrees(roll_now):.2f} deg short of phi_d = "
                    f"{math.degrees(self.plan.roll_rad):.2f} deg after "
                    f"{CONTACT_ROLL_TIMEOUT_US / 1e6:g} s: the force loop takes over"
                )
                self._go(t, Phase.INTERACT, why)
                self._t_ok = None
                self._t_low = None
            return T, roll, pitch, yaw, s * self.plan.force_n
        roll = self.plan.roll_rad
        u_f, self._pid = force_pid_step(
            self._pid,
            self.plan.force_n,
            tel.force_n,
            dt,
            c.force_kp,
            c.force_kd,
            c.force_ki,
            c.force_i_limit_n,
        )
        T = thrust_interaction(self._contact_thrust(tel, 1.0), u_f, tilt_factor(tel.R_W_B))
        # Slid off: the tool tip left the place where contact began (the estimate alone can miss
        # it: a vehicle held at phi_d off the surface accelerates at g tan(phi_d), and the arm's
        # inertia m_E a then reads as a small force on the body-mass model). The tip, not the
        # body: pinned at the tip the body swings ~0.5 m x the roll change (0.2 m from 3 to
        # 25 deg on a wall) while nothing slides.
        d = self._tip_w(tel) - self._tip_contact
        slide = math.sqrt(float(d @ d))
        if slide > SLIDE_LIMIT_M:
            self._abort(tel, f"slid {slide:.2f} m from the contact point in {ph.value}")
            return T, roll, pitch, yaw, self.plan.force_n
        # Contact lost: the estimate stayed below half the switching threshold.
        if tel.force_n < 0.5 * c.contact_threshold_n:
            self._t_low = t if self._t_low is None else self._t_low
            if t - self._t_low >= CONTACT_LOST_US:
                self._abort(tel, f"contact lost in {ph.value}: estimated force {tel.force_n:.3f} N")
                return T, roll, pitch, yaw, self.plan.force_n
        else:
            self._t_low = None
        if ph is Phase.INTERACT:
            tol = max(0.1 * self.plan.force_n, 0.1)
            if abs(tel.force_n - self.plan.force_n) < tol:
                self._t_ok = t if self._t_ok is None else self._t_ok
            else:
                self._t_ok = None
            if self._t_ok is not None and t - self._t_ok >= SETTLE_US:
                self._go(
                    t, Phase.HOLD, f"force within {tol:.2f} N of {self.plan.force_n:.3f} N for 1 s"
                )
            elif self._elapsed(t) > SETTLE_TIMEOUT_US:
                self._go(
                    t,
                    Phase.HOLD,
                    f"force not settled within 8 s ({tel.force_n:.3f} N): holding anyway",
                )
        elif ph is Phase.HOLD and self._elapsed(t) >= self.m.hold_s * 1e6:
            self._start_retreat(tel, f"held for {self.m.hold_s:g} s")
        return T, roll, pitch, yaw, self.plan.force_n
