"""The simulated autopilot as a steppable object (docs/INTERFACES.md; PROTOCOLS.md sections 1,
2, 5): it steps on the simulator frames it is given (``process``); a process drives it with
``autopilot.loop.serve``, the in-process stack with ``pump``.

One HIL_SENSOR = one tick: estimator -> commander -> controllers -> mixer ->
HIL_ACTUATOR_CONTROLS -> telemetry streams. The clock is HIL_SENSOR.time_usec (every stream's
time_boot_ms is time_usec // 1000). With companion lockstep the loop, once a first
SET_ATTITUDE_TARGET has arrived, waits after each tick that sent HIGHRES_IMU until the
companion's setpoint stamped with that tick's milliseconds has arrived (or a wall-clock timeout
gives up) before it takes the next HIL_SENSOR, which makes whole runs deterministic.

The plant's truth (HIL_STATE_QUATERNION) is only compared with the estimate for the record
and the exit report; control never reads it.
"""

from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_interface import frames
from firmware_interface.autopilot import commander as cmdr
from firmware_interface.autopilot import offboard_api as oa
from firmware_interface.autopilot.commander import Commander
from firmware_interface.autopilot.control import (
    AttitudeController,
    PositionController,
    rot9_from_b3_yaw,
)
from firmware_interface.autopilot.estimator import (
    AttitudeEstimator,
    BootCalibration,
    PositionEstimator,
    quat_to_rot9,
)
from firmware_interface.autopilot.mixer import Mixer
from firmware_interface.autopilot.offboard_api import (
    GCS_RATES_HZ,
    M_HIGHRES_IMU,
    ONBOARD_RATES_HZ,
    W_NAMED_VALUE_FLOAT,
    OffboardServer,
)
from firmware_interface.autopilot.params import AutopilotParams
from firmware_interface.autopilot.sim_side import SimConnection
from firmware_interface.mavlink import Link, wall_clock
from firmware_interface.px4_sim import Frame, HilSensor, SensorFields
from firmware_interface.scenario import Scenario
from firmware_interface.signing import SigningConfig
from firmware_interface.tap import Tap

__all__ = ["Autopilot", "OffboardSetpoint"]

_MSG_HIL_SENSOR = mav.MAVLINK_MSG_ID_HIL_SENSOR
_MSG_HIL_GPS = mav.MAVLINK_MSG_ID_HIL_GPS
_MSG_HIL_STATE_QUATERNION = mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
_MSG_NAMED_VALUE_FLOAT = mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
_OFFBOARD = cmdr.OFFBOARD
_ARMED_IDLE = 0.001  # motor command at armed idle, as seen from PX4 SITL (PROTOCOLS.md s. 1)
_SENSOR_STALE_US = 500_000
# A HIL_SENSOR more than this after the last one is a jump, not a step (the plant steps by its
# sensor period, a few ms); one at or before the last goes back. Either is dropped and counted.
SENSOR_MAX_STEP_US = 1_000_000
# fields_updated groups as plain ints (IntFlag operations cost microseconds per tick)
_F_ACCEL = int(SensorFields.ACCEL)
_F_GYRO = int(SensorFields.GYRO)
_F_MAG = int(SensorFields.MAG)
_F_BARO = int(SensorFields.ABS_PRESSURE)
_ALIGN_MIN_S = 2.0  # initial fast alignment before arming is allowed
_FAILSAFE_TILT_RAD = math.radians(25.0)  # gentle braking in the failsafe modes (< 30 deg)
_RECORD_US = 20_000  # 50 Hz records
_RENDEZVOUS_S = 60.0  # wall: a companion process start-up (imports, observers) on a busy machine
# wall: the companion listens (udpin) and cannot announce itself, so the offer is repeated; each
# interval is start-up the run may lose after the companion is ready (two small datagrams each)
_RENDEZVOUS_RESEND_S = 0.05
# The plant's per-tick messages unpacked with one precomputed struct each (wire order of the
# common dialect, PROTOCOLS.md section 1) rather than px4_sim.decode's name -> value dicts.
_SENSOR_UNPACK = struct.Struct(mav.MAVLink_hil_sensor_message.unpacker.format).unpack_from
_GPS_UNPACK = struct.Struct(mav.MAVLink_hil_gps_message.unpacker.format).unpack_from
_GPS_NAMES = tuple(mav.MAVLink_hil_gps_message.ordered_fieldnames)  # no arrays: one value each
_TRUTH_UNPACK = struct.Struct(mav.MAVLink_hil_state_quaternion_message.unpacker.format).unpack_from
_NVF_UNPACK = struct.Struct(mav.MAVLink_named_value_float_message.unpacker.format).unpack_from
_ARM_JOINT = b"ARM_JOINT"
_IGNORE_ROLL_RATE = mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
_IGNORE_PITCH_RATE = mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
_IGNORE_YAW_RATE = mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
_USE_THRUST_BODY = 32  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET: the pinned pymavlink lacks it
_IGNORE_THRUST = mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
_IGNORE_ATTITUDE = mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


