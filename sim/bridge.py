"""The bridge loops coupling the plant to an autopilot (PROTOCOLS.md sections 1 and 3).

- ``Px4Bridge``: TCP server (PX4 connects), MAVLink 2 from sysid 1 / compid 200. Every tick one
  socket write carries HIL_SENSOR (id 0; accel | gyro always, mag / baro bits only when those
  sensors produced a sample), HIL_GPS at the GPS rate, HIL_STATE_QUATERNION at the interval
  asked for with MAV_CMD_SET_MESSAGE_INTERVAL, NAMED_VALUE_FLOAT ``ARM_JOINT`` (docs/
  INTERFACES.md) and ODOMETRY when motion capture is on. Lockstep as PX4 expects: free-run
  until the first HIL_ACTUATOR_CONTROLS, then exactly one sensor period of physics per answer;
  no answer within ``run.lockstep_timeout_s`` stops the run with ``LockstepTimeoutError``.
- ``ArduPilotBridge``: UDP server, one compact JSON reply per new servo packet, a duplicate
  (ArduPilot re-sending a frame it got no reply to, about once a second) skipped the first time
  and answered with the same reply from the second on (the first may have crossed the reply in
  flight; a second means the reply was lost, and ArduPilot would wait for it forever), never
  stepped; a lower frame_count resets the world, each frame advances 1 / frame_rate of sim
  time in whole physics steps (the physics rate stays fixed; the remainder carries over).

Every incoming MAVLink message goes to its handler through one dispatch table; malformed bytes
are counted by the frame parser and never raise. Wall clock only through ``sim.pacing``.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, TextIO

from pymavlink.dialects.v20 import common as _mav

from firmware_interface import frames
from firmware_interface.ardupilot_json import (
    MalformedPacketError,
    build_reply,
    parse_servo_packet,
    pwm_to_motor,
    pwm_to_servo,
)
from firmware_interface.px4_sim import (
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MODE_FLAG_SAFETY_ARMED,
    MSG_ID,
    Frame,
    FrameParser,
    MavlinkPacker,
    SensorFields,
    decode,
    decode_hil_actuator_controls,
)
from firmware_interface.tap import Tap
from sim.pacing import Pacer, wall_s
from sim.plant import Plant

__all__ = [
    "ArduPilotBridge",
    "AutopilotGoneError",
    "BridgeError",
    "LockstepTimeoutError",
    "Px4Bridge",
    "Px4Encoder",
    "StatusPrinter",
    "TruthRecorder",
]

PLANT_SYSID = 1
PLANT_COMPID = 200  # as Gazebo-classic's mavlink plugin
_MSG_HIL_STATE_QUATERNION = MSG_ID["HIL_STATE_QUATERNION"]
_MAV_RESULT_ACCEPTED = _mav.MAV_RESULT_ACCEPTED
_MAV_RESULT_UNSUPPORTED = _mav.MAV_RESULT_UNSUPPORTED
_DEFAULT_STATE_INTERVAL_US = 5000  # what PX4 asks for (PROTOCOLS.md section 1)
_FIELDS_IMU = int(SensorFields.ACCEL | SensorFields.GYRO)
_FIELDS_MAG = int(SensorFields.MAG)
_FIELDS_BARO = int(SensorFields.BARO)
_ARM_JOINT = b"ARM_JOINT"


class BridgeError(RuntimeError):
    """The bridge cannot go on (the message says why)."""


class LockstepTimeoutError(BridgeError):
    """No autopilot answer within run.lockstep_timeout_s."""


class AutopilotGoneError(BridgeError):
    """The autopilot closed the connection."""


# ---- records and status -----------------------------------------------------------------


#: the plant/truth records of docs/INTERFACES.md, in the order written
_TRUTH_PATHS: tuple[str, ...] = (
    "plant/truth/pos_w",
    "plant/truth/vel_w",
    "plant/truth/acc_w",
    "plant/truth/quat_w_b",
    "plant/truth/omega_b",
    "plant/truth/roll_rad",
    "plant/truth/joint_rad",
    "plant/truth/rotor_omega",
    "plant/truth/thrust_n",
    "plant/truth/force_w",
    "plant/truth/force_e",
    "plant/truth/contact",
    "plant/truth/contact_point_w",
)


class TruthRecorder:
    """Writes the ``plant/truth/*`` records of docs/INTERFACES.md at a sim-time rate."""

    def __init__(self, tap: Tap, rate_hz: float) -> None:
        self.tap = tap
        self._period_us = 1e6 / rate_hz
        self._next_us = 0.0

    def reset(self) -> None:
        self._next_us = 0.0

    def __call__(self, plant: Plant) -> None:
        t = plant.time_us
        if t < self._next_us:
            return
        self._next_us += self._period_us
        if self._next_us <= t:
            self._next_us = t + self._period_us
        tr = plant.truth
        values: tuple[float | Sequence[float], ...] = (
            tr.pos_w,
            tr.vel_w,
            tr.acc_w,
            tr.quat_w_b,
            tr.omega_b,
            tr.roll_rad,
            tr.joint_rad,
            tr.rotor_omega,
            tr.thrust_n,
            tr.force_w,
            tr.force_e,
            tr.contact,
            tr.contact_point_w,
        )
        self.tap.log_many(t, zip(_TRUTH_PATHS, values, strict=True))


class StatusPrinter:
    """One status line per sim second: sim time, real-time factor, pose, contact force."""

    def __init__(self, pacer: Pacer, out: TextIO | None = None) -> None:
        self._pacer = pacer
        self._out = out if out is not None else sys.stdout
        self._next_us = 1_000_000

    def reset(self) -> None:
        self._next_us = 1_000_000

    def __call__(self, plant: Plant) -> None:
        t = plant.time_us
        if t < self._next_us:
            return
        self._next_us = (t // 1_000_000 + 1) * 1_000_000
        tr = plant.truth
        p = tr.pos_w
        print(
            f"udt-sim: t={t * 1e-6:8.3f} s rtf={self._pacer.rtf(t):7.2f} "
            f"pos_w=({p[0]:+.3f},{p[1]:+.3f},{p[2]:+.3f}) m "
            f"roll={math.degrees(tr.roll_rad):+7.2f} deg alpha={math.degrees(tr.joint_rad):+7.2f} deg "
            f"thrust={tr.thrust_n:6.3f} N f_E={tr.force_e[2]:7.3f} N contact={tr.contact}",
            file=self._out,
            flush=True,
        )


Hook = Callable[[Plant], None]


# ---- PX4 ----------------------------------------------------------------------------------


class Px4Encoder:
    """The MAVLink bytes of one sensor tick, from the plant's truth and sensors."""

    def __init__(self, plant: Plant, packer: MavlinkPacker) -> None:
        self.plant = plant
        self.packer = packer
        w = plant.scenario.world
        self._geodetic = _Geodetic(w.home_lat_deg, w.home_lon_deg, w.home_alt_m)
        self._mg_per_m_s2 = 1000.0 / w.gravity_m_s2
        self.state_interval_us: float | None = None  # HIL_STATE_QUATERNION off until asked for
        self._next_state_us = 0.0

    def set_state_interval(self, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 that interval."""
        if interval_us < 0:
            self.state_interval_us = None
        else:
            self.state_interval_us = interval_us if interval_us > 0 else _DEFAULT_STATE_INTERVAL_US
            self._next_state_us = 0.0

    def tick(self) -> bytes:
        plant, pk = self.plant, self.packer
        s = plant.sensors
        t = plant.time_us
        fields = _FIELDS_IMU
        if s.mag_updated:
            fields |= _FIELDS_MAG
        if s.baro_updated:
            fields |= _FIELDS_BARO
        b = s.baro
        parts = [
            pk.hil_sensor(
                t,
                s.accel_frd,
                s.gyro_frd,
                s.mag_frd,
                b.abs_pressure_hpa,
                0.0,
                b.pressure_alt_m,
                b.temperature_c,
                fields,
                0,
            )
        ]
        if s.gps_updated and s.gps is not None:
            g = s.gps
            parts.append(
                pk.hil_gps(
                    t,
                    g.lat_e7,
                    g.lon_e7,
                    g.alt_mm,
                    g.vel_ned_cm_s,
                    g.eph_cm,
                    g.epv_cm,
                    g.vel_cm_s,
                    g.cog_cdeg,
                    3,
                    g.satellites,
                )
            )
        iv = self.state_interval_us
        if iv is not None and t >= self._next_state_us:
            self._next_state_us += iv
            if self._next_state_us <= t:
                self._next_state_us = t + iv
            parts.append(self._state_quaternion(t))
        if s.joint_updated:
            parts.append(pk.named_value_float(t // 1000, _ARM_JOINT, plant.truth.joint_rad))
        return b"".join(parts) if len(parts) > 1 else parts[0]

    def _state_quaternion(self, t: int) -> bytes:
        tr = self.plant.truth
        p, v = tr.pos_w, tr.vel_w
        lat, lon, alt = self._geodetic(p[0], -p[1], -p[2])
        q = tr.quat_w_b
        om = tr.omega_b
        sf = tr.specific_force_b
        mg = self._mg_per_m_s2
        return self.packer.hil_state_quaternion(
            t,
            (q[0], q[1], -q[2], -q[3]),
            (om[0], -om[1], -om[2]),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            (_i16(v[0] * 100.0), _i16(-v[1] * 100.0), _i16(-v[2] * 100.0)),
            (_i16(sf[0] * mg), _i16(-sf[1] * mg), _i16(-sf[2] * mg)),
        )


def ned_to_geodetic_fast(
    n: float, e: float, d: float, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> tuple[float, float, float]:
    """``frames.ned_to_geodetic`` in plain floats (the same formulas, no numpy), for 200 Hz."""
    return _Geodetic(lat0_deg, lon0_deg, alt0_m)(n, e, d)


class _Geodetic:
    """``ned_to_geodetic_fast`` about one home, its trigonometry of the home computed once."""

    __slots__ = ("_alt0", "_cos_lat0", "_lat0_deg", "_lon0", "_lon0_deg", "_radius", "_sin_lat0")

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float) -> None:
        self._lat0_deg, self._lon0_deg, self._alt0 = lat0_deg, lon0_deg, alt0_m
        lat0 = math.radians(lat0_deg)
        self._lon0 = math.radians(lon0_deg)
        self._sin_lat0, self._cos_lat0 = math.sin(lat0), math.cos(lat0)
        self._radius = frames.EARTH_RADIUS_M

    def __call__(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        x, y = n / self._radius, e / self._radius
        c = math.sqrt(x * x + y * y)
        if c == 0.0:
            return self._lat0_deg, self._lon0_deg, self._alt0 - d
        sin_c, cos_c = math.sin(c), math.cos(c)
        s0, c0 = self._sin_lat0, self._cos_lat0
        lat = math.asin(cos_c * s0 + x * sin_c * c0 / c)
        lon = self._lon0 + math.atan2(y * sin_c, c * c0 * cos_c - x * s0 * sin_c)
        return math.degrees(lat), math.degrees(lon), self._alt0 - d


def _set_rcvtimeo(sock: socket.socket, timeout_s: float) -> bool:
    """Bound a blocking socket's reads by SO_RCVTIMEO (struct timeval); False if unsupported."""
    sec = int(timeout_s)
    usec = max(1, round((timeout_s - sec) * 1e6)) if sec == 0 else round((timeout_s - sec) * 1e6)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
    except (OSError, struct.error):
        return False
    return True


class Px4Conn(Protocol):
    """What the plant's PX4 link needs of a connection: ``recv`` returns what arrived, raises
    TimeoutError / BlockingIOError when a ``bounded`` read found nothing, b"" once closed."""

    bounded: bool

    def sendall(self, data: bytes) -> None: ...
    def recv(self, bufsize: int) -> bytes: ...
    def readable(self, timeout_s: float) -> bool: ...
    def close(self) -> None: ...


class SocketConn:
    """The plant's end of the PX4 simulator link on a connected TCP socket: blocking, with
    TCP_NODELAY; its reads bounded by SO_RCVTIMEO (``bounded``) where the platform has it, one
    syscall a tick, else the lockstep wait bounds them with ``readable``."""

    def __init__(self, sock: socket.socket, timeout_s: float) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)  # blocking: no poll() before each send and recv
        self.sock = sock
        self.bounded = _set_rcvtimeo(sock, timeout_s)
        self.sendall = sock.sendall
        self.recv = sock.recv

    def readable(self, timeout_s: float) -> bool:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        return bool(ready)

    def close(self) -> None:
        self.sock.close()


class Px4Listener:
    """The PX4 simulator protocol's TCP server (PROTOCOLS.md section 1: the simulator listens on
    4560 + N, PX4 connects): one autopilot connection, handed to ``Px4Bridge.attach``."""

    def __init__(self, host: str = "127.0.0.1", port: int = 4560) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(1)
        self.sock = srv
        self.host = host
        self.port = int(srv.getsockname()[1])

    def accept(self, lockstep_timeout_s: float, timeout_s: float | None = None) -> SocketConn:
        self.sock.settimeout(timeout_s)
        try:
            conn, _addr = self.sock.accept()
        except TimeoutError:
            raise BridgeError(f"no autopilot connected within {timeout_s} s") from None
        return SocketConn(conn, lockstep_timeout_s)

    def close(self) -> None:
        self.sock.close()


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))


@dataclass
class Px4Counters:
    ticks: int = 0
    answers: int = 0
    stale_answers: int = 0
    future_answers: int = 0  # stamped after the newest HIL_SENSOR sent: answers nothing
    bad_controls: int = 0  # a non-finite motor or servo command: dropped
    heartbeats: int = 0
    commands: int = 0
    ignored: int = 0


class Px4Bridge:
    """PX4 simulator-protocol server for one autopilot connection."""

    def __init__(
        self,
        plant: Plant,
        pacer: Pacer,
        *,
        timeout_s: float = 2.0,
        hooks: tuple[Hook, ...] = (),
        pipeline: bool = False,
    ) -> None:
        self.plant = plant
        self.pacer = pacer
        self.timeout_s = timeout_s
        self.hooks = hooks
        #: Pipelined lockstep (docs/INTERFACES.md): step t_k -> t_k+1 with the answer to the
        #: HIL_SENSOR of t_k-1 (one sensor period of actuator latency), so the physics of a tick
        #: runs while the autopilot computes the answer to the last sample. Only for an autopilot
        #: that answers every HIL_SENSOR in order (udt-autopilot); PX4 may answer two samples
        #: with one message and would then stall the lockstep.
        self.pipeline = pipeline
        self.packer = MavlinkPacker(PLANT_SYSID, PLANT_COMPID)
        self.encoder = Px4Encoder(plant, self.packer)
        self.parser = FrameParser()
        self.counters = Px4Counters()
        self._conn: Px4Conn | None = None
        self._lockstep = False
        self._answered = False
        self._first_sent_us = -1
        self._last_sent_us = -1
        self._expect_us = -1  # the HIL_SENSOR whose answer the next step uses
        self._applied_us = -1  # the stamp of the answer in _motors / _servo
        self._early: tuple[int, float, float, float, float, float] | None = None
        self._motors = [0.0, 0.0, 0.0, 0.0]
        self._servo = 0.0
        self._channel = plant.scenario.arm.channel
        self._handlers: dict[int, Callable[[Frame], None]] = {
            MSG_ID["HIL_ACTUATOR_CONTROLS"]: self._on_actuator_controls,
            MSG_ID["COMMAND_LONG"]: self._on_command_long,
            MSG_ID["HEARTBEAT"]: self._on_heartbeat,
        }

    @property
    def lockstep(self) -> bool:
        """True once the first HIL_ACTUATOR_CONTROLS arrived."""
        return self._lockstep

    def summary(self) -> str:
        """Link counters, one line (malformed input is counted here, never raised)."""
        c, p = self.counters, self.parser
        return (
            f"ticks={c.ticks} answers={c.answers} stale_answers={c.stale_answers} "
            f"future_answers={c.future_answers} bad_controls={c.bad_controls} "
            f"commands={c.commands} heartbeats={c.heartbeats} ignored={c.ignored} "
            f"frames_in={p.frames} bad_crc={p.bad_crc} garbage_bytes={p.garbage_bytes} "
            f"garbage_runs={p.garbage_runs} "
            f"unknown_msgid={p.unknown_msgid}"
        )

    def attach(self, conn: Px4Conn) -> None:
        """Serve the autopilot connected through ``conn``: a ``SocketConn`` from
        ``Px4Listener.accept``, or an in-process
        ``firmware_interface.mavlink.memory.MemorySocket`` whose reads step the autopilot."""
        self._conn = conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn = None

    # ---- the loop ----
    def run(self, duration_s: float) -> None:
        """Run until sim time reaches duration_s (from t = 0); raises BridgeError subclasses."""
        plant = self.plant
        end_us = round(duration_s * 1e6)
        period_us = plant.substeps * plant.dt_us
        self.pacer.anchor(plant.time_us)
        free_speed = self.pacer.speed if self.pacer.speed is not None else 1.0
        # free-run: sensors at (speed x) real time until the first actuator message
        while not self._lockstep:
            if plant.time_us >= end_us:
                return
            self._step_and_send()
            self._poll_until(self.pacer.deadline(plant.time_us, speed=free_speed))
        self.pacer.anchor(plant.time_us)
        while plant.time_us < end_us:
            if not self._answered:
                self._wait_answer()
            self._answered = False
            self.pacer.wait_until(plant.time_us + period_us)
            self._step_and_send()

    def _step_and_send(self) -> None:
        plant = self.plant
        plant.step(self._motors, self._servo)
        data = self.encoder.tick()
        t = plant.time_us
        if self._first_sent_us < 0:
            self._first_sent_us = t
        prev = self._last_sent_us
        self._last_sent_us = t
        self.counters.ticks += 1
        self._send(data)
        if self.pipeline and self._lockstep and prev >= 0:
            # the next step uses the answer to the sample before this one
            self._expect_us = prev
            if self._applied_us == prev:
                self._answered = True  # (entering the lockstep: that answer held one more step)
            else:
                e = self._early
                if e is not None and e[0] == prev:
                    self._early = None
                    self._apply(e[1], e[2], e[3], e[4], e[5], prev)
        else:
            self._expect_us = t
        for h in self.hooks:
            h(plant)

    def _send(self, data: bytes) -> None:
        assert self._conn is not None
        try:
            self._conn.sendall(data)
        except OSError as exc:
            raise AutopilotGoneError(
                f"autopilot gone: the connection failed at sim time {self.plant.time_us} us: {exc}"
            ) from None

    def _receive(self, timeout_s: float | None) -> bool:
        """Read and dispatch what arrives; False if nothing came.

        ``timeout_s=None`` is the lockstep wait: a plain blocking recv bounded by the socket's
        SO_RCVTIMEO (set in ``accept``), one syscall a tick where a Python socket timeout would
        add a poll() before every recv and send. Otherwise wait up to timeout_s with select().
        """
        conn = self._conn
        assert conn is not None
        if timeout_s is not None and not conn.readable(max(0.0, timeout_s)):
            return False
        try:
            data = conn.recv(1 << 16)
        except (TimeoutError, BlockingIOError):  # SO_RCVTIMEO expired
            return False
        except OSError as exc:
            raise AutopilotGoneError(
                f"autopilot gone: the connection failed at sim time {self.plant.time_us} us: {exc}"
            ) from None
        if not data:
            raise AutopilotGoneError(
                f"autopilot gone: it closed the simulator connection at sim time {self.plant.time_us} us"
            )
        handlers = self._handlers
        for fr in self.parser.feed(data):
            h = handlers.get(fr.msgid)
            if h is None:
                self.counters.ignored += 1
            else:
                h(fr)
        return True

    def _poll_until(self, deadline: float) -> None:
        while not self._lockstep:
            remaining = deadline - wall_s()
            if remaining <= 0.0:
                self._receive(0.0)  # still drain what is there
                return
            self._receive(remaining)

    def _wait_answer(self) -> None:
        conn = self._conn
        assert conn is not None
        deadline = wall_s() + self.timeout_s
        while True:
            self._receive(None if conn.bounded else max(0.0, deadline - wall_s()))
            if self._answered:
                return
            # the wall clock is read only when a read ended without the answer (rare)
            if wall_s() >= deadline:
                raise LockstepTimeoutError(
                    f"lockstep timeout: no HIL_ACTUATOR_CONTROLS within run.lockstep_timeout_s = "
                    f"{self.timeout_s:g} s for HIL_SENSOR time_usec {self._expect_us}"
                )

    # ---- handlers ----
    def _on_actuator_controls(self, fr: Frame) -> None:
        a = decode_hil_actuator_controls(fr.payload)
        t = a.time_usec
        # An answer to a HIL_SENSOR older than the one the next step uses (free-run backlog, or
        # a second answer to the same tick) must not step the world again; once in lockstep,
        # neither may one stamped before any sample was sent.
        if (t < self._expect_us and (self._lockstep or t >= self._first_sent_us)) or (
            t == self._applied_us and self._lockstep
        ):
            self.counters.stale_answers += 1
            return
        # PX4 stamps its answer with its lockstep clock, the newest HIL_SENSOR's time_usec: a
        # later stamp answers a sample never sent (a forged or corrupted frame).
        if t > self._last_sent_us:
            self.counters.future_answers += 1
            return
        c = a.controls
        servo = c[self._channel]
        if not (all(map(math.isfinite, c[:4])) and math.isfinite(servo)):
            self.counters.bad_controls += 1
            return
        self.counters.answers += 1
        armed = a.mode & MODE_FLAG_SAFETY_ARMED
        c0, c1, c2, c3 = (c[0], c[1], c[2], c[3]) if armed else (0.0, 0.0, 0.0, 0.0)
        if self.pipeline and self._lockstep and t > self._expect_us:
            # pipelined: the answer to the newest sample, ahead of the one the next step uses
            # (both can come in one read); kept until it is the one
            self._early = (t, c0, c1, c2, c3, servo)
            return
        self._apply(c0, c1, c2, c3, servo, t)
        self._lockstep = True

    def _apply(self, c0: float, c1: float, c2: float, c3: float, servo: float, t: int) -> None:
        m = self._motors
        m[0], m[1], m[2], m[3] = c0, c1, c2, c3
        self._servo = servo
        self._applied_us = t
        self._answered = True

    def _on_command_long(self, fr: Frame) -> None:
        f = decode(fr).fields
        self.counters.commands += 1
        cmd = int(f["command"])
        result = _MAV_RESULT_UNSUPPORTED
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL and int(f["param1"]) == _MSG_HIL_STATE_QUATERNION:
            self.encoder.set_state_interval(float(f["param2"]))
            result = _MAV_RESULT_ACCEPTED
        self._send(self.packer.command_ack(cmd, result, fr.sysid, fr.compid))

    def _on_heartbeat(self, fr: Frame) -> None:
        self.counters.heartbeats += 1  # PX4's heartbeat carries nothing the plant needs


# ---- ArduPilot --------------------------------------------------------------------------


@dataclass
class ArduPilotCounters:
    packets: int = 0
    replies: int = 0
    duplicates: int = 0
    resent: int = 0  # duplicates answered with the cached reply (counted in replies too)
    malformed: int = 0
    resets: int = 0
    missed_frames: int = 0
    foreign: int = 0  # servo packets from another address than the controller's: dropped


class ArduPilotBridge:
    """ArduPilot SITL JSON physics server (UDP)."""

    def __init__(
        self,
        plant: Plant,
        pacer: Pacer,
        *,
        host: str = "127.0.0.1",
        port: int = 9002,
        timeout_s: float = 2.0,
        hooks: tuple[Hook, ...] = (),
        on_reset: Callable[[], None] | None = None,
    ) -> None:
        self.plant = plant
        self.pacer = pacer
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self.hooks = hooks
        self.on_reset = on_reset
        self.counters = ArduPilotCounters()
        self._sock: socket.socket | None = None
        self._last_count: int | None = None
        #: the address of the first valid servo packet: the controller for the plant's life
        self._controller: tuple[str, int] | None = None
        self._last_reply: bytes | None = None
        self._dup_run = 0  # re-sends of the current frame seen so far
        self._carry = 0.0
        self._servo_index = plant.scenario.arm.ardupilot_servo - 1

    def summary(self) -> str:
        """Link counters, one line (malformed packets are counted here, never raised)."""
        c = self.counters
        return (
            f"packets={c.packets} replies={c.replies} duplicates={c.duplicates} resent={c.resent} "
            f"malformed={c.malformed} resets={c.resets} missed_frames={c.missed_frames} "
            f"foreign={c.foreign}"
        )

    def listen(self) -> int:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.host, self.port))
        self._sock = s
        self.port = s.getsockname()[1]
        return self.port

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def steps_for(self, frame_rate: int) -> int:
        """Whole physics steps for one frame of 1 / frame_rate s; the remainder carries over."""
        self._carry += self.plant.scenario.physics.rate_hz / frame_rate
        n = int(self._carry + 1e-9)
        if n < 1:
            n = 1  # a frame must advance time (ArduPilot needs a positive timestep)
        self._carry = max(0.0, self._carry - n)
        return n

    def run(self, duration_s: float) -> None:
        plant = self.plant
        sock = self._sock
        assert sock is not None, "listen() first"
        end_us = round(duration_s * 1e6)
        c = self.counters
        self.pacer.anchor(plant.time_us)
        # blocking socket (no poll() before every recvfrom / sendto); ArduPilot sends nothing
        # until a MAVLink client connects, so the first packet is waited for without a limit,
        # then SO_RCVTIMEO bounds every wait (or a socket timeout where that option is missing)
        sock.settimeout(None)
        limited = False
        while plant.time_us < end_us:
            if not limited and self._last_count is not None:
                limited = True
                if not _set_rcvtimeo(sock, self.timeout_s):
                    sock.settimeout(self.timeout_s)
            try:
                data, addr = sock.recvfrom(4096)
            except (TimeoutError, BlockingIOError):
                raise LockstepTimeoutError(
                    f"lockstep timeout: no servo packet within run.lockstep_timeout_s = "
                    f"{self.timeout_s:g} s after frame {self._last_count}"
                ) from None
            try:
                pkt = parse_servo_packet(data)
            except MalformedPacketError:
                c.malformed += 1
                continue
            if self._controller is None:
                self._controller = addr
            elif addr != self._controller:
                # Another sender would step the world and could reset it (a lower frame count):
                # only the ArduPilot that spoke first drives the plant, as one SITL drives one
                # physics backend. A restarted ArduPilot (a new socket) needs a new plant.
                c.foreign += 1
                continue
            c.packets += 1
            last = self._last_count
            if last is not None:
                if pkt.frame_count == last:
                    # ArduPilot re-sends a frame after ~1 s without a reply (SIM_JSON.cpp
                    # recv_fdm), its frame counter unchanged. The first re-send may have
                    # crossed our reply (the plant was held up): answering it too would leave
                    # ArduPilot one reply ahead for good. A second one means the reply is lost:
                    # the same reply again (same state and timestamp, no physics step).
                    c.duplicates += 1
                    self._dup_run += 1
                    if self._dup_run >= 2 and self._last_reply is not None:
                        c.resent += 1
                        c.replies += 1
                        sock.sendto(self._last_reply, addr)
                    continue
                if pkt.frame_count < last:
                    c.resets += 1
                    plant.reset()
                    self._carry = 0.0
                    self.pacer.anchor(0)
                    if self.on_reset is not None:
                        self.on_reset()
                elif pkt.frame_count > last + 1:
                    c.missed_frames += pkt.frame_count - last - 1
            self._last_count = pkt.frame_count
            self._dup_run = 0
            pwm = pkt.pwm
            plant.set_motors(
                (
                    pwm_to_motor(pwm[0]),
                    pwm_to_motor(pwm[1]),
                    pwm_to_motor(pwm[2]),
                    pwm_to_motor(pwm[3]),
                )
            )
            si = self._servo_index
            plant.set_servo(pwm_to_servo(pwm[si]) if si < len(pwm) else 0.0)
            n = self.steps_for(pkt.frame_rate)
            self.pacer.wait_until(plant.time_us + n * plant.dt_us)
            plant.advance(n)
            c.replies += 1  # counted first: a reply on the wire is always in the counters
            reply = self._last_reply = self._reply()
            sock.sendto(reply, addr)
            for h in self.hooks:
                h(plant)

    def _reply(self) -> bytes:
        plant = self.plant
        tr = plant.truth
        s = plant.sensors
        p, v, q = tr.pos_w, tr.vel_w, tr.quat_w_b
        return build_reply(
            plant.time_us * 1e-6,
            s.gyro_frd,
            s.accel_frd,
            (p[0], -p[1], -p[2]),
            (v[0], -v[1], -v[2]),
            (q[0], q[1], -q[2], -q[3]),
        )
