"""Scenario configuration: one TOML file describes a run (ARCHITECTURE.md, "Configuration").

Every parameter is a field of a frozen dataclass with its unit, valid range and description in
the field metadata (the PX4 ``sih_params.yaml`` habit: one schema). Loading range-checks every
value and names the key, the value and the valid range on failure.

The schema lives in ``firmware_interface`` because all three programs read it (the plant, the
simulated autopilot and the companion) and ``firmware_interface`` is the package every other
one may depend on. ``udt_sitl.scenario`` re-exports it for the companion's users.

Frames in a scenario file: the world frame W is the paper's inertial frame (x north, y west,
z up; "NWU"), body frame B is FLU. The wire uses NED / FRD; ``firmware_interface.frames``
converts.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

__all__ = [
    "ArmConfig",
    "AutopilotConfig",
    "CompanionConfig",
    "MissionConfig",
    "ObserverConfig",
    "PhysicsConfig",
    "RunConfig",
    "Scenario",
    "ScenarioError",
    "SensorsConfig",
    "SurfaceConfig",
    "VehicleConfig",
    "WorldConfig",
    "case_numbers",
    "load_case",
    "load_scenario",
    "scenario_from_dict",
]


class ScenarioError(ValueError):
    """A scenario value is missing, unknown, of the wrong type or out of its valid range."""

    def __init__(self, key: str, value: Any, valid: str) -> None:
        self.key = key
        self.value = value
        self.valid = valid
        super().__init__(f"scenario value {key} = {value!r} is invalid: {valid}")


def _p(
    default: Any,
    unit: str,
    lo: float | None = None,
    hi: float | None = None,
    desc: str = "",
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    optional: bool = False,
    px4: str | tuple[str, str, str] | None = None,
    px4_enum: tuple[str, ...] | None = None,
) -> Any:
    """A parameter: default value plus its schema (unit, closed range [lo, hi], choices).

    ``px4`` names the simulated autopilot's PARAM protocol parameter that carries the value
    (one name per element of a 3-list), in the scenario's unit and range; the autopilot's
    table is built from these (firmware_interface/autopilot/params.py). ``px4_enum`` makes a
    choice an INT32 parameter: the choice each PX4 value 0, 1, ... selects.
    """
    meta = {
        "unit": unit,
        "min": lo,
        "max": hi,
        "desc": desc,
        "choices": choices,
        "length": length,
        "optional": optional,
        "px4": (px4,) if isinstance(px4, str) else px4,
        "px4_enum": px4_enum,
    }
    if isinstance(default, list):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)  # type: ignore[misc]
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------------------------------------
# Sections


@dataclass(frozen=True)
class VehicleConfig:
    """The quadrotor body (RotorS AscTec Hummingbird, PHYSICS.md "A vehicle that fits")."""

    mass_body_kg: float = _p(0.68, "kg", 0.05, 50.0, "mass of the body without the arm (m_B)")
    inertia_kgm2: tuple[float, float, float] = _p(
        [0.007, 0.007, 0.012],
        "kg m^2",
        1e-5,
        10.0,
        "principal inertia of the body (Jxx, Jyy, Jzz)",
        length=3,
    )
    rotor_arm_m: float = _p(0.17, "m", 0.02, 2.0, "distance from the centre to each rotor hub")
    rotor_yaw_deg_frd: tuple[float, float, float, float] = _p(
        [45.0, -135.0, -45.0, 135.0],
        "deg",
        -180.0,
        180.0,
        "bearing of each rotor in FRD, PX4 quad-X order M1..M4 (front-right, rear-left, front-left, rear-right)",
        length=4,
    )
    rotor_ccw: tuple[bool, bool, bool, bool] = _p(
        [True, True, False, False],
        "",
        desc="True where the rotor spins counter-clockwise seen from above",
        length=4,
    )
    rotor_height_m: float = _p(
        0.03, "m", -0.5, 0.5, "height of the rotor plane above the centre of gravity"
    )
    rotor_radius_m: float = _p(0.1, "m", 0.01, 1.0, "propeller radius (geometry only)")
    k_f: float = _p(
        8.54858e-6, "N/(rad/s)^2", 1e-9, 1e-2, "rotor thrust coefficient k_af: T = k_f Omega^2"
    )
    k_m_over_k_f: float = _p(
        0.016, "m", 0.0, 0.2, "drag moment over thrust: tau = k_m_over_k_f * T"
    )
    omega_max_rad_s: float = _p(838.0, "rad/s", 10.0, 10000.0, "rotor speed at full command")
    omega_min_rad_s: float = _p(0.0, "rad/s", 0.0, 5000.0, "rotor speed at zero command (armed)")
    tau_up_s: float = _p(0.0125, "s", 0.0, 1.0, "motor time constant when speeding up")
    tau_down_s: float = _p(0.025, "s", 0.0, 1.0, "motor time constant when slowing down")
    linear_drag_n_per_m_s: float = _p(
        0.0, "N/(m/s)", 0.0, 10.0, "linear aerodynamic drag on the body"
    )
    body_size_m: tuple[float, float, float] = _p(
        [0.1, 0.1, 0.06],
        "m",
        0.01,
        2.0,
        "collision box of the central body (geometry only)",
        length=3,
    )

    @property
    def k_m(self) -> float:
        """Rotor drag moment coefficient k_am (N m / (rad/s)^2)."""
        return self.k_m_over_k_f * self.k_f

    @property
    def rotor_thrust_max_n(self) -> float:
        return self.k_f * self.omega_max_rad_s**2

    @property
    def thrust_max_n(self) -> float:
        """Collective thrust at full command, all four rotors."""
        return 4.0 * self.rotor_thrust_max_n


@dataclass(frozen=True)
class ArmConfig:
    """The 1-DoF link on a revolute joint about body X, placed on body Z (Assumption 1)."""

    mass_kg: float = _p(0.08, "kg", 0.001, 10.0, "link mass m_E")
    length_m: float = _p(0.5, "m", 0.05, 3.0, "joint axis to tool tip")
    cog_m: float = _p(
        0.25, "m", 0.0, 3.0, "joint axis to the link's centre of gravity, along the link"
    )
    joint_offset_m: float = _p(0.05, "m", -1.0, 1.0, "joint position on body +Z (up) from the CoG")
    tip_radius_m: float = _p(0.01, "m", 0.001, 0.1, "radius of the tool-tip collision sphere")
    tip_stiffness_n_m: float = _p(
        3.0e4,
        "N/m",
        0.0,
        1.0e7,
        "tool-tip contact stiffness (a compliant tip, 33 um per N; 0 = PyBullet's rigid "
        "contact, whose impulse alternates from one physics step to the next under a steady "
        "load: sim/README.md)",
    )
    tip_damping_ratio: float = _p(
        1.0,
        "",
        0.0,
        10.0,
        "damping ratio of the tip contact: damping 2 zeta sqrt(k m_t) with the vehicle's total "
        "mass m_t on the tip's spring",
    )
    link_radius_m: float = _p(0.008, "m", 0.001, 0.1, "link radius (geometry and inertia)")
    alpha_min_deg: float = _p(-90.0, "deg", -180.0, 0.0, "joint lower limit")
    alpha_max_deg: float = _p(90.0, "deg", 0.0, 180.0, "joint upper limit")
    servo_range_deg: float = _p(
        90.0, "deg", 1.0, 180.0, "joint angle at servo command +1 (-1 gives the negative)"
    )
    servo_kp: float = _p(0.3, "", 0.001, 100.0, "PyBullet position gain of the servo loop")
    servo_kd: float = _p(1.0, "", 0.0, 100.0, "PyBullet velocity gain of the servo loop")
    servo_torque_max_nm: float = _p(3.0, "N m", 0.01, 100.0, "servo stall torque")
    servo_rate_max_dps: float = _p(180.0, "deg/s", 1.0, 3600.0, "servo slew rate limit")
    channel: int = _p(
        4, "", 4, 15, "HIL_ACTUATOR_CONTROLS index (0-based) that drives the servo, in [-1, 1]"
    )
    offboard_actuator_index: int = _p(
        1, "", 1, 6, "MAV_CMD_DO_SET_ACTUATOR param index (Offboard Actuator Set N)"
    )
    ardupilot_servo: int = _p(
        5, "", 5, 16, "ArduPilot SERVOn output (1-based) for MAV_CMD_DO_SET_SERVO"
    )

    @property
    def total_reach_m(self) -> float:
        return self.length_m + self.tip_radius_m

    def tip_damping_n_s_m(self, mass_total_kg: float) -> float:
        """Contact damping c = 2 zeta sqrt(k m_t) of the compliant tip (N s/m)."""
        return 2.0 * self.tip_damping_ratio * math.sqrt(self.tip_stiffness_n_m * mass_total_kg)


@dataclass(frozen=True)
class SurfaceConfig:
    """The work surface: the world (X, Y) plane rotated about +X by beta (paper Sec. II-A)."""

    beta_deg: float = _p(
        -60.0, "deg", -90.0, 90.0, "surface angle beta (positive anticlockwise about +X)"
    )
    contact_point_m: tuple[float, float, float] | None = _p(
        None,
        "m",
        -100.0,
        100.0,
        "a point of the surface in W; default: the origin point plus distance_m along the normal",
        length=3,
        optional=True,
    )
    origin_point_m: tuple[float, float, float] = _p(
        [0.0, 0.0, 1.2],
        "m",
        -100.0,
        100.0,
        "where the default contact point is measured from",
        length=3,
    )
    distance_m: float = _p(
        0.9, "m", 0.3, 20.0, "distance from origin_point_m to the surface, along its normal"
    )
    size_m: float = _p(3.0, "m", 0.2, 50.0, "edge of the square surface plate")
    thickness_m: float = _p(
        0.05, "m", 0.001, 1.0, "plate thickness (the contact face is the lower one)"
    )
    friction: float = _p(0.5, "", 0.0, 2.0, "Coulomb friction coefficient mu (0 allowed)")
    restitution: float = _p(0.0, "", 0.0, 1.0, "coefficient of restitution")

    @property
    def beta_rad(self) -> float:
        return math.radians(self.beta_deg)

    @property
    def normal_w(self) -> tuple[float, float, float]:
        """Unit normal n = R_x(beta) e3 pointing from the vehicle side into the surface."""
        b = self.beta_rad
        return (0.0, -math.sin(b), math.cos(b))

    @property
    def point_w(self) -> tuple[float, float, float]:
        if self.contact_point_m is not None:
            return self.contact_point_m
        n = self.normal_w
        o = self.origin_point_m
        return (
            o[0] + self.distance_m * n[0],
            o[1] + self.distance_m * n[1],
            o[2] + self.distance_m * n[2],
        )


@dataclass(frozen=True)
class WorldConfig:
    gravity_m_s2: float = _p(9.80665, "m/s^2", 0.0, 30.0, "gravity g")
    home_lat_deg: float = _p(47.397742, "deg", -90.0, 90.0, "latitude of the world origin")
    home_lon_deg: float = _p(8.545594, "deg", -180.0, 180.0, "longitude of the world origin")
    home_alt_m: float = _p(488.0, "m", -500.0, 9000.0, "AMSL altitude of the world origin")
    mag_field_ned_gauss: tuple[float, float, float] = _p(
        [0.21739, 0.01360, 0.43041],
        "gauss",
        -1.0,
        1.0,
        "Earth magnetic field in NED at home: the WMM tables PX4 looks the default home up in "
        "(declination 3.58 deg, inclination 63.16 deg, 0.4824 gauss; EKF2 checks the measured "
        "field against them)",
        length=3,
    )
    ground: bool = _p(True, "", desc="a ground plane at z = 0")


@dataclass(frozen=True)
class PhysicsConfig:
    rate_hz: float = _p(
        1000.0, "Hz", 100.0, 10000.0, "physics step rate; a multiple of sensors.imu_rate_hz"
    )
    gui: bool = _p(False, "", desc="PyBullet GUI instead of DIRECT")
    solver_iterations: int = _p(50, "", 1, 1000, "PyBullet solver iterations")
    internal_substeps: bool = _p(
        True,
        "",
        desc="one stepSimulation per advance, the engine doing the rate_hz steps itself "
        "(rotor wrench = the mean over the advance); false = one Python call per physics step",
    )


@dataclass(frozen=True)
class SensorsConfig:
    """Sensor rates and noise (PROTOCOLS.md section 1, PX4 gazebo-classic defaults)."""

    imu_rate_hz: float = _p(
        250.0, "Hz", 50.0, 2000.0, "HIL_SENSOR rate (accel + gyro); one lockstep tick"
    )
    mag_rate_hz: float = _p(100.0, "Hz", 1.0, 1000.0, "magnetometer rate")
    baro_rate_hz: float = _p(50.0, "Hz", 1.0, 1000.0, "barometer rate")
    gps_rate_hz: float = _p(10.0, "Hz", 5.0, 10.0, "HIL_GPS rate")
    mocap_rate_hz: float = _p(
        0.0,
        "Hz",
        0.0,
        500.0,
        "motion-capture pose rate, ODOMETRY datagrams to the companion's mocap port (0 = off)",
    )
    position_source: str = _p(
        "gps",
        "",
        desc="what the autopilot's estimator takes its position from: the GPS, or the "
        "motion-capture pose the companion forwards (the indoor lab; needs mocap_rate_hz)",
        choices=("gps", "mocap"),
    )
    joint_rate_hz: float = _p(50.0, "Hz", 0.0, 1000.0, "arm joint angle report rate (0 = off)")
    noise: bool = _p(True, "", desc="white noise on every sensor")
    bias: bool = _p(True, "", desc="turn-on bias and bias random walk on the IMU")
    gyro_noise_density: float = _p(
        1.8665e-4, "rad/s/sqrt(Hz)", 0.0, 1.0, "gyro white noise density (ADIS16448, Gazebo's)"
    )
    gyro_bias_random_walk: float = _p(
        3.8785e-5,
        "rad/s^2/sqrt(Hz)",
        0.0,
        1.0,
        "gyro bias random walk (Gazebo's ADIS16448 figure; EKF2_GYR_B_NOISE and "
        "EK3_GBIAS_P_NSE assume 1e-3, more)",
    )
    gyro_turn_on_bias_max: float = _p(
        8.7e-3,
        "rad/s",
        0.0,
        1.0,
        "gyro turn-on bias bound (uniform; Gazebo's ADIS16448 figure: both EKFs learn a gyro "
        "bias at rest within seconds)",
    )
    accel_noise_density: float = _p(
        1.86e-3,
        "m/s^2/sqrt(Hz)",
        0.0,
        10.0,
        "accelerometer white noise density (ADIS16448, Gazebo's)",
    )
    accel_bias_random_walk: float = _p(
        4.0e-4,
        "m/s^3/sqrt(Hz)",
        0.0,
        10.0,
        "accelerometer bias random walk: the rate random walk whose Allan deviation reaches the "
        "ADIS16448's 0.25 mg in-run bias stability at 100 s (Gazebo's 6e-3 is twice what "
        "EKF2_ACC_B_NOISE 3e-3 assumes)",
    )
    accel_turn_on_bias_max: float = _p(
        0.02,
        "m/s^2",
        0.0,
        10.0,
        "accelerometer bias at switch-on as the autopilot sees it (uniform bound): the residual "
        "of its accelerometer calibration (PX4 CAL_ACC*_OFF, ArduPilot INS_ACCOFFS), ~2 mg; the "
        "raw ADIS16448 turn-on bias (0.196, Gazebo's) is what that calibration removes",
    )
    mag_noise_density: float = _p(
        4.0e-4, "gauss/sqrt(Hz)", 0.0, 1.0, "magnetometer white noise density (Gazebo's)"
    )
    baro_noise_pa: float = _p(
        1.0, "Pa", 0.0, 1000.0, "barometer RMS noise (Gazebo's; ~8.5 cm of height at 488 m)"
    )
    gps_pos_noise_h_m: float = _p(
        0.005,
        "m",
        0.0,
        100.0,
        "GPS horizontal white position noise per sample (1 sigma): an RTK receiver's "
        "sample-to-sample jitter; the error that matters is the correlated gps_pos_bias_*",
    )
    gps_pos_noise_v_m: float = _p(
        0.01, "m", 0.0, 100.0, "GPS vertical white position noise per sample (1 sigma)"
    )
    gps_pos_bias_h_m: float = _p(
        0.02,
        "m",
        0.0,
        100.0,
        "GPS horizontal correlated error, stationary 1 sigma per axis (first-order "
        "Gauss-Markov): an RTK-fixed receiver (1-2 cm CEP), what cm-level contact work "
        "outdoors flies with; a standalone receiver is ~1 m",
    )
    gps_pos_bias_v_m: float = _p(
        0.03,
        "m",
        0.0,
        100.0,
        "GPS vertical correlated error, stationary 1 sigma: 1.5 x the horizontal, the "
        "vacc / hacc ratio EKF2 assumes",
    )
    gps_pos_bias_tau_s: float = _p(
        60.0,
        "s",
        0.1,
        1.0e5,
        "correlation time of the GPS error (multipath and atmosphere change over minutes; the "
        "time Gazebo classic's gps plugin names)",
    )
    gps_vel_noise_m_s: float = _p(
        0.05, "m/s", 0.0, 10.0, "GPS velocity noise (1 sigma; a u-blox receiver's 0.05 m/s)"
    )
    gps_eph_m: float = _p(1.0, "m", 0.0, 100.0, "reported eph")
    gps_epv_m: float = _p(1.0, "m", 0.0, 100.0, "reported epv")
    gps_satellites: int = _p(10, "", 0, 40, "satellites_visible")
    mocap_noise_m: float = _p(0.001, "m", 0.0, 1.0, "motion-capture position noise")
    mocap_noise_rad: float = _p(0.002, "rad", 0.0, 1.0, "motion-capture attitude noise")


@dataclass(frozen=True)
class AutopilotConfig:
    """Gains and failsafes of the simulated PX4-flavoured autopilot.

    The one schema of its parameters: a ``px4`` name is the parameter MAVProxy and
    QGroundControl read and write over the PARAM protocol, in this unit and range
    (firmware_interface/autopilot/params.py builds its table from them).
    """

    # Geometric attitude control (Lee, Leok, McClamroch 2010), moments M = -kR eR - kW eW (x J).
    # Roll and pitch are stiff: pushing through the arm, a change of thrust is a body torque
    # about the tool tip that the attitude stiffness kR J turns into a roll error. Yaw stays
    # soft (the rotors' yaw authority is small). Tuning history: docs/PERFORMANCE.md.
    att_k_r: tuple[float, float, float] = _p(
        [240.0, 240.0, 20.0],
        "1/s^2",
        0.0,
        5000.0,
        "attitude error gain (scaled by J)",
        length=3,
        px4=("MC_ROLL_KR", "MC_PITCH_KR", "MC_YAW_KR"),
    )
    att_k_w: tuple[float, float, float] = _p(
        [32.0, 32.0, 8.0],
        "1/s",
        0.0,
        500.0,
        "angular rate error gain (scaled by J)",
        length=3,
        px4=("MC_ROLL_KW", "MC_PITCH_KW", "MC_YAW_KW"),
    )
    # The attitude integral k_I = ratio kW kR per axis (MC_*_KI: params.py). The loop
    # j s^3 + kW s^2 + kR s + kI is stable only for kI < kW kR / j, j the ratio of the true to
    # the modelled inertia, which pinned at the tool tip is (J + m_t r^2) / J, tens about roll:
    # the ratio stays well below 1 / j.
    att_k_i_ratio: float = _p(
        0.01, "", 0.0, 1.0, "attitude integral gain as a fraction of kW kR (per axis)"
    )
    att_i_limit: float = _p(
        0.3,
        "rad s",
        0.0,
        10.0,
        "bound of the attitude error integral (anti-windup)",
        px4="MC_ATT_I_LIM",
    )
    rate_max_dps: float = _p(360.0, "deg/s", 10.0, 3600.0, "body rate limit", px4="MC_RATE_MAX")
    tilt_max_deg: float = _p(
        45.0,
        "deg",
        5.0,
        89.0,
        "tilt limit of position / velocity control",
        px4="MPC_TILTMAX_AIR",
    )
    pos_kp: tuple[float, float, float] = _p(
        [1.5, 1.5, 2.0],
        "1/s",
        0.0,
        50.0,
        "position P gain (N, E, D)",
        length=3,
        px4=("MPC_X_P", "MPC_Y_P", "MPC_Z_P"),
    )
    vel_kp: tuple[float, float, float] = _p(
        [3.0, 3.0, 5.0],
        "1/s",
        0.0,
        100.0,
        "velocity P gain",
        length=3,
        px4=("MPC_X_VEL_P", "MPC_Y_VEL_P", "MPC_Z_VEL_P"),
    )
    vel_ki: tuple[float, float, float] = _p(
        [0.5, 0.5, 1.0],
        "1/s^2",
        0.0,
        100.0,
        "velocity I gain",
        length=3,
        px4=("MPC_X_VEL_I", "MPC_Y_VEL_I", "MPC_Z_VEL_I"),
    )
    vel_max_xy_m_s: float = _p(
        3.0,
        "m/s",
        0.1,
        20.0,
        "horizontal velocity limit of position control",
        px4="MPC_XY_VEL_MAX",
    )
    vel_max_z_m_s: float = _p(
        1.5, "m/s", 0.1, 10.0, "vertical velocity limit of position control", px4="MPC_Z_VEL_MAX"
    )
    hover_thrust: float = _p(
        0.0,
        "",
        0.0,
        1.0,
        "normalized hover thrust; 0 = computed from the vehicle",
        px4="MPC_THR_HOVER",
    )
    offboard_loss_timeout_s: float = _p(
        0.5, "s", 0.05, 30.0, "setpoint stream loss timeout", px4="COM_OF_LOSS_T"
    )
    # PX4's values 0-5: position, altitude, manual, return, land, hold; all but land hold here.
    offboard_loss_action: str = _p(
        "land",
        "",
        desc="failsafe after offboard loss",
        choices=("hold", "land"),
        px4="COM_OBL_RC_ACT",
        px4_enum=("hold", "hold", "hold", "hold", "land", "hold"),
    )
    land_speed_m_s: float = _p(0.7, "m/s", 0.05, 5.0, "descent speed in LAND", px4="MPC_LAND_SPEED")
    auto_disarm_s: float = _p(
        2.0, "s", 0.0, 60.0, "disarm after this long landed (0 = off)", px4="COM_DISARM_LAND"
    )
    preflight_disarm_s: float = _p(
        10.0,
        "s",
        0.0,
        600.0,
        "disarm after this long armed on the ground without a take-off (at least auto_disarm_s)",
        px4="COM_DISARM_PRFLT",
    )
    estimator_att_gain: float = _p(
        0.5, "1/s", 0.0, 50.0, "complementary attitude filter gain on accel/mag", px4="ATT_W_ACC"
    )
    estimator_pos_gain: tuple[float, float, float] = _p(
        [2.0, 1.0, 0.3],
        "",
        0.0,
        100.0,
        "position/velocity/accel-bias fusion gains (GPS or mocap)",
        length=3,
        px4=("EKF_POS_GAIN", "EKF_VEL_GAIN", "EKF_ABIAS_GAIN"),
    )
    control_rate_hz: float = _p(
        250.0, "Hz", 50.0, 2000.0, "attitude/rate loop rate (one per HIL_SENSOR)"
    )
    companion_lockstep: bool = _p(
        False,
        "",
        desc="hold each control period until the companion answered (set by the launcher)",
    )
    companion_pipeline: bool = _p(
        True,
        "",
        desc="companion lockstep pipelined: the setpoint answering a HIGHRES_IMU applies from "
        "the next HIGHRES_IMU tick, the sim running on while the companion computes (one "
        "companion period of latency); false: from the tick after it, the sim waiting",
    )
    sim_busy_polls: int = _p(
        100,
        "",
        0,
        100_000,
        "pipelined companion lockstep: non-blocking reads of the simulator link, each after a "
        "sched_yield, before the autopilot sleeps in select() for the next HIL_SENSOR "
        "(0: sleep at once)",
    )
    # Well below run.lockstep_timeout_s: when the companion dies the autopilot must give up on
    # it (and fly its failsafe) before the plant gives up on the autopilot.
    companion_timeout_s: float = _p(
        0.5, "s", 0.01, 60.0, "wall-clock wait for the companion before going on"
    )


@dataclass(frozen=True)
class ObserverConfig:
    """External wrench observer (PHYSICS.md "Interaction force estimation")."""

    kind: str = _p(
        "kalman", "", desc="observer feeding the force loop", choices=("kalman", "hybrid")
    )
    force_gain: float = _p(8.0, "rad/s", 0.1, 200.0, "hybrid observer force bandwidth K_F")
    torque_gain: float = _p(8.0, "rad/s", 0.1, 200.0, "hybrid observer torque bandwidth K_T")
    q_force: float = _p(4.0, "N^2/s", 1e-6, 1e4, "Kalman process noise of the force random walk")
    q_torque: float = _p(
        0.04, "(N m)^2/s", 1e-8, 1e4, "Kalman process noise of the torque random walk"
    )
    q_velocity: float = _p(1e-4, "(m/s)^2/s", 1e-10, 1e2, "Kalman process noise on velocity")
    q_rate: float = _p(1e-4, "(rad/s)^2/s", 1e-10, 1e2, "Kalman process noise on angular rate")
    r_accel: float = _p(4e-4, "(m/s^2)^2", 1e-10, 1e2, "accelerometer measurement variance")
    r_velocity: float = _p(2.5e-3, "(m/s)^2", 1e-10, 1e2, "velocity measurement variance")
    r_gyro: float = _p(1e-6, "(rad/s)^2", 1e-12, 1e2, "gyro measurement variance")
    calibration_s: float = _p(
        2.0, "s", 0.0, 30.0, "hover calibration that removes the constant bias"
    )


@dataclass(frozen=True)
class CompanionConfig:
    """The paper's controller (Sec. IV) and the companion loop."""

    control_rate_hz: float = _p(50.0, "Hz", 5.0, 250.0, "offboard setpoint / control rate")
    z_kp: float = _p(6.0, "N/m", 0.0, 100.0, "altitude P gain k_p (force per metre)")
    z_kd: float = _p(4.0, "N s/m", 0.0, 100.0, "altitude D gain k_d")
    z_ki: float = _p(1.0, "N/(m s)", 0.0, 100.0, "altitude I gain (free flight only)")
    xy_kp: float = _p(
        2.0, "1/s^2", 0.0, 50.0, "horizontal position gain (tilt per metre, free flight)"
    )
    xy_kd: float = _p(2.5, "1/s", 0.0, 50.0, "horizontal velocity gain (free flight)")
    # In contact the tip is held by the surface (friction), so an altitude P term there holds
    # nothing but injects the altitude estimate's error (GPS/baro fusion: +-2 cm over seconds =
    # +-0.12 N of thrust at z_kp 6, 7 % of case 3's force and more under a shallow ceiling,
    # where the force takes the whole thrust change: a 4 s force wander identical for any
    # attitude gains). Only damping stays. On a frictionless surface (surface.friction 0) the
    # altitude loop must hold the tangential position: set these to z_kp / z_kd there.
    z_kp_contact: float = _p(
        0.0, "N/m", 0.0, 100.0, "altitude P gain in contact (the surface holds the tip)"
    )
    z_kd_contact: float = _p(1.0, "N s/m", 0.0, 100.0, "altitude D gain in contact")
    force_kp: float = _p(0.5, "", 0.0, 20.0, "force loop K_pf")
    # Pinned at the tip a thrust change is also a torque about the tip (lever ~0.4-0.5 m) on
    # the lightly damped roll pivot (2.8 rad/s, inertia ~31x), and the force's rate is that
    # pivot's rate x dF/dphi, so the derivative on the estimate damps it. Per control step
    # K_df / (tau + dt) = 0.5 (filter tau 0.1 s, controller.FORCE_D_FILTER_S) times
    # dF/dT <= 0.9 stays below 1. Tuning history: docs/PERFORMANCE.md, companion.
    force_kd: float = _p(0.06, "s", 0.0, 5.0, "force loop K_df")
    force_ki: float = _p(1.5, "1/s", 0.0, 50.0, "force loop K_if")
    force_i_limit_n: float = _p(2.0, "N", 0.0, 50.0, "anti-windup bound on the force integral term")
    # Low: after the first touch the approach's position loop builds its push at only
    # ~m_t xy_kp v = 0.23 N/s, so the switch comes threshold / (0.23 N/s) after the touch; still
    # well above the Kalman estimate's free-flight error (~0.02 N RMS), and the switch needs
    # CONTACT_SAMPLES (3) estimates in a row over it.
    contact_threshold_n: float = _p(
        0.15, "N", 0.01, 20.0, "estimated force that switches to the interaction controller"
    )
    tilt_max_deg: float = _p(
        35.0, "deg", 5.0, 80.0, "tilt limit of the companion's free-flight control"
    )
    observer: ObserverConfig = field(default_factory=ObserverConfig)