@dataclass
class OffboardSetpoint:
    """The last offboard setpoint (NED / FRD), as PX4 keeps it between messages."""

    kind: str = "none"  # "attitude" | "position"
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rates: tuple[float | None, float | None, float | None] = (None, None, None)
    thrust: float | None = None
    use_attitude: bool = True
    pos: tuple[float | None, float | None, float | None] = (None, None, None)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float | None = None


class Autopilot:
    def __init__(
        self,
        scenario: Scenario,
        *,
        lockstep_companion: bool = False,
        record_to: str | None = None,
        out: Any = None,
    ) -> None:
        sc = scenario
        self.sc = sc
        self.out = out if out is not None else sys.stdout
        self.params = AutopilotParams.from_scenario(sc)
        g = sc.world.gravity_m_s2
        self.g = g
        w = sc.world
        self.att = AttitudeEstimator(w.mag_field_ned_gauss, g, self.params.est_att_gain)
        self.pos = PositionEstimator(
            w.home_lat_deg, w.home_lon_deg, w.home_alt_m, g, self.params.est_pos_gain
        )
        self.cal = BootCalibration(g)
        self.acc_frd = (0.0, 0.0, -g)
        self.mixer = Mixer(sc.vehicle)
        self.commander = Commander(self.params)
        J = _inertia_with_arm(sc)
        self.att_ctl = AttitudeController(J, self.params)
        self.pos_ctl = PositionController(sc.mass_total_kg, self.mixer.thrust_max_n, g, self.params)
        self.lockstep_companion = lockstep_companion or sc.autopilot.companion_lockstep
        self.companion_pipeline = sc.autopilot.companion_pipeline
        self.sim_busy_polls = sc.autopilot.sim_busy_polls
        self.companion_timeout_s = sc.autopilot.companion_timeout_s
        self.tap = Tap(record_to, source="autopilot")
        # state
        self.t_us = 0
        self.t_ms = 0
        self.last_t_us: int | None = None
        self.R: tuple[float, ...] = quat_to_rot9(self.att.q)
        self.sensor_wire: tuple[Any, ...] | None = None  # the last HIL_SENSOR's wire values
        self._arm_channel = sc.arm.channel
        self._hover_u = self.pos_ctl.hover_u  # this tick's (PARAM_SET may change it)
        # the offboard attitude setpoint's rotation and rates, converted once per setpoint
        self._sp_q: tuple[float, ...] | None = None
        self._sp_R: tuple[float, ...] = self.R
        self._sp_rates: tuple[float | None, ...] | None = None
        self._sp_omega = (0.0, 0.0, 0.0)
        self._dt_nominal = 1.0 / sc.sensors.imu_rate_hz
        self.last_gps: dict[str, Any] | None = None
        self.sensor_seen_us = {
            "accel": -(1 << 62),
            "gyro": -(1 << 62),
            "mag": -(1 << 62),
            "baro": -(1 << 62),
        }
        self.home_ned = [0.0, 0.0, 0.0]
        self.home_set = False
        self.sp = OffboardSetpoint()
        self.R_d: tuple[float, ...] = self.R
        self.omega_d = (0.0, 0.0, 0.0)
        self.thrust_u = 0.0
        self.hold_pos: list[float] = [0.0, 0.0, 0.0]
        self.hold_yaw = 0.0
        self._mode_seen: cmdr.Mode | None = None
        self.servo = 0.0
        self.motors = [0.0, 0.0, 0.0, 0.0]
        self.controls = [0.0] * 16
        self.arm_joint_rad: float | None = None
        self.relay: list[Any] = []
        self.ticks = 0
        self.sensor_dropped = 0  # HIL_SENSOR with a time jump or a non-finite IMU value
        # companion lockstep
        self.companion_stamp_ms = -1
        self.companion_active = False
        # pipelined companion lockstep: the HIGHRES_IMU stamp whose answer the next HIGHRES_IMU
        # tick waits for (None: nothing outstanding)
        self._await_ms: int | None = None
        self.companion_timeouts = 0
        self._counter_base: dict[str, dict[str, int]] = {}
        # estimator error against truth (report only)
        self.truth_q: tuple[float, float, float, float] | None = None
        self.truth_pos: list[float] | None = None
        self.err_att_sq = 0.0
        self.err_pos_sq = 0.0
        self.err_n = 0
        self._last_record_us = -(1 << 62)
        self._last_counters_us = -(1 << 62)
        self.servers: list[OffboardServer] = []
        self.sim: SimConnection | None = None

    # ---- wiring ----------------------------------------------------------------------------

    def attach(self, link: Link, name: str, gcs: bool = False) -> OffboardServer:
        srv = OffboardServer(self, link, GCS_RATES_HZ if gcs else ONBOARD_RATES_HZ, name)
        self.servers.append(srv)
        return srv

    # ---- commands from the offboard API -----------------------------------------------------

    def arming_checks(self) -> tuple[bool, str]:
        t = self.t_us
        for name, seen in self.sensor_seen_us.items():
            if t - seen > _SENSOR_STALE_US:
                return False, f"{name} sensor missing"
        if not self.cal.done:
            return False, "sensor calibration running"
        if not self.att.initialized or self.att.align_time_s < _ALIGN_MIN_S:
            return False, "attitude estimate not aligned"
        if not self.pos.converged:
            return False, "position estimate not converged"
        if self.pos.gps_fix < 3 and self.pos.last_gps_us >= 0:
            return False, "no 3D GPS fix"
        return True, "ok"

    def sensor_health_bits(self) -> int:
        t = self.t_us
        bits = 0
        s = self.sensor_seen_us
        if t - s["gyro"] <= _SENSOR_STALE_US:
            bits |= oa.S_GYRO
        if t - s["accel"] <= _SENSOR_STALE_US:
            bits |= oa.S_ACCEL
        if t - s["mag"] <= _SENSOR_STALE_US:
            bits |= oa.S_MAG
        if t - s["baro"] <= _SENSOR_STALE_US:
            bits |= oa.S_ABS_PRESSURE
        if self.pos.gps_fix >= 3 and t - self.pos.last_gps_us <= 1_000_000:
            bits |= oa.S_GPS
        if self.att.initialized:
            bits |= oa.S_AHRS
        return bits

    def cmd_arm(self, force: bool) -> tuple[bool, str]:
        ok, why = self.arming_checks()
        res = self.commander.arm(self.t_us, ok, why, force)
        if res[0]:
            self.att.fast_align = False
            self.att.set_gain(self.params.est_att_gain)
            self.home_ned = list(self.pos.pos)
            self.home_set = True
            self._reset_controllers()
        return res

    def cmd_set_mode(self, mode: cmdr.Mode) -> tuple[bool, str]:
        return self.commander.set_mode(mode, self.t_us)

    def cmd_set_actuator(self, p: tuple[float, ...]) -> None:
        i = self.sc.arm.offboard_actuator_index - 1
        v = p[i]
        if not math.isnan(v):
            self.servo = max(-1.0, min(1.0, float(v)))

    def on_params_changed(self) -> None:
        self.att.set_gain(self.params.est_att_gain) if not self.att.fast_align else None
        k = self.params.est_pos_gain
        self.pos.k_pos, self.pos.k_vel, self.pos.k_bias = k[0], k[1], k[2]

    def on_external_position(self, pos_ned: tuple[float, float, float]) -> None:
        """A motion-capture position (NED, m) from the offboard link, at the sample's arrival."""
        self.pos.mocap(self.t_us, pos_ned, 1.0 / max(1.0, self.sc.sensors.mocap_rate_hz))
        if not self.home_set and self.pos.converged:
            self.home_ned = list(self.pos.pos)

    def on_attitude_target(self, msg: Any) -> None:
        tm = msg.type_mask
        sp = self.sp
        sp.kind = "attitude"
        sp.use_attitude = not tm & _IGNORE_ATTITUDE
        if sp.use_attitude:
            q = msg.q
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if n > 1e-6 and math.isfinite(n):
                sp.q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        sp.rates = (
            None if tm & _IGNORE_ROLL_RATE else msg.body_roll_rate,
            None if tm & _IGNORE_PITCH_RATE else msg.body_pitch_rate,
            None if tm & _IGNORE_YAW_RATE else msg.body_yaw_rate,
        )
        if not tm & _IGNORE_THRUST:
            thr = -msg.thrust_body[2] if tm & _USE_THRUST_BODY else msg.thrust
            if math.isfinite(thr):
                sp.thrust = max(0.0, min(1.0, float(thr)))
        t_sp = self.t_us
        if self.lockstep_companion and 0 < msg.time_boot_ms * 1000 <= t_sp:
            # In companion lockstep the stamp is our own sim time (docs/INTERFACES.md): use it,
            # so when a setpoint arrived relative to the racing sim does not matter.
            t_sp = msg.time_boot_ms * 1000
        self.commander.on_setpoint(t_sp)
        if msg.time_boot_ms > self.companion_stamp_ms:
            self.companion_stamp_ms = msg.time_boot_ms
        if self.lockstep_companion and not self.companion_active:
            self.companion_active = True

    def on_position_target(self, msg: Any) -> None:
        tm = msg.type_mask
        sp = self.sp
        sp.kind = "position"
        sp.pos = (
            None if tm & 1 else msg.x,
            None if tm & 2 else msg.y,
            None if tm & 4 else msg.z,
        )
        sp.vel = (
            0.0 if tm & 8 else msg.vx,
            0.0 if tm & 16 else msg.vy,
            0.0 if tm & 32 else msg.vz,
        )
        sp.acc = (
            0.0 if tm & 64 else msg.afx,
            0.0 if tm & 128 else msg.afy,
            0.0 if tm & 256 else msg.afz,
        )
        sp.yaw = None if tm & 1024 else msg.yaw
        self.commander.on_setpoint(self.t_us)

    # ---- the plant side --------------------------------------------------------------------

    def handle_frame(self, f: Frame) -> bool:
        """One frame from the plant; True when it was a HIL_SENSOR (a tick ran)."""
        mid = f.msgid
        if mid == _MSG_HIL_SENSOR:
            return self.tick(f.payload)
        if mid == _MSG_HIL_GPS:
            self._on_gps(dict(zip(_GPS_NAMES, _GPS_UNPACK(f.payload), strict=True)))
        elif mid == _MSG_HIL_STATE_QUATERNION:
            # the plant's truth of this tick (it follows the tick's HIL_SENSOR): compared with
            # the estimate of the same sim time, for the report only
            self._on_truth(_TRUTH_UNPACK(f.payload))
        elif mid == _MSG_NAMED_VALUE_FLOAT:
            _, value, name = _NVF_UNPACK(f.payload)
            if name.split(b"\x00", 1)[0] == _ARM_JOINT:
                self.arm_joint_rad = value
                # relayed as the flat wire tuple of NAMED_VALUE_FLOAT (offboard_api frames it)
                self.relay.append((W_NAMED_VALUE_FLOAT, (self.t_ms, value, _ARM_JOINT)))
        return False

    def _on_gps(self, m: dict[str, Any]) -> None:
        self.last_gps = m
        vel = None
        if m["vn"] != 0 or m["ve"] != 0 or m["vd"] != 0 or m["vel"] != 65535:
            vel = (m["vn"] * 0.01, m["ve"] * 0.01, m["vd"] * 0.01)
        if vel is not None and m["fix_type"] >= 3:
            self.att.gps_velocity(self.t_us, vel, self.g)
        if self.sc.sensors.position_source == "mocap":
            return  # as PX4 with EKF2_GPS_CTRL 0: the position comes from the mocap pose
        self.pos.gps(
            self.t_us,
            m["lat"] * 1e-7,
            m["lon"] * 1e-7,
            m["alt"] * 1e-3,
            vel,
            m["fix_type"],
            m["satellites_visible"],
        )
        if not self.home_set and self.pos.converged:
            self.home_ned = list(self.pos.pos)

    def _on_truth(self, v: tuple[Any, ...]) -> None:
        """HIL_STATE_QUATERNION's wire values: time_usec, attitude_quaternion[4], the rates,
        lat, lon, alt, ..."""
        tq = self.truth_q = (v[1], v[2], v[3], v[4])
        p = frames.geodetic_to_ned(v[8] * 1e-7, v[9] * 1e-7, v[10] * 1e-3, *self.pos.home)
        tp = self.truth_pos = [float(p[0]), float(p[1]), float(p[2])]
        e = self.att.q
        d = abs(e[0] * tq[0] + e[1] * tq[1] + e[2] * tq[2] + e[3] * tq[3])
        ang = 2.0 * math.acos(min(1.0, d))
        pp = self.pos.pos
        e2 = (pp[0] - tp[0]) ** 2 + (pp[1] - tp[1]) ** 2 + (pp[2] - tp[2]) ** 2
        if self.commander.armed:
            self.err_att_sq += ang * ang
            self.err_pos_sq += e2
            self.err_n += 1
        tap = self.tap
        if tap.enabled:  # at the truth's rate (HIL_STATE_INTERVAL_US), stamped with its tick
            tap.log_many(
                self.t_us,
                (
                    ("autopilot/est/att_err_deg", math.degrees(ang)),
                    ("autopilot/est/pos_err_m", math.sqrt(e2)),
                ),
            )

    @property
    def last_sensor(self) -> HilSensor | None:
        """The last HIL_SENSOR (built on demand: the tick keeps the raw wire values)."""
        v = self.sensor_wire
        if v is None:
            return None
        return HilSensor(v[0], v[1:4], v[4:7], v[7:10], v[10], v[11], v[12], v[13], v[14], v[15])

    def tick(self, payload: bytes) -> bool:
        """One HIL_SENSOR: estimate, control, answer. False when it was dropped (counted): a
        time at or before the last one or more than SENSOR_MAX_STEP_US after it, or a
        non-finite IMU value."""
        # HIL_SENSOR wire values: time_usec, acc[3], gyro[3], mag[3], abs_pressure,
        # diff_pressure, pressure_alt, temperature, fields_updated, id (unpack_from: a payload
        # longer than this dialect knows gives its fields only)
        v = _SENSOR_UNPACK(payload)
        t = v[0]
        last = self.last_t_us
        if (last is not None and not 0 < t - last <= SENSOR_MAX_STEP_US) or not all(
            map(math.isfinite, v[1:7])
        ):
            self.sensor_dropped += 1
            return False
        self.sensor_wire = v
        dt = self._dt_nominal if last is None else (t - last) * 1e-6
        if dt > 0.05:  # (the guard above leaves dt > 0)
            dt = self._dt_nominal
        self.last_t_us = t
        self.t_us = t
        self.t_ms = t // 1000
        self.ticks += 1
        fu = v[14]
        seen = self.sensor_seen_us
        if fu & _F_ACCEL:
            seen["accel"] = t
        if fu & _F_GYRO:
            seen["gyro"] = t
        mag = None
        if fu & _F_MAG:
            seen["mag"] = t
            mag = (v[7], v[8], v[9])
        acc = (v[1], v[2], v[3])
        gyro = (v[4], v[5], v[6])
        cal = self.cal
        c = self.commander
        att = self.att
        if not cal.done and not c.armed and cal.add(t, acc, gyro):
            att.bias = list(cal.gyro_bias)
            att.initialized = False  # re-align from the calibrated accelerometer
        elif cal.done and cal.enabled and not c.armed and c.landed:
            b = att.bias
            if abs(gyro[0] - b[0]) + abs(gyro[1] - b[1]) + abs(gyro[2] - b[2]) < 0.02:  # at rest
                cal.track(acc, dt)
        off = cal.acc_offset
        acc = (acc[0] - off[0], acc[1] - off[1], acc[2] - off[2])
        pos = self.pos
        if c.armed and not c.landed and cal.enabled:
            vel = pos.vel
            w = att.omega_frd
            # slow, unaccelerated-ish flight: no drag, no rotation effects on the reading
            if (
                vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2] < 1.0
                and w[0] * w[0] + w[1] * w[1] < 0.25
            ):
                cal.track_flight(acc[0], acc[1], dt)
        self.acc_frd = acc
        att.t_us = t
        att.update(dt, gyro, acc, mag)
        R = quat_to_rot9(att.q)
        self.R = R
        pos.predict(dt, R, acc)
        if fu & _F_BARO:
            seen["baro"] = t
            pos.baro(t, v[10])
        await_ms = self._await_ms
        if (
            await_ms is not None
            and self.servers
            and self.servers[0].streams.is_due(M_HIGHRES_IMU, t)
        ):
            # Pipelined companion lockstep: this tick sends the next HIGHRES_IMU, so the answer
            # to the last one applies from here (docs/INTERFACES.md); read the companion now.
            self._await_ms = None
            if self.companion_active:
                self._wait_companion(await_ms)
        hover_u = self._hover_u = self.pos_ctl.hover_u
        c.update(t, self.home_ned[2] - pos.pos[2], pos.vel, self.thrust_u, hover_u)
        self._control(dt)
        sim = self.sim
        if sim is not None:
            sim.send_actuators(t, self.controls, c.armed)
        if t - self._last_record_us >= _RECORD_US:
            self._record(t)
        return True

    # ---- control -------------------------------------------------------------------------

    def _reset_controllers(self) -> None:
        self.att_ctl.reset()
        self.pos_ctl.reset()

    def euler(self) -> tuple[float, float, float]:
        R = self.R
        return (
            math.atan2(R[7], R[8]),
            -math.asin(max(-1.0, min(1.0, R[6]))),
            math.atan2(R[3], R[0]),
        )

    def _control(self, dt: float) -> None:
        c = self.commander
        mode = c.mode
        if mode is not self._mode_seen:
            # Entering a mode: hold where we are, heading kept (PX4's hold at the current point).
            self.hold_pos = list(self.pos.pos)
            self.hold_yaw = self.euler()[2]
            if mode is cmdr.TAKEOFF:
                self.hold_pos[2] = self.home_ned[2] - self.params.takeoff_alt_m
            if self._mode_seen is not None:
                self.tap.text(
                    self.t_us,
                    "autopilot/mode",
                    mode.name,
                    why=c.failsafe_reason if c.failsafe else "",
                )
            self._mode_seen = mode
        if not c.armed:
            self.motors = [0.0, 0.0, 0.0, 0.0]
            self.thrust_u = 0.0
            self._reset_controllers()
            self._outputs()
            return
        R = self.R
        omega = self.att.omega_frd
        omega_d = (0.0, 0.0, 0.0)
        integrate = not c.landed
        p = self.params
        if mode is _OFFBOARD and self.sp.kind == "attitude":
            sp = self.sp
            if sp.use_attitude:
                q = sp.q
                if q is not self._sp_q:  # a new setpoint (they come at the companion's rate)
                    self._sp_q = q
                    self._sp_R = quat_to_rot9(q)
                R_d = self._sp_R
            else:
                R_d = R  # rates only: the attitude error is zero by construction
            rates = sp.rates
            if rates is not self._sp_rates:
                self._sp_rates = rates
                self._sp_omega = (rates[0] or 0.0, rates[1] or 0.0, rates[2] or 0.0)
            omega_d = self._sp_omega
            u = sp.thrust if sp.thrust is not None else self.thrust_u
            # An idle vehicle on the ground must not wind up its integrator against the ground.
            integrate = integrate and u > 0.5 * self._hover_u
        elif mode is cmdr.OFFBOARD and self.sp.kind == "position":
            sp = self.sp
            yaw = sp.yaw if sp.yaw is not None and math.isfinite(sp.yaw) else self.hold_yaw
            R_d, u = self.pos_ctl.update(
                dt, self.pos.pos, self.pos.vel, R, sp.pos, sp.vel, sp.acc, yaw, integrate
            )
        elif mode is cmdr.OFFBOARD:
            R_d, u = R, 0.0
        else:
            if c.landed and mode is not cmdr.TAKEOFF:
                R_d, u = R, 0.0
                integrate = False
            else:
                hp = self.hold_pos
                vel_ff = (0.0, 0.0, 0.0)
                pos_sp: tuple[float | None, float | None, float | None] = (hp[0], hp[1], hp[2])
                if mode is cmdr.LAND:
                    pos_sp = (hp[0], hp[1], None)
                    vel_ff = (0.0, 0.0, p.land_speed_m_s)
                tilt = p.tilt_max_rad
                p.tilt_max_rad = min(tilt, _FAILSAFE_TILT_RAD) if c.failsafe else tilt
                R_d, u = self.pos_ctl.update(
                    dt,
                    self.pos.pos,
                    self.pos.vel,
                    R,
                    pos_sp,
                    vel_ff,
                    (0.0, 0.0, 0.0),
                    self.hold_yaw,
                    integrate,
                )
                p.tilt_max_rad = tilt
                if mode is cmdr.TAKEOFF and abs(self.pos.pos[2] - hp[2]) < 0.1:
                    c.set_mode(cmdr.LOITER, self.t_us)
        self.R_d = R_d
        self.omega_d = omega_d
        self.thrust_u = u
        M = self.att_ctl.update(dt, R, omega, R_d, omega_d, integrate)
        if u <= 0.0 and not integrate and c.landed:
            M = (0.0, 0.0, 0.0)  # idle on the ground: no differential thrust
        c0, c1, c2, c3 = self.mixer.mix(u, M[0], M[1], M[2])
        m0 = c0 if c0 > _ARMED_IDLE else _ARMED_IDLE
        m1 = c1 if c1 > _ARMED_IDLE else _ARMED_IDLE
        m2 = c2 if c2 > _ARMED_IDLE else _ARMED_IDLE
        m3 = c3 if c3 > _ARMED_IDLE else _ARMED_IDLE
        self.motors = [m0, m1, m2, m3]
        ctl = self.controls
        ctl[0], ctl[1], ctl[2], ctl[3] = m0, m1, m2, m3
        ctl[self._arm_channel] = self.servo

    def _outputs(self) -> None:
        ctl = self.controls
        m = self.motors
        ctl[0], ctl[1], ctl[2], ctl[3] = m[0], m[1], m[2], m[3]
        ctl[self._arm_channel] = self.servo

    # ---- records -------------------------------------------------------------------------

    def _record(self, t: int) -> None:
        if t - self._last_record_us < _RECORD_US:
            return
        self._last_record_us = t
        tap = self.tap
        if not tap.enabled:
            return
        pp = self.pos.pos
        q = self.att.q
        m = self.motors
        armed = 1 if self.commander.armed else 0
        p0, p1, p2 = pp[0], -pp[1], -pp[2]
        q0, q1, q2, q3 = q[0], q[1], -q[2], -q[3]
        tap.log_many(
            t,
            (
                ("autopilot/armed", armed),
                ("autopilot/est/pos_w", (p0, p1, p2)),
                ("autopilot/est/quat_w_b", (q0, q1, q2, q3)),
                ("autopilot/motors", tuple(m)),
                ("autopilot/thrust_u", self.thrust_u),
            ),
        )
        if t - self._last_counters_us >= 1_000_000:
            self._log_counters(t)

    def _log_counters(self, t: int) -> None:
        """One series per counter (autopilot/link/<link>/<counter>), plottable as is: once a
        second of sim time, and at the end."""
        self._last_counters_us = t
        tap = self.tap
        for srv in self.servers:
            base = self._counter_base.get(srv.name, {})
            for name, value in srv.link.counters.as_dict().items():
                tap.log(t, f"autopilot/link/{srv.name}/{name}", value - base.get(name, 0))
            tap.log(t, f"autopilot/link/{srv.name}/setpoints_rejected", srv.setpoints_rejected)
        tap.log(t, "autopilot/link/sim/sensor_dropped", self.sensor_dropped)

    def estimator_report(self) -> tuple[float, float, int]:
        """(attitude RMS deg, position RMS m, samples) over the armed time, against truth."""
        n = self.err_n
        if n == 0:
            return math.nan, math.nan, 0
        return math.degrees(math.sqrt(self.err_att_sq / n)), math.sqrt(self.err_pos_sq / n), n

    # ---- the loop --------------------------------------------------------------------------

    def start(self, sim: SimConnection) -> None:
        """Connected to the plant: its answers go there, and the records begin."""
        self.sim = sim
        self.tap.text(0, "autopilot/mode", self.commander.mode.name, why="boot")

    def pump(self) -> None:
        """What the plant has sent so far, processed without waiting: the in-process stack
        steps the autopilot with it when the plant waits for an answer."""
        assert self.sim is not None
        frames = self.sim.read()
        if frames:
            self.process(frames)

    def process(self, frames: list[Frame]) -> None:
        """The frames of one read, tick by tick: a HIL_SENSOR, then the ARM_JOINT of its plant
        packet (relayed in the tick's telemetry datagram rather than waking the companion with
        one of its own a tick later), the telemetry, then the packet's other frames (HIL_GPS,
        truth) as before: they are fused at the next tick."""
        n = len(frames)
        i = 0
        while i < n:
            f = frames[i]
            i += 1
            if not self.handle_frame(f):
                continue
            j = i
            while j < n and frames[j].msgid != _MSG_HIL_SENSOR:
                j += 1
            rest = frames[i:j]
            for g in rest:
                if g.msgid == _MSG_NAMED_VALUE_FLOAT:
                    self.handle_frame(g)
            self._after_tick()
            for g in rest:
                if g.msgid != _MSG_NAMED_VALUE_FLOAT:
                    self.handle_frame(g)
            i = j

    def _after_tick(self) -> None:
        imu_sent = False
        ev = self.commander.events
        if ev:
            for srv in self.servers:
                for text in ev:
                    srv.status_text(text)
            ev.clear()
        relay = self.relay
        servers = self.servers
        if servers:
            t = self.t_us
            first = servers[0]
            if relay:
                first.pending.extend(relay)
            # a server's tick() does nothing before its next stream is due with nothing queued
            if t >= first.streams.next_due_us or first.pending:
                imu_sent = first.tick(t)
            for srv in servers[1:]:
                if t >= srv.streams.next_due_us or srv.pending:
                    srv.tick(t)
        if relay:
            relay.clear()
        if imu_sent and self.lockstep_companion and self.companion_active:
            if self.companion_pipeline:
                self._await_ms = self.t_ms  # waited for at the next HIGHRES_IMU tick
                for srv in self.servers[1:]:
                    srv.service()  # the GCS (the main loop may not select for a while)
            else:
                self._wait_companion(self.t_ms)

    def rendezvous(self) -> bool:
        """Full lockstep from sim time 0: meet the companion before connecting to the plant.

        The plant starts its clock when the autopilot connects, the companion process usually
        finishes starting later; if the sim ran on before the companion joined, the run would
        depend on process start-up times. So (with --lockstep-companion) the autopilot first
        sends HEARTBEAT and a HIGHRES_IMU stamped 0 (the vehicle at rest on the ground, as the
        plant starts it) every 50 ms of wall clock until the companion answers with its first
        SET_ATTITUDE_TARGET, then connects. Returns False when no companion came.
        """
        srv = self.servers[0]
        w = self.sc.world
        from pymavlink.dialects.v20 import common as mav

        p_hpa = frames.isa_pressure_pa(w.home_alt_m) / 100.0
        b = w.mag_field_ned_gauss
        imu0 = mav.MAVLink_highres_imu_message(
            0, 0.0, 0.0, -self.g, 0.0, 0.0, 0.0, b[0], b[1], b[2], p_hpa, 0.0, 0.0, 20.0, 0x1FFF, 0
        )
        deadline = wall_clock() + _RENDEZVOUS_S
        next_send = 0.0
        while self.companion_stamp_ms < 0:
            now = wall_clock()
            if now >= deadline:
                print(
                    f"udt-autopilot: no companion answered within {_RENDEZVOUS_S:.0f} s; "
                    "starting without companion lockstep",
                    file=self.out,
                    flush=True,
                )
                return False
            if now >= next_send:
                srv.link.send_many([srv.heartbeat(), imu0])
                next_send = now + _RENDEZVOUS_RESEND_S
            srv.service(min(_RENDEZVOUS_RESEND_S, deadline - now))
        self.companion_active = True
        # Counted from here on (sim time 0): the rendezvous re-sends depend on the wall clock,
        # the records should not.
        self._counter_base = {sv.name: sv.link.counters.as_dict() for sv in self.servers}
        return True

    def _wait_companion(self, stamp_ms: int) -> None:
        """Block until the companion's setpoint for stamp_ms arrived (companion lockstep)."""
        srv = self.servers[0]
        deadline = wall_clock() + self.companion_timeout_s
        while self.companion_stamp_ms < stamp_ms:
            remaining = deadline - wall_clock()
            if remaining <= 0.0:
                # Give up on it: the sim-time offboard-loss failsafe takes over; a new
                # setpoint re-enables the lockstep.
                self.companion_active = False
                self.companion_timeouts += 1
                print(
                    f"udt-autopilot: companion silent for {self.companion_timeout_s} s "
                    f"(waiting for time_boot_ms {stamp_ms}); not waiting for it any more",
                    file=self.out,
                    flush=True,
                )
                return
            srv.service(remaining)

    def close(self) -> None:
        if self.ticks and self.t_us > self._last_counters_us:
            self._log_counters(self.t_us)  # what arrived since the last second's record
        a, p, n = self.estimator_report()
        if n:
            print(
                f"udt-autopilot: estimator error vs truth while armed: attitude {a:.3f} deg RMS, "
                f"position {p:.3f} m RMS ({n} ticks)",
                file=self.out,
                flush=True,
            )
        self.tap.close()
        for s in self.servers:
            s.link.close()
        if self.sim is not None:
            self.sim.close()


def _inertia_with_arm(sc: Scenario) -> tuple[float, float, float]:
    """Body inertia plus the arm as a rod hanging along body z (alpha = 0), about the body CoG.

    The controller's gains are bandwidths scaled by J; the 0.08 kg link 0.3 m out almost doubles
    J_xx and J_yy of the 0.68 kg Hummingbird, so leaving it out would halve the roll bandwidth.
    """
    J = sc.vehicle.inertia_kgm2
    a = sc.arm
    d = a.joint_offset_m + a.cog_m
    rod = a.mass_kg * a.length_m**2 / 12.0
    extra = a.mass_kg * d * d + rod
    return (J[0] + extra, J[1] + extra, J[2])


def make_signing(path: str | None, link_id: int) -> SigningConfig | None:
    return None if path is None else SigningConfig.from_file(path, link_id=link_id)


__all__ += ["make_signing", "rot9_from_b3_yaw"]
