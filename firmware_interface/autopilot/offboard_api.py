"""The offboard / GCS MAVLink server side of the simulated autopilot (PROTOCOLS.md section 2).

Serves what PX4 serves on its onboard link (14540) and GCS link (14550): HEARTBEAT from
sysid 1 / compid 1 with PX4's custom_mode, a COMMAND_ACK for every COMMAND_LONG / COMMAND_INT
addressed to it (UNSUPPORTED for what it does not implement), PING and TIMESYNC answers,
telemetry streams at PX4's default rates, changeable with MAV_CMD_SET_MESSAGE_INTERVAL,
SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED setpoints with PX4's type_mask meaning,
and the PARAM protocol over ``params.PARAM_TABLE``.

Streams are scheduled on sim time (one check per HIL_SENSOR tick) and HIGHRES_IMU goes last
among a tick's messages, which the companion lockstep relies on (docs/INTERFACES.md).
Every message is handed to its handler through ``link.Dispatcher`` (no recv_match).

The streams that go out every control period (and the GCS's faster ones) are built as flat
tuples of wire values and framed here with a precomputed ``struct`` packer, the bytes
``Link.encode`` gives for the pymavlink message (MAVLink 2 framing, mavlink-devguide
"Serialization"; tested, sequence wrap included); a signing link frames them through
``Link.encode`` as pymavlink messages built from the same tuples.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mav
from pymavlink.mavftp import FtpError
from pymavlink.mavftp_op import FTP_OP, OP_Ack, OP_Nack

from firmware_interface.autopilot import commander as cmdr
from firmware_interface.autopilot import params as prm
from firmware_interface.autopilot.estimator import AttitudeEstimator, PositionEstimator
from firmware_interface.dialects import int32_as_param_float, param_float_as_int32
from firmware_interface.frames import ned_to_geodetic, rot_to_quat
from firmware_interface.mavlink import Dispatcher, Link

__all__ = [
    "GCS_RATES_HZ",
    "ONBOARD_RATES_HZ",
    "W_NAMED_VALUE_FLOAT",
    "OffboardServer",
    "StreamTable",
    "Vehicle",
]

SYSID = 1
COMPID = 1
_MAV_TYPE_QUADROTOR = mav.MAV_TYPE_QUADROTOR
_MAV_AUTOPILOT_PX4 = mav.MAV_AUTOPILOT_PX4
_FORCE_MAGIC = 21196.0

# MAV_RESULT
ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED
UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED
FAILED = mav.MAV_RESULT_FAILED

# Message ids of the streams.
M_HEARTBEAT = mav.MAVLINK_MSG_ID_HEARTBEAT
M_SYS_STATUS = mav.MAVLINK_MSG_ID_SYS_STATUS
M_GPS_RAW_INT = mav.MAVLINK_MSG_ID_GPS_RAW_INT
M_ATTITUDE = mav.MAVLINK_MSG_ID_ATTITUDE
M_ATTITUDE_QUATERNION = mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
M_LOCAL_POSITION_NED = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
M_GLOBAL_POSITION_INT = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
M_ATTITUDE_TARGET = mav.MAVLINK_MSG_ID_ATTITUDE_TARGET
M_HIGHRES_IMU = mav.MAVLINK_MSG_ID_HIGHRES_IMU
M_TIMESYNC = mav.MAVLINK_MSG_ID_TIMESYNC
M_AUTOPILOT_VERSION = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
M_HOME_POSITION = mav.MAVLINK_MSG_ID_HOME_POSITION
M_EXTENDED_SYS_STATE = mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
M_ODOMETRY = mav.MAVLINK_MSG_ID_ODOMETRY
M_ACTUATOR_OUTPUT_STATUS = mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS

#: PX4's onboard-link defaults (PROTOCOLS.md section 2) plus what MAVSDK and the companion use.
ONBOARD_RATES_HZ: dict[int, float] = {
    M_HEARTBEAT: 1.0,
    M_SYS_STATUS: 1.0,
    M_EXTENDED_SYS_STATE: 1.0,
    M_HOME_POSITION: 0.5,
    M_GPS_RAW_INT: 5.0,
    M_GLOBAL_POSITION_INT: 10.0,
    M_ATTITUDE: 100.0,
    M_ATTITUDE_QUATERNION: 50.0,
    M_LOCAL_POSITION_NED: 30.0,
    M_ODOMETRY: 30.0,
    M_ATTITUDE_TARGET: 10.0,
    M_ACTUATOR_OUTPUT_STATUS: 50.0,
    M_TIMESYNC: 10.0,
    M_HIGHRES_IMU: 50.0,
}
#: A lighter GCS set (PX4's "normal" mode rates).
GCS_RATES_HZ: dict[int, float] = {
    M_HEARTBEAT: 1.0,
    M_SYS_STATUS: 1.0,
    M_EXTENDED_SYS_STATE: 1.0,
    M_HOME_POSITION: 0.5,
    M_GPS_RAW_INT: 1.0,
    M_GLOBAL_POSITION_INT: 5.0,
    M_ATTITUDE: 20.0,
    M_ATTITUDE_QUATERNION: 0.0,
    M_LOCAL_POSITION_NED: 5.0,
    M_ODOMETRY: 0.0,
    M_ATTITUDE_TARGET: 2.0,
    M_ACTUATOR_OUTPUT_STATUS: 2.0,
    M_TIMESYNC: 1.0,
    M_HIGHRES_IMU: 0.0,
}

# SYS_STATUS sensor bits: pymavlink's MAV_SYS_STATUS_SENSOR (hand-copied, the control bits had
# been one bit off against common.xml)
S_GYRO = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
S_ACCEL = mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
S_MAG = mav.MAV_SYS_STATUS_SENSOR_3D_MAG
S_ABS_PRESSURE = mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
S_GPS = mav.MAV_SYS_STATUS_SENSOR_GPS
S_RATE_CONTROL = mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
S_ATTITUDE = mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
S_YAW_POSITION = mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
S_Z_ALTITUDE = mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
S_XY_POSITION = mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
S_MOTORS = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
S_PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK
S_AHRS = mav.MAV_SYS_STATUS_AHRS

# MAV_PROTOCOL_CAPABILITY
_CAPS = (
    mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# PX4 1.14.0 official release, as PX4 encodes flight_sw_version (major, minor, patch, type).
_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255


Flat = tuple[Any, ...]  # a message's field values in wire order, arrays flattened


class _Wire:
    """One message type's flat-tuple packer, and the pymavlink message of a flat tuple.

    An unsigned link frames a stream's flat tuple without building a pymavlink object, a part
    of the autopilot's tick; a signed link frames the message (docs/PERFORMANCE.md)."""

    __slots__ = ("cls", "crc_extra", "fields", "msgid", "pack")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.msgid = int(cls.id)
        self.crc_extra = bytes((cls.crc_extra,))
        ftype = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        # (name, number of flat values or 0 for a scalar) in wire order; a char array is one
        # bytes value of the struct, as pymavlink packs it
        self.fields = tuple(
            (name, n if ftype[name] != "char" else 0)
            for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)
        )
        self.pack = struct.Struct(cls.unpacker.format).pack

    def message(self, flat: Flat) -> Any:
        kw: dict[str, Any] = {}
        i = 0
        for name, n in self.fields:
            if n:
                kw[name] = list(flat[i : i + n])
                i += n
            else:
                kw[name] = flat[i]
                i += 1
        return self.cls(**kw)