@dataclass(frozen=True)
class MissionConfig:
    roll_deg: float | None = _p(
        None, "deg", -89.0, 89.0, "desired roll phi_d (sign of beta)", optional=True
    )
    force_n: float | None = _p(None, "N", 0.0, 100.0, "desired contact force f_E^d", optional=True)
    takeoff_alt_m: float = _p(1.0, "m", 0.2, 50.0, "take-off height")
    approach_standoff_m: float = _p(
        0.3, "m", 0.05, 5.0, "approach start, this far from contact along the normal"
    )
    approach_speed_m_s: float = _p(0.15, "m/s", 0.01, 2.0, "approach speed along the normal")
    hold_s: float = _p(6.0, "s", 0.5, 600.0, "interaction hold time")
    retreat_m: float = _p(0.4, "m", 0.05, 5.0, "retreat distance along the normal")
    force_limit_n: float = _p(15.0, "N", 0.1, 100.0, "abort above this estimated force")
    contact_timeout_s: float = _p(
        12.0, "s", 1.0, 600.0, "abort when no contact within this approach time"
    )
    approach_guard_m: float = _p(
        0.5,
        "m",
        0.0,
        5.0,
        "the guarded approach goes at most this far past the planned contact along the normal",
    )
    free_air_force_max_n: float = _p(
        1.5,
        "N",
        0.05,
        50.0,
        "abort before the approach when the hover calibration finds a larger force in free air "
        "(a thrust map or mass that disagrees with the hover)",
    )
    joint_rate_dps: float = _p(
        30.0,
        "deg/s",
        1.0,
        360.0,
        "SET_JOINT ramps the joint command at this rate: a step swings the arm at the servo's "
        "limit, and the reaction and the CoG shift throw the vehicle sideways",
    )
    setpoint_lead_s: float = _p(
        1.0, "s", 0.5, 10.0, "setpoints stream this long before the mode switch"
    )
    arm_not_before_s: float = _p(
        0.0,
        "s",
        0.0,
        60.0,
        "ARM asks no earlier than this sim time: the firmware's estimator settles on the ground",
    )
    max_thrust_fraction: float = _p(
        0.9, "", 0.1, 1.0, "refuse a pose needing more of the maximum thrust"
    )


