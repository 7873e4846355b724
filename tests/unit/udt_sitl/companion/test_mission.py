"""The mission state machine: planning refusals, and whole missions against a toy plant.

The toy plant is a point mass m_t with the commanded attitude (first-order lag) and thrust, a
tool tip on the commanded joint, and a frictionless spring-damper surface; the "estimate" is
the true pushing force plus seeded noise. It checks the mission logic and the controller's
closed-loop signs without the plant, the autopilot or the observer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_interface.scenario import ScenarioError, load_case
from tests.helpers.toy_mission import E3, FRICTIONLESS, ToyWorld, fly
from udt_sitl.companion import model
from udt_sitl.companion.mission import Mission, MissionPlanError, Phase, Telemetry, plan_mission
from udt_sitl.companion.observer import rot_x


def phases(log) -> list[str]:
    return [p.value for _, p, _ in log]


@pytest.mark.parametrize("case", [3, 1])
def test_toy_mission_reaches_done_with_model_force(case: int) -> None:
    s = load_case(case).override({**FRICTIONLESS})
    mission, world, log, hold_f = fly(s)
    assert mission.phase is Phase.DONE, log
    assert phases(log) == [
        "STREAM",
        "OFFBOARD",
        "ARM",
        "TAKEOFF",
        "SET_JOINT",
        "GOTO_APPROACH",
        "APPROACH",
        "CONTACT",
        "INTERACT",
        "HOLD",
        "RETREAT",
        "LAND",
        "DISARM",
        "DONE",
    ]
    # Every transition carries its sim time (increasing) and a reason.
    ts = [t for t, _, _ in log]
    assert ts == sorted(ts) and all(w for _, _, w in log)
    # The hold force is the model's f_E^d (frictionless: fixed by the roll; 5 % for the
    # toy's attitude lag and the 3000 N/m spring's dynamics settling within the hold).
    pose = model.pose_for_roll(
        s.surface.beta_rad, math.radians(s.mission.roll_deg), s.mass_total_kg * 9.80665
    )
    assert hold_f.size > 100
    assert abs(np.mean(hold_f[len(hold_f) // 2 :]) - float(pose.force_n)) < 0.05 * float(
        pose.force_n
    )
    # No impact spike anywhere near the abort limit.
    assert world.max_f < s.mission.force_limit_n


def test_positive_beta_mission() -> None:
    s = load_case(3).override({**FRICTIONLESS, "surface.beta_deg": 60.0, "mission.roll_deg": 10.0})
    mission, world, log, hold_f = fly(s)
    assert mission.phase is Phase.DONE, log
    assert world.alpha_cmd > 0.0
    assert abs(np.mean(hold_f[len(hold_f) // 2 :]) - 1.6895) < 0.1


def test_no_contact_aborts_and_lands() -> None:
    # The surface is 5 m further away than planned: no contact within the timeout.
    s = load_case(3).override({"mission.contact_timeout_s": 3.0})

    def far(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        world.point = np.asarray(s.surface.point_w) + 5.0 * world.n

    mission, world, log, _ = fly(s, hook=far)
    assert mission.phase is Phase.ABORTED
    assert mission.aborted and "no contact" in mission.abort_reason
    # the abort line says what was expected and what was seen
    assert "expected it 0.3 m along the normal" in mission.abort_reason
    assert "moved" in mission.abort_reason and "threshold" in mission.abort_reason
    ph = phases(log)
    assert ph[ph.index("APPROACH") + 1 :] == ["RETREAT", "LAND", "DISARM", "ABORTED"]
    assert world.p[2] < 0.1 and not world.armed


def test_force_over_limit_aborts() -> None:
    # the estimate goes 2 N past f_E^d once in contact (a jammed tool): over the limit in flight
    s = load_case(3).override({**FRICTIONLESS, "mission.force_limit_n": 2.0})

    def jam(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if world.f_e > 0.0:
            tel.force_n = tel.force_n + 2.0

    mission, _, log, _ = fly(s, hook=jam)
    assert mission.phase is Phase.ABORTED
    assert "over the limit" in mission.abort_reason
    assert "RETREAT" in phases(log)


def test_a_set_force_too_close_to_the_abort_limit_is_refused_before_flight() -> None:
    # case 3 asks for 1.69 N: under 90 % of a 1.8 N limit it is not (1.62 N)
    s = load_case(3).override({"mission.force_limit_n": 1.8})
    with pytest.raises(MissionPlanError, match=r"mission.force_limit_n = 1.8 N"):
        plan_mission(s)
    plan_mission(load_case(3).override({"mission.force_limit_n": 1.9}))


def test_link_lost_aborts() -> None:
    s = load_case(3).override({**FRICTIONLESS})

    def cut(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if world.t_us > 20_000_000:
            tel.link_ok = False

    mission, _, _, _ = fly(s, hook=cut)
    assert mission.phase is Phase.ABORTED and "link lost" in mission.abort_reason


def test_arming_waits_for_a_local_position() -> None:
    # ArduPilot streams LOCAL_POSITION_NED only once its EKF has an origin (PX4 once the local
    # position is valid): until the first one the mission asks for no ARM, then flies as usual.
    s = load_case(3).override({**FRICTIONLESS})
    first_pos_us = 12_000_000
    armed_at: list[int] = []

    def late_position(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        tel.position_seen = world.t_us >= first_pos_us
        if world.armed and not armed_at:
            armed_at.append(world.t_us)

    mission, _, log, _ = fly(s, hook=late_position)
    arm_phase_at = next(t for t, p, _ in log if p is Phase.ARM)
    assert arm_phase_at < first_pos_us  # the mission was ready to arm before the position came
    assert armed_at and armed_at[0] >= first_pos_us
    assert mission.phase is Phase.DONE


def test_arming_waits_for_the_scenario_s_earliest_arm_time() -> None:
    # mission.arm_not_before_s holds ARM on the ground (the firmware's estimator settles there)
    # and then the mission flies as usual
    s = load_case(3).override({**FRICTIONLESS, "mission.arm_not_before_s": 15.0})
    armed_at: list[int] = []

    def watch(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if world.armed and not armed_at:
            armed_at.append(world.t_us)

    mission, _, log, _ = fly(s, hook=watch)
    arm_phase_at = next(t for t, p, _ in log if p is Phase.ARM)
    assert arm_phase_at < 15_000_000
    assert armed_at and armed_at[0] >= 15_000_000
    assert mission.phase is Phase.DONE


def test_diverged_estimate_aborts() -> None:
    s = load_case(3).override({**FRICTIONLESS})

    def nan(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if world.t_us > 15_000_000:
            tel.force_n = float("nan")
            tel.estimate_ok = False

    mission, _, _, _ = fly(s, hook=nan)
    assert mission.phase is Phase.ABORTED and "diverged" in mission.abort_reason


def test_contact_lost_in_hold_aborts() -> None:
    s = load_case(3).override({**FRICTIONLESS})

    def vanish(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        # The estimate drops to zero once the mission holds (tool slipped off the surface).
        if mission.phase is Phase.HOLD:
            tel.force_n = 0.0

    mission, _, log, _ = fly(s, hook=vanish)
    assert mission.phase is Phase.ABORTED and "contact lost" in mission.abort_reason
    ph = phases(log)
    assert ph[ph.index("HOLD") + 1 :] == ["RETREAT", "LAND", "DISARM", "ABORTED"]


def test_plan_refuses_before_takeoff() -> None:
    # Thrust beyond the limit: sin(beta0)/sin(alpha0) = sin 90 / sin 2 ~ 29 > 3.2.
    s = load_case(5).override({"mission.roll_deg": -88.0})
    with pytest.raises(model.ThrustLimitError):
        plan_mission(s)
    s = load_case(3).override({"mission.roll_deg": -59.9})
    with pytest.raises(model.SingularPoseError):
        plan_mission(s)
    s = load_case(3).override({"mission.roll_deg": 10.0})
    with pytest.raises(model.SignMismatchError):
        plan_mission(s)
    s = load_case(3).override({"surface.beta_deg": 0.0})
    with pytest.raises(model.BetaZeroError):
        plan_mission(s)
    s = load_case(3).override({"mission.roll_deg": None})
    with pytest.raises(MissionPlanError, match="neither"):
        plan_mission(s)


def test_plan_geometry_tip_on_surface() -> None:
    # With the body at the planned contact position and the desired pose, the tool tip is
    # exactly at the surface point and the tool axis is the normal (Task 1).
    s = load_case(3)
    plan = plan_mission(s)
    a = s.arm
    R_B = rot_x(plan.roll_rad)
    R_E = R_B @ rot_x(plan.alpha_rad)
    tip = plan.body_contact_w + R_B @ (a.joint_offset_m * E3) + R_E @ (a.total_reach_m * E3)
    np.testing.assert_allclose(tip, plan.point_w, atol=1e-12)
    np.testing.assert_allclose(R_E @ E3, plan.normal_w, atol=1e-12)
    np.testing.assert_allclose(
        plan.body_contact_w - plan.approach_w,
        s.mission.approach_standoff_m * plan.normal_w,
        atol=1e-12,
    )


def test_single_impact_sample_does_not_abort() -> None:
    # A rigid impact shows as one IMU sample of ~30 N (m v / one 4 ms plant tick): not an
    # over-force. Three samples in a row are (test_force_over_limit_aborts).
    s = load_case(3).override({**FRICTIONLESS})
    state = {"n": 0}

    def spike(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.APPROACH and state["n"] < 1:
            tel.force_n = 30.0
            state["n"] += 1

    mission, _, _, _ = fly(s, hook=spike)
    assert state["n"] == 1
    assert mission.phase is Phase.DONE, mission.abort_reason


def test_slide_off_aborts() -> None:
    # The body drifts 0.3 m along the surface while holding (telemetry offset): abort, retreat.
    s = load_case(3).override({**FRICTIONLESS})

    def slide(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.HOLD:
            tel.pos_w = tel.pos_w + np.array([0.3, 0.0, 0.0])

    mission, _, log, _ = fly(s, hook=slide)
    assert mission.phase is Phase.ABORTED and "slid" in mission.abort_reason
    assert phases(log)[-4:] == ["RETREAT", "LAND", "DISARM", "ABORTED"]


def test_local_frame_is_mapped_onto_the_world_at_arming() -> None:
    # PX4's EKF2 puts its local origin at its first GPS fix, which carries that fix's error:
    # its LOCAL_POSITION_NED then sits decimetres off the plant's world on the ground. The
    # mission maps the local frame onto W at arming (the vehicle rests at plan.start_w).
    s = load_case(3).override({**FRICTIONLESS})
    origin_error = np.array([0.23, -0.07, 0.56])

    def shifted(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        tel.pos_w = tel.pos_w + origin_error

    mission, _world, log, hold_f = fly(s, hook=shifted)
    assert mission.phase is Phase.DONE, log
    assert mission.offset_w is not None
    # the offset is the origin error and the toy's rest height (it starts at z = 0, the plan
    # at the box's half height): exact, the toy has no estimator noise
    np.testing.assert_allclose(mission.offset_w, mission.plan.start_w - origin_error, atol=1e-12)
    assert (
        abs(np.mean(hold_f[len(hold_f) // 2 :]) - mission.plan.force_n)
        < 0.05 * mission.plan.force_n
    )


def test_guarded_approach_finds_a_surface_farther_than_planned() -> None:
    # The surface 0.4 m farther along the normal than planned (a position estimate that far
    # off): the reference goes on past the planned contact until the observer sees it.
    s = load_case(3).override({**FRICTIONLESS})

    def far(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        world.point = np.asarray(s.surface.point_w) + 0.4 * world.n

    mission, _, log, _ = fly(s, hook=far)
    assert mission.phase is Phase.DONE, log
    assert "CONTACT" in phases(log)


def test_free_air_force_after_calibration_aborts_before_the_approach() -> None:
    # PX4 with THR_MDL_FAC 0 flew T = u^2 T_max: the observer saw 5.2 N "in free air". The
    # calibration's force over mission.free_air_force_max_n stops the mission before the approach.
    s = load_case(3).override({**FRICTIONLESS})

    def bad_map(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if tel.calibrated:
            tel.calibration_force_n = 5.2

    mission, _, log, _ = fly(s, hook=bad_map)
    assert mission.phase is Phase.ABORTED
    assert "5.20 N in free air" in mission.abort_reason
    assert "free_air_force_max_n" in mission.abort_reason
    assert "APPROACH" not in phases(log) and "GOTO_APPROACH" not in phases(log)


def test_a_parameter_that_did_not_take_stops_the_run_before_flight() -> None:
    s = load_case(3).override({**FRICTIONLESS})
    armed: list[bool] = []

    def wrong(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        tel.params_ok = True
        tel.params_error = "parameter THR_MDL_FAC is 0 on the autopilot, the run needs 1"
        armed.append(world.armed)

    mission, _world, log, _ = fly(s, hook=wrong)
    assert mission.phase is Phase.ABORTED and not any(armed)
    assert "THR_MDL_FAC is 0" in mission.abort_reason
    assert "TAKEOFF" not in phases(log)


def test_arming_waits_for_the_read_back_and_times_out_saying_what_it_waited_for() -> None:
    s = load_case(3).override({**FRICTIONLESS})

    def never(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        tel.params_ok = False
        tel.waiting_for = "parameters not read back: THR_MDL_FAC"

    mission, world, _log, _ = fly(s, seconds=200.0, hook=never)
    assert mission.phase is Phase.ABORTED and not world.armed
    assert "not armed within 120 s" in mission.abort_reason
    assert "THR_MDL_FAC" in mission.abort_reason


def test_takeoff_that_never_gets_there_times_out() -> None:
    s = load_case(3).override({**FRICTIONLESS})

    def stuck(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if world.armed:
            world.p[2] = min(world.p[2], 0.3)  # a vehicle that cannot climb past 0.3 m
            world.v[2] = min(world.v[2], 0.0)

    mission, _, _log, _ = fly(s, seconds=120.0, hook=stuck)
    assert mission.phase is Phase.ABORTED
    assert "take-off height 1 m not held within 30 s" in mission.abort_reason
    assert "m from it at" in mission.abort_reason


def test_set_joint_ramps_the_command_at_the_mission_rate() -> None:
    # A step swung the arm at the servo's 180 deg/s: its reaction and CoG shift threw the
    # vehicle 0.4 m toward the wall on ArduPilot and the tip touched it before the approach.
    rate_dps = 25.0
    s = load_case(5).override({**FRICTIONLESS, "mission.joint_rate_dps": rate_dps})
    cmds: list[tuple[int, float]] = []

    def watch(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.SET_JOINT and (not cmds or cmds[-1][1] != mission.joint_cmd_rad):
            cmds.append((tel.t_us, mission.joint_cmd_rad))

    mission, _, _, _ = fly(s, hook=watch)
    assert mission.phase is Phase.DONE, mission.abort_reason
    alpha = plan_mission(s).alpha_rad
    assert cmds[-1][1] == alpha
    t = np.array([c[0] for c in cmds[1:]], dtype=np.float64) * 1e-6
    a = np.array([c[1] for c in cmds[1:]])
    # each step is at most rate x (its interval), the whole ramp takes |alpha| / rate
    steps = np.abs(np.diff(a)) / np.diff(t)
    assert np.all(steps <= math.radians(rate_dps) * (1 + 1e-9)), np.degrees(steps.max())
    span = t[-1] - cmds[0][0] * 1e-6
    # the hook sees each command one control period (20 ms) after it was made
    assert span == pytest.approx(abs(alpha) / math.radians(rate_dps), abs=0.15)


def test_a_bad_joint_rate_is_named_with_its_range() -> None:
    with pytest.raises(ScenarioError, match=r"mission\.joint_rate_dps.*1.*360"):
        load_case(5).override({"mission.joint_rate_dps": 0.0})


def test_a_disarm_the_companion_did_not_ask_for_is_named() -> None:
    # issue 13: a stranger's disarm in HOLD had read as "contact lost"; the abort line now says
    # that the autopilot disarmed unasked, and what it said just before
    s = load_case(3).override({**FRICTIONLESS})

    def stranger(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.HOLD and world.armed:
            world.armed = False
            tel.armed = False
            tel.last_status, tel.last_status_t_us = "Disarmed by command of system 77/1", tel.t_us

    mission, _, _, _ = fly(s, hook=stranger)
    why = mission.abort_reason
    assert mission.aborted and "the autopilot disarmed" in why and "in HOLD" in why, why
    assert "without the companion asking" in why and "system 77/1" in why, why