_W_ATTITUDE = _Wire(mav.MAVLink_attitude_message)
_W_ATTITUDE_QUATERNION = _Wire(mav.MAVLink_attitude_quaternion_message)
_W_LOCAL_POSITION_NED = _Wire(mav.MAVLink_local_position_ned_message)
_W_GLOBAL_POSITION_INT = _Wire(mav.MAVLink_global_position_int_message)
_W_ACTUATOR_OUTPUT_STATUS = _Wire(mav.MAVLink_actuator_output_status_message)
_W_HIGHRES_IMU = _Wire(mav.MAVLink_highres_imu_message)
W_NAMED_VALUE_FLOAT = _Wire(mav.MAVLink_named_value_float_message)
_ZERO16 = (0.0,) * 16
_IMU_ZERO = (0.0,) * 13 + (0, 0)


def frame_flat(link: Link, w: _Wire, flat: Flat) -> bytes:
    """The frame ``link.encode(w.message(flat))`` gives on an unsigned link (next sequence)."""
    return link.frame_unsigned(w.msgid, w.crc_extra, w.pack(*flat))


class StreamTable:
    """Message intervals on sim time; ``due(t)`` lists the messages to send this tick."""

    def __init__(self, defaults_hz: dict[int, float]) -> None:
        self.defaults_us = {k: (round(1e6 / v) if v > 0 else -1) for k, v in defaults_hz.items()}
        self.interval_us: dict[int, int] = dict(self.defaults_us)
        self.next_us: dict[int, int] = {k: 0 for k in self.interval_us}
        self._order: list[int] = []
        self.next_due_us = 0  # the earliest next send of any stream: quiet ticks skip due()
        self._reorder()

    def _reorder(self) -> None:
        active = [k for k, v in self.interval_us.items() if v > 0]
        # HIGHRES_IMU last: the companion steps on it (docs/INTERFACES.md, companion lockstep).
        active.sort(key=lambda k: (k == M_HIGHRES_IMU, k))
        self._order = active
        self.next_due_us = min((self.next_us[k] for k in active), default=1 << 62)

    def set_interval(self, msgid: int, interval_us: int, t_us: int) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 disables, 0 restores the default."""
        if interval_us == 0:
            interval_us = self.defaults_us.get(msgid, -1)
        self.interval_us[msgid] = interval_us if interval_us > 0 else -1
        # Phase-locked to sim time 0, not to when the request arrived (which races with the
        # sim before the companion lockstep starts): the send ticks are a function of sim
        # time only, so lockstep runs stay deterministic.
        if interval_us > 0:
            self.next_us[msgid] = -(-t_us // interval_us) * interval_us
        self._reorder()

    def is_due(self, msgid: int, t_us: int) -> bool:
        """Whether ``due(t_us)`` will list msgid (without advancing the schedule)."""
        return self.interval_us.get(msgid, -1) > 0 and t_us >= self.next_us[msgid]

    def due(self, t_us: int) -> list[int]:
        if t_us < self.next_due_us:
            return _NOTHING_DUE
        out = []
        nxt = self.next_us
        mn = 1 << 62
        for k in self._order:
            n = nxt[k]
            if t_us >= n:
                out.append(k)
                iv = self.interval_us[k]
                n += iv
                # Fell behind (a pause, or a rate faster than the tick): restart from now.
                if n <= t_us:
                    n = t_us + iv
                nxt[k] = n
            if n < mn:
                mn = n
        self.next_due_us = mn
        return out


_NOTHING_DUE: list[int] = []  # shared, never appended to: due() of a quiet tick allocates nothing


class Vehicle(Protocol):
    """What an offboard server reads from and asks of the autopilot it serves (udt-autopilot's
    ``Autopilot``): its clock, estimate, setpoints and outputs, and the commands it may give."""

    t_us: int
    t_ms: int
    att: AttitudeEstimator
    pos: PositionEstimator
    commander: cmdr.Commander
    params: prm.AutopilotParams
    servers: list[OffboardServer]
    companion_active: bool
    home_ned: list[float]
    last_gps: dict[str, Any] | None
    sensor_wire: tuple[Any, ...] | None  # the last HIL_SENSOR's wire values
    acc_frd: tuple[float, float, float]
    R: tuple[float, ...]  # body to NED, row-major 3x3
    R_d: tuple[float, ...]  # the attitude setpoint, the same layout
    omega_d: tuple[float, float, float]
    thrust_u: float
    controls: list[float]

    def euler(self) -> tuple[float, float, float]: ...
    def arming_checks(self) -> tuple[bool, str]: ...
    def sensor_health_bits(self) -> int: ...
    def cmd_arm(self, force: bool) -> tuple[bool, str]: ...
    def cmd_set_mode(self, mode: cmdr.Mode) -> tuple[bool, str]: ...
    def cmd_set_actuator(self, p: tuple[float, ...]) -> None: ...
    def on_params_changed(self) -> None: ...
    def on_external_position(self, pos_ned: tuple[float, float, float]) -> None: ...
    def on_attitude_target(self, msg: Any) -> None: ...
    def on_position_target(self, msg: Any) -> None: ...


class OffboardServer:
    """One MAVLink link of the autopilot (the onboard API or the GCS)."""

    def __init__(self, ap: Vehicle, link: Link, rates_hz: dict[int, float], name: str) -> None:
        self.ap = ap
        self.link = link
        self.name = name
        self.streams = StreamTable(rates_hz)
        # messages to send with the next tick's streams: pymavlink messages, or (_Wire, flat)
        self.pending: list[Any] = []
        self.commands = 0
        self.acks_sent = 0
        self.setpoints_rejected = 0
        self.peer_sysid: int | None = None
        d = Dispatcher()
        self.dispatcher = d
        d.on("HEARTBEAT", self._on_heartbeat)
        d.on("COMMAND_LONG", self._on_command_long)
        d.on("COMMAND_INT", self._on_command_int)
        d.on("SET_ATTITUDE_TARGET", self._on_attitude_target)
        d.on("SET_POSITION_TARGET_LOCAL_NED", self._on_position_target)
        d.on("PING", self._on_ping)
        d.on("TIMESYNC", self._on_timesync)
        d.on("PARAM_REQUEST_LIST", self._on_param_request_list)
        d.on("PARAM_REQUEST_READ", self._on_param_request_read)
        d.on("PARAM_SET", self._on_param_set)
        d.on("ODOMETRY", self._on_odometry)
        d.on("FILE_TRANSFER_PROTOCOL", self._on_file_transfer)
        self.odometry_fused = 0
        self.odometry_ignored = 0
        self.ftp_refused = 0  # MAVLink FTP requests answered with a NAK (no FTP here)
        # The streams built as flat wire tuples (framed without a pymavlink object).
        self._flat: dict[int, tuple[_Wire, Callable[[], Flat]]] = {
            M_GLOBAL_POSITION_INT: (_W_GLOBAL_POSITION_INT, self.global_position_int_flat),
            M_ATTITUDE: (_W_ATTITUDE, self.attitude_flat),
            M_ATTITUDE_QUATERNION: (_W_ATTITUDE_QUATERNION, self.attitude_quaternion_flat),
            M_LOCAL_POSITION_NED: (_W_LOCAL_POSITION_NED, self.local_position_ned_flat),
            M_ACTUATOR_OUTPUT_STATUS: (
                _W_ACTUATOR_OUTPUT_STATUS,
                self.actuator_output_status_flat,
            ),
            M_HIGHRES_IMU: (_W_HIGHRES_IMU, self.highres_imu_flat),
        }
        self._builders: dict[int, Callable[[], Any]] = {
            M_HEARTBEAT: self.heartbeat,
            M_SYS_STATUS: self.sys_status,
            M_EXTENDED_SYS_STATE: self.extended_sys_state,
            M_HOME_POSITION: self.home_position,
            M_GPS_RAW_INT: self.gps_raw_int,
            M_GLOBAL_POSITION_INT: self.global_position_int,
            M_ATTITUDE: self.attitude,
            M_ATTITUDE_QUATERNION: self.attitude_quaternion,
            M_LOCAL_POSITION_NED: self.local_position_ned,
            M_ODOMETRY: self.odometry,
            M_ATTITUDE_TARGET: self.attitude_target,
            M_ACTUATOR_OUTPUT_STATUS: self.actuator_output_status,
            M_TIMESYNC: self.timesync_request,
            M_HIGHRES_IMU: self.highres_imu,
            M_AUTOPILOT_VERSION: self.autopilot_version,
        }

    # ---- I/O -------------------------------------------------------------------------------

    def service(self, timeout: float = 0.0) -> int:
        """Read and dispatch everything that arrived; returns the number of messages."""
        msgs = self.link.poll(timeout)
        if msgs:
            self.dispatcher.dispatch(msgs)
        return len(msgs)

    def tick(self, t_us: int) -> bool:
        """Send this tick's due streams (HIGHRES_IMU last); True when HIGHRES_IMU went out."""
        if t_us < self.streams.next_due_us and not self.pending:
            return False  # the usual quiet tick, without the due() call
        due = self.streams.due(t_us)
        if not due and not self.pending:
            return False
        out = self.pending
        self.pending = []
        b = self._builders
        flat = self._flat
        for k in due:
            f = flat.get(k)
            out.append(b[k]() if f is None else (f[0], f[1]()))
        # One datagram per tick with all its frames in order (PX4's mavlink module also packs
        # a tick's messages into one UDP packet; every MAVLink parser reads all frames of a
        # datagram), HIGHRES_IMU last. Saves a sendto per message.
        link = self.link
        enc = link.encode
        signed = link.mav.signing.sign_outgoing
        frames = []
        for m in out:
            if type(m) is not tuple:
                frames.append(enc(m))
            elif signed:
                frames.append(enc(m[0].message(m[1])))
            else:
                frames.append(frame_flat(link, m[0], m[1]))
        link.counters.sent += len(out)
        link.send_bytes(b"".join(frames))
        return bool(due) and due[-1] == M_HIGHRES_IMU

    def status_text(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT for the next tick (PX4 reports arming and failsafes this way)."""
        self.pending.append(mav.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    # ---- builders ------------------------------------------------------------------------

    def heartbeat(self) -> Any:
        c = self.ap.commander
        base = 1 | (128 if c.armed else 0)
        status = (
            (mav.MAV_STATE_CRITICAL if c.failsafe else mav.MAV_STATE_ACTIVE)
            if c.armed
            else mav.MAV_STATE_STANDBY
        )
        return mav.MAVLink_heartbeat_message(
            _MAV_TYPE_QUADROTOR, _MAV_AUTOPILOT_PX4, base, c.mode.custom_mode, status, 3
        )

    def sys_status(self) -> Any:
        ap = self.ap
        present = S_GYRO | S_ACCEL | S_MAG | S_ABS_PRESSURE | S_GPS | S_AHRS | S_PREARM
        health = ap.sensor_health_bits()
        ok, _ = ap.arming_checks()
        if ok:
            health |= S_PREARM
        return mav.MAVLink_sys_status_message(
            present, present, health, 250, 16200, -1, 100, 0, 0, 0, 0, 0, 0
        )

    def extended_sys_state(self) -> Any:
        return mav.MAVLink_extended_sys_state_message(0, self.ap.commander.landed_state())

    def home_position(self) -> Any:
        ap = self.ap
        h = ap.home_ned
        lat, lon, alt = ned_to_geodetic(h, *ap.pos.home)
        return mav.MAVLink_home_position_message(
            int(lat * 1e7), int(lon * 1e7), int(alt * 1000), h[0], h[1], h[2],
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, ap.t_us,
        )  # fmt: skip

    def gps_raw_int(self) -> Any:
        g = self.ap.last_gps
        if g is None:
            return mav.MAVLink_gps_raw_int_message(
                self.ap.t_us, 0, 0, 0, 0, 65535, 65535, 65535, 65535, 0
            )
        return mav.MAVLink_gps_raw_int_message(
            self.ap.t_us, g["fix_type"], g["lat"], g["lon"], g["alt"], g["eph"], g["epv"],
            g["vel"], g["cog"], g["satellites_visible"],
        )  # fmt: skip

    def global_position_int_flat(self) -> Flat:
        ap = self.ap
        p, v = ap.pos.pos, ap.pos.vel
        lat, lon, alt = ned_to_geodetic(p, *ap.pos.home)
        yaw = ap.euler()[2]
        hdg = round(math.degrees(yaw) % 360.0 * 100) % 36000
        return (
            ap.t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
            int((ap.home_ned[2] - p[2]) * 1000),
            _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg,
        )  # fmt: skip

    def global_position_int(self) -> Any:
        return _W_GLOBAL_POSITION_INT.message(self.global_position_int_flat())

    def attitude_flat(self) -> Flat:
        ap = self.ap
        r, p, y = ap.euler()
        w = ap.att.omega_frd
        return (ap.t_ms, r, p, y, w[0], w[1], w[2])

    def attitude(self) -> Any:
        return _W_ATTITUDE.message(self.attitude_flat())

    def attitude_quaternion_flat(self) -> Flat:
        ap = self.ap
        att = ap.att
        q = att.q
        w = att.omega_frd
        return (ap.t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], 0.0, 0.0, 0.0, 0.0)

    def attitude_quaternion(self) -> Any:
        return _W_ATTITUDE_QUATERNION.message(self.attitude_quaternion_flat())

    def local_position_ned_flat(self) -> Flat:
        ap = self.ap
        pos = ap.pos
        p, v = pos.pos, pos.vel
        return (ap.t_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def local_position_ned(self) -> Any:
        return _W_LOCAL_POSITION_NED.message(self.local_position_ned_flat())

    def odometry(self) -> Any:
        ap = self.ap
        p, v = ap.pos.pos, ap.pos.vel
        R = ap.R
        # PX4 sends the velocity in the child frame (body FRD): v_b = R^T v_NED.
        vb = (
            R[0] * v[0] + R[3] * v[1] + R[6] * v[2],
            R[1] * v[0] + R[4] * v[1] + R[7] * v[2],
            R[2] * v[0] + R[5] * v[1] + R[8] * v[2],
        )
        w = ap.att.omega_frd
        nan21 = [math.nan] * 21
        return mav.MAVLink_odometry_message(
            ap.t_us, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
            list(ap.att.q), vb[0], vb[1], vb[2], w[0], w[1], w[2], nan21, nan21, 0, 0, 100,
        )  # fmt: skip

    def attitude_target(self) -> Any:
        ap = self.ap
        # The attitude the controller is driving to (q w, x, y, z NED -> FRD), converted here
        # at the stream's 10 Hz rather than every tick.
        sp = rot_to_quat(np.asarray(ap.R_d, dtype=float).reshape(3, 3)).tolist()
        wd = ap.omega_d
        return mav.MAVLink_attitude_target_message(
            ap.t_ms, 0, list(sp), wd[0], wd[1], wd[2], ap.thrust_u
        )

    def actuator_output_status_flat(self) -> Flat:
        ap = self.ap
        return (ap.t_us, (1 << 16) - 1, *ap.controls, *_ZERO16)

    def actuator_output_status(self) -> Any:
        return _W_ACTUATOR_OUTPUT_STATUS.message(self.actuator_output_status_flat())

    def timesync_request(self) -> Any:
        return mav.MAVLink_timesync_message(0, self.ap.t_us * 1000)

    def highres_imu_flat(self) -> Flat:
        ap = self.ap
        v = ap.sensor_wire  # HIL_SENSOR: ..., mag[3] at 7, the pressures and temperature to 13
        if v is None:
            return (ap.t_us, *_IMU_ZERO)
        w = ap.att.omega_frd
        a = ap.acc_frd
        return (
            ap.t_us, a[0], a[1], a[2], w[0], w[1], w[2], v[7], v[8], v[9],
            v[10], v[11], v[12], v[13], 0x1FFF, 0,
        )  # fmt: skip

    def highres_imu(self) -> Any:
        return _W_HIGHRES_IMU.message(self.highres_imu_flat())

    def autopilot_version(self) -> Any:
        return mav.MAVLink_autopilot_version_message(
            _CAPS, _SW_VERSION, 0, 0, 0, b"\x00" * 8, b"\x00" * 8, b"\x00" * 8,
            0x26AC, 0x0011, 0x5544545349544C, [0] * 18,
        )  # fmt: skip

    # ---- handlers ------------------------------------------------------------------------

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, SYSID) and tc in (0, COMPID)

    def _on_heartbeat(self, msg: Any) -> None:
        self.peer_sysid = msg.get_srcSystem()
        if (
            msg.system_status == mav.MAV_STATE_POWEROFF
            and self.ap.servers
            and self is self.ap.servers[0]
            and (msg._signed or not self.link.signed)
        ):
            # the companion says it is shutting down (its last HEARTBEAT): the companion
            # lockstep stops waiting for it at once, not after companion_timeout_s of silence
            self.ap.companion_active = False

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.acks_sent += 1
        self.link.send(
            mav.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command_long(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, p)

    def _on_command_int(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, p)

    def _command(self, msg: Any, command: int, p: tuple[float, ...]) -> None:
        self.commands += 1
        ap = self.ap
        c = ap.commander
        t = ap.t_us
        after: Any = None
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - _FORCE_MAGIC) < 0.5
            if p[0] > 0.5:
                ok, why = ap.cmd_arm(force)
            else:
                was_armed = c.armed
                ok, why = c.disarm(t, force)
                if ok and was_armed:
                    self._announce(f"Disarmed by command of {self._who(msg)}")
            result = ACCEPTED if ok else TEMP_REJECTED
            if not ok:
                self._status(why, mav.MAV_SEVERITY_CRITICAL)
        elif command == mav.MAV_CMD_DO_SET_MODE:
            mode = cmdr.mode_from_custom(int(p[1]), int(p[2])) if int(p[0]) & 1 else None
            if mode is None:
                result = UNSUPPORTED
            else:
                before = c.mode
                ok, why = ap.cmd_set_mode(mode)
                result = ACCEPTED if ok else DENIED
                if not ok:
                    self._status(why, mav.MAV_SEVERITY_CRITICAL)
                elif c.mode != before:
                    self._announce(f"Mode {c.mode.name} by command of {self._who(msg)}")
        elif command == mav.MAV_CMD_NAV_LAND:
            ok, _ = ap.cmd_set_mode(cmdr.LAND)
            result = ACCEPTED if ok else DENIED
        elif command == mav.MAV_CMD_NAV_TAKEOFF:
            ok, _ = ap.cmd_set_mode(cmdr.TAKEOFF)
            result = ACCEPTED if ok else DENIED
        elif command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msgid = int(p[0])
            if msgid in self._builders and msgid != M_AUTOPILOT_VERSION:
                self.streams.set_interval(msgid, int(p[1]), t)
                result = ACCEPTED
            else:
                result = UNSUPPORTED
        elif command == mav.MAV_CMD_REQUEST_MESSAGE:
            b = self._builders.get(int(p[0]))
            result = ACCEPTED if b is not None else UNSUPPORTED
            after = b() if b is not None else None
        elif command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = ACCEPTED
            after = self.autopilot_version()
        elif command == mav.MAV_CMD_GET_HOME_POSITION:
            result = ACCEPTED
            after = self.home_position()
        elif command == mav.MAV_CMD_DO_SET_ACTUATOR:
            ap.cmd_set_actuator(p[:6])
            result = ACCEPTED
        else:
            result = UNSUPPORTED
        self._ack(msg, command, result)
        if after is not None:
            self.link.send(after)

    @staticmethod
    def _who(msg: Any) -> str:
        return f"system {msg.get_srcSystem()}/{msg.get_srcComponent()}"

    def _announce(self, text: str) -> None:
        """A STATUSTEXT on every link (a command on the GCS link is news to the companion)."""
        for srv in self.ap.servers:
            srv.pending.append(
                mav.MAVLink_statustext_message(mav.MAV_SEVERITY_NOTICE, text.encode()[:50], 0, 0)
            )

    def _status(self, text: str, severity: int) -> None:
        self.link.send(mav.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def _on_attitude_target(self, msg: Any) -> None:
        if not self._for_us(msg) or not _attitude_target_finite(msg):
            self.setpoints_rejected += 1
            return
        self.ap.on_attitude_target(msg)

    def _on_position_target(self, msg: Any) -> None:
        if (
            not self._for_us(msg)
            or msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED
            or not _position_target_finite(msg)
        ):
            self.setpoints_rejected += 1
            return
        self.ap.on_position_target(msg)

    def _on_odometry(self, msg: Any) -> None:
        """An external pose (a lab's mocap, forwarded by the companion), as PX4's
        mavlink_receiver routes it: a local NED or FRD frame, estimator VISION, VIO or UNKNOWN
        to the estimator (vehicle_visual_odometry, what EKF2 fuses); MOCAP goes to
        vehicle_mocap_odometry, which EKF2 does not read, and is ignored here too."""
        if (
            msg.frame_id in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD)
            and msg.estimator_type
            in (
                mav.MAV_ESTIMATOR_TYPE_VISION,
                mav.MAV_ESTIMATOR_TYPE_VIO,
                mav.MAV_ESTIMATOR_TYPE_UNKNOWN,
            )
            and all(map(math.isfinite, (msg.x, msg.y, msg.z)))
        ):
            self.odometry_fused += 1
            self.ap.on_external_position((msg.x, msg.y, msg.z))
        else:
            self.odometry_ignored += 1

    def _on_ping(self, msg: Any) -> None:
        if msg.target_system == 0:  # a request; answers carry the requester as target
            self.link.send(
                mav.MAVLink_ping_message(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            self.link.send(mav.MAVLink_timesync_message(self.ap.t_us * 1000, msg.ts1))

    def _on_file_transfer(self, msg: Any) -> None:
        """No MAVLink FTP here (no file system, no MAV_PROTOCOL_CAPABILITY_FTP): every request
        is answered at once with a NAK, ERR_UnknownCommand, so a ground station that tries FTP
        first (MAVProxy and QGroundControl fetch parameters that way) falls back to
        PARAM_REQUEST_LIST instead of timing out."""
        if msg.target_system not in (0, SYSID) or msg.target_component not in (0, COMPID):
            return
        seq, session, opcode = struct.unpack_from("<HBB", bytes(msg.payload[:4]))
        if opcode in (OP_Ack, OP_Nack):
            return  # a reply, not a request
        self.ftp_refused += 1
        err = bytearray([FtpError.UnknownCommand])
        nak = FTP_OP((seq + 1) & 0xFFFF, session, OP_Nack, 1, opcode, 0, 0, err)
        payload = list(bytes(nak.pack()).ljust(251, b"\x00"))
        self.link.send(
            mav.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), payload
            )
        )

    def _param_value(self, name: str, index: int) -> Any:
        v = prm.get_param(self.ap.params, name)
        if prm.param_is_integer(name):
            # PX4 sends an INT32 parameter as its bits in the float (bytewise encoding)
            wire, ptype = int32_as_param_float(round(v)), mav.MAV_PARAM_TYPE_INT32
        else:
            wire, ptype = v, mav.MAV_PARAM_TYPE_REAL32
        return mav.MAVLink_param_value_message(
            name.encode(), wire, ptype, len(prm.PARAM_TABLE), index
        )

    def _on_param_request_list(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        names = prm.param_names()
        self.link.send_many([self._param_value(n, i) for i, n in enumerate(names)])

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        names = prm.param_names()
        name = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.link.send(self._param_value(names[msg.param_index], msg.param_index))
            return
        if name in names:
            self.link.send(self._param_value(name, names.index(name)))

    def _on_param_set(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        names = prm.param_names()
        name = _param_id(msg.param_id)
        if name not in names:
            return  # PX4 ignores unknown names (the sender times out)
        integer = prm.param_is_integer(name)
        want = mav.MAV_PARAM_TYPE_INT32 if integer else mav.MAV_PARAM_TYPE_REAL32
        if msg.param_type != want:
            # as PX4's mavlink_parameters.cpp: a declared type unlike the parameter's own is
            # refused with a message and no PARAM_VALUE
            self._status(f"param types mismatch param: {name}", mav.MAV_SEVERITY_ERROR)
            return
        # INT32 values ride as their bits (bytewise encoding: PX4 copies the four bytes)
        value = float(param_float_as_int32(msg.param_value)) if integer else msg.param_value
        try:
            prm.set_param(self.ap.params, name, float(value))
        except prm.ParamError as exc:
            self._status(str(exc), mav.MAV_SEVERITY_WARNING)
        self.ap.on_params_changed()
        # PARAM_VALUE answers with the value in effect (the old one when refused).
        self.link.send(self._param_value(name, names.index(name)))


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(v)))


#: ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (common.xml bit 5; the pinned pymavlink lacks it)
_THRUST_BODY_SET = 32


def _attitude_target_finite(msg: Any) -> bool:
    """Every field SET_ATTITUDE_TARGET's type_mask says is used is finite (NaN body rates had
    become full-rate demands through the rate limit's min / max)."""
    tm = msg.type_mask
    vals: list[float] = []
    if not tm & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
        vals += list(msg.q)
    for bit, v in (
        (mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE, msg.body_roll_rate),
        (mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE, msg.body_pitch_rate),
        (mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE, msg.body_yaw_rate),
    ):
        if not tm & bit:
            vals.append(v)
    if not tm & mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
        if tm & _THRUST_BODY_SET:
            vals += list(msg.thrust_body)
        else:
            vals.append(msg.thrust)
    return all(math.isfinite(v) for v in vals)


def _position_target_finite(msg: Any) -> bool:
    """Every field SET_POSITION_TARGET_LOCAL_NED's type_mask says is used is finite (bits 0-8:
    position, velocity, acceleration; 10 yaw, 11 yaw rate)."""
    tm = msg.type_mask
    fields = (
        (0, msg.x), (1, msg.y), (2, msg.z), (3, msg.vx), (4, msg.vy), (5, msg.vz),
        (6, msg.afx), (7, msg.afy), (8, msg.afz), (10, msg.yaw), (11, msg.yaw_rate),
    )  # fmt: skip
    return all(math.isfinite(v) for bit, v in fields if not tm & (1 << bit))