#: run.duration_s where the scenario leaves it unset, by autopilot: its start-up and the mission
#: fit with room to spare (udt-autopilot arms at once and the mission takes about 30 s of sim
#: time; PX4 arms about 17 s after boot; ArduPilot's GPS lock and EKF3 take about 40 s)
DEFAULT_DURATION_S = {"sim": 40.0, "px4": 90.0, "ardupilot": 150.0}


@dataclass(frozen=True)
class RunConfig:
    duration_s: float | None = _p(
        None,
        "s",
        1.0,
        3600.0,
        "sim time limit of the run (unset: 40 s on udt-autopilot, 90 s on PX4, 150 s on ArduPilot)",
        optional=True,
    )
    seed: int = _p(1, "", 0, 2**31 - 1, "seed of every random generator")
    sim_port: int = _p(4560, "", 1, 65535, "PX4 simulator TCP port (plant listens)")
    json_port: int = _p(9002, "", 1, 65535, "ArduPilot JSON UDP port (plant listens)")
    offboard_port: int = _p(14540, "", 1, 65535, "offboard UDP port (companion listens)")
    mocap_port: int = _p(
        14560, "", 1, 65535, "motion-capture UDP port (companion listens, the plant sends)"
    )
    gcs_port: int = _p(14550, "", 1, 65535, "GCS UDP port")
    lockstep_timeout_s: float = _p(
        3.0, "s", 0.01, 600.0, "wall-clock wait for an autopilot answer before the plant stops"
    )
    speed: float = _p(1.0, "", 0.01, 1000.0, "real-time speed factor when paced")
    lockstep: bool = _p(True, "", desc="unpaced lockstep (as fast as the programs allow)")
    record: bool = _p(True, "", desc="write a Rerun recording")
    record_rate_hz: float = _p(50.0, "Hz", 1.0, 1000.0, "rate of time-series records")

    def duration_for(self, autopilot: str) -> float:
        """The sim-time limit of a run against autopilot ("sim", "px4" or "ardupilot")."""
        return DEFAULT_DURATION_S[autopilot] if self.duration_s is None else self.duration_s


@dataclass(frozen=True)
class Scenario:
    name: str = _p("default", "", desc="scenario name")
    case: int | None = _p(
        None, "", 1, 6, "paper case number when this is one of Table I", optional=True
    )
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    companion: CompanionConfig = field(default_factory=CompanionConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    run: RunConfig = field(default_factory=RunConfig)

    @property
    def mass_total_kg(self) -> float:
        return self.vehicle.mass_body_kg + self.arm.mass_kg

    @property
    def substeps(self) -> int:
        """Physics steps per HIL_SENSOR period."""
        return round(self.physics.rate_hz / self.sensors.imu_rate_hz)

    def replace(self, **sections: Any) -> Scenario:
        """A copy with whole sections or top-level values replaced, re-validated."""
        return _validate(dataclasses.replace(self, **sections))

    def override(self, dotted: Mapping[str, Any]) -> Scenario:
        """A copy with values given by dotted keys ("surface.beta_deg": -45), re-validated."""
        data = to_dict(self)
        for key, value in dotted.items():
            parts = key.split(".")
            node = data
            for part in parts[:-1]:
                if part not in node or not isinstance(node[part], dict):
                    raise ScenarioError(key, value, "no such section")
                node = node[part]
            node[parts[-1]] = value
        return scenario_from_dict(data)


# ---------------------------------------------------------------------------------------------
# Loading and validation

T = TypeVar("T")


def _check_scalar(key: str, value: Any, tname: str, meta: Mapping[str, Any]) -> Any:
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    rng = _range_text(meta)
    if "bool" in tname and "tuple" not in tname:
        if not isinstance(value, bool):
            raise ScenarioError(key, value, "expected true or false")
        return value
    if tname.startswith("str"):
        if not isinstance(value, str):
            raise ScenarioError(key, value, f"expected a string, one of {choices}")
        if choices and value not in choices:
            raise ScenarioError(key, value, f"expected one of {', '.join(choices)}")
        return value
    if tname.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(key, value, f"expected an integer in {rng}")
    elif isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(key, value, f"expected a number in {rng}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(key, value, f"expected a finite number in {rng}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ScenarioError(key, value, f"valid range is {rng}")
    return float(value) if tname.startswith("float") else value


def _range_text(meta: Mapping[str, Any]) -> str:
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    lo, hi = meta.get("min"), meta.get("max")
    return f"[{lo}, {hi}]{unit}"


def _check_value(key: str, value: Any, f: dataclasses.Field[Any]) -> Any:
    meta = f.metadata
    if value is None:
        if meta.get("optional"):
            return None
        raise ScenarioError(key, value, "a value is required")
    length = meta.get("length")
    if length is not None:
        if not isinstance(value, list | tuple) or len(value) != length:
            raise ScenarioError(
                key, value, f"expected a list of {length} values, each in {_range_text(meta)}"
            )
        tname = str(f.type)
        if "bool" in tname:
            for i, v in enumerate(value):
                if not isinstance(v, bool):
                    raise ScenarioError(f"{key}[{i}]", v, "expected true or false")
            return tuple(value)
        return tuple(_check_scalar(f"{key}[{i}]", v, "float", meta) for i, v in enumerate(value))
    return _check_scalar(key, value, str(f.type), meta)


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    if not isinstance(data, Mapping):
        raise ScenarioError(prefix.rstrip("."), data, "expected a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            raise ScenarioError(
                f"{prefix}{key}", data[key], f"unknown key; valid keys: {', '.join(fields)}"
            )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        value = data[name]
        sub = _section_type(f)
        if sub is not None:
            kwargs[name] = _build(sub, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_value(f"{prefix}{name}", value, f)
    return cls(**kwargs)


def _section_type(f: dataclasses.Field[Any]) -> type | None:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
    return _SECTIONS.get(str(t))


_SECTIONS: dict[str, type] = {
    c.__name__: c
    for c in (
        VehicleConfig,
        ArmConfig,
        SurfaceConfig,
        WorldConfig,
        PhysicsConfig,
        SensorsConfig,
        AutopilotConfig,
        ObserverConfig,
        CompanionConfig,
        MissionConfig,
        RunConfig,
    )
}


#: The slowest motion-capture stream a mocap-positioned run accepts.
MOCAP_MIN_RATE_HZ = 20.0


def _validate(s: Scenario) -> Scenario:
    """Checks that span several values."""
    ratio = s.physics.rate_hz / s.sensors.imu_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(
            "physics.rate_hz",
            s.physics.rate_hz,
            f"must be a whole multiple of sensors.imu_rate_hz = {s.sensors.imu_rate_hz}",
        )
    ctl = s.sensors.imu_rate_hz / s.companion.control_rate_hz
    if abs(ctl - round(ctl)) > 1e-9:
        raise ScenarioError(
            "companion.control_rate_hz",
            s.companion.control_rate_hz,
            f"must divide sensors.imu_rate_hz = {s.sensors.imu_rate_hz} (one setpoint every N ticks)",
        )
    if s.arm.cog_m > s.arm.length_m:
        raise ScenarioError(
            "arm.cog_m", s.arm.cog_m, f"must not exceed arm.length_m = {s.arm.length_m}"
        )
    if s.sensors.position_source == "mocap" and s.sensors.mocap_rate_hz < MOCAP_MIN_RATE_HZ:
        raise ScenarioError(
            "sensors.mocap_rate_hz",
            s.sensors.mocap_rate_hz,
            f"sensors.position_source = mocap needs at least {MOCAP_MIN_RATE_HZ:g} Hz (ArduPilot "
            "calls a pose stream unhealthy after 300 ms; PX4's EKF2 wants tens of Hz)",
        )
    if s.mission.roll_deg is not None and s.mission.force_n is not None:
        raise ScenarioError(
            "mission.force_n",
            s.mission.force_n,
            "give mission.roll_deg or mission.force_n, not both",
        )
    return s


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Build and validate a scenario from a nested mapping (a parsed TOML document)."""
    return _validate(_build(Scenario, data, ""))


def to_dict(obj: Any) -> dict[str, Any]:
    """The scenario as a nested dict of plain values (TOML / JSON friendly)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def load_scenario(path: str | Path) -> Scenario:
    """Load a scenario TOML file. A file may name a base with ``base = "case3"``."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError("scenario", str(p), "file not found") from None
    except IsADirectoryError:
        raise ScenarioError("scenario", str(p), "is a directory, not a TOML file") from None
    except PermissionError:
        raise ScenarioError("scenario", str(p), "not readable (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError("scenario", str(p), f"not UTF-8 text (TOML is): {exc.reason}") from None
    except OSError as exc:
        raise ScenarioError("scenario", str(p), f"cannot be read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("scenario", str(p), f"not valid TOML: {exc}") from None
    return _with_base(data)


def _with_base(data: dict[str, Any]) -> Scenario:
    base = data.pop("base", None)
    if base is None:
        return scenario_from_dict(data)
    if not isinstance(base, str):
        raise ScenarioError("base", base, "expected a scenario name such as 'case3'")
    merged = _merge(_named_dict(base), data)
    return scenario_from_dict(merged)


def _merge(a: dict[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _named_dict(name: str) -> dict[str, Any]:
    res = resources.files("firmware_interface") / "scenarios" / f"{name}.toml"
    if not res.is_file():
        raise ScenarioError(
            "base", name, f"no such named scenario; known: {', '.join(named_scenarios())}"
        )
    data = tomllib.loads(res.read_text())
    data.pop("base", None)
    return data


def named_scenarios() -> list[str]:
    folder = resources.files("firmware_interface") / "scenarios"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def case_numbers() -> range:
    return range(1, 7)


def load_case(n: int) -> Scenario:
    """The paper's Table I case n (1..6) as a scenario."""
    if isinstance(n, bool) or not isinstance(n, int) or n not in case_numbers():
        raise ScenarioError("case", n, "valid range is [1, 6] (the paper's Table I)")
    return scenario_from_dict(_named_dict(f"case{n}"))


def resolve(case: int | None = None, scenario: str | Path | None = None) -> Scenario:
    """The scenario named on a command line (``--case N`` or ``--scenario FILE``); default case 3."""
    if case is not None and scenario is not None:
        raise ScenarioError("case", case, "give --case or --scenario, not both")
    if scenario is not None:
        return load_scenario(scenario)
    return load_case(3 if case is None else case)


def schema_rows() -> list[tuple[str, str, str, str, str]]:
    """(key, default, unit, range, description) for every parameter, for docs and --help."""
    rows: list[tuple[str, str, str, str, str]] = []

    def walk(obj: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
                continue
            m = f.metadata
            rng = "" if m.get("min") is None else f"[{m['min']}, {m['max']}]"
            if isinstance(v, bool) or (isinstance(v, tuple) and v and isinstance(v[0], bool)):
                rng = "true|false"
            if m.get("choices"):
                rng = "|".join(m["choices"])
            rows.append((f"{prefix}{f.name}", repr(v), m.get("unit", ""), rng, m.get("desc", "")))

    walk(Scenario(), "")
    return rows
