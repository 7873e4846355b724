"""``udt-offboard``: the companion node (issue 5; docs/INTERFACES.md "Autopilot <-> companion").

    udt-offboard --connect CONN --autopilot px4|ardupilot (--case N | --scenario FILE)
                 [--signing-key FILE [--setup-signing]] [--record-to FILE] [--summary-out FILE]

CONN is a link-layer URL: ``udpin:0.0.0.0:14540`` (PX4's onboard link, the simulated
autopilot), ``tcp:127.0.0.1:5760`` (ArduPilot SITL), ``serial:/dev/ttyAMA0:921600`` (a flight
controller wired to a companion computer).

One control step per HIGHRES_IMU (the autopilot's time_usec is the sim time): both wrench
observers, the mission state machine, then the messages of the step in this order: commands
(mode, arm, servo, stream rates), DEBUG_VECT "F_EXT" / "M_EXT" (world NED), and last exactly one
SET_ATTITUDE_TARGET stamped time_boot_ms = HIGHRES_IMU.time_usec // 1000 (companion lockstep).
The setpoint stream therefore never stops while telemetry flows; the autopilot's own offboard
loss failsafe covers a companion that dies.

DEBUG_VECT "F_EXT" is the estimated contact force ON the vehicle (the surface pushing the tool),
world NED, N, with the arm's gravity D and the hover bias removed; "M_EXT" the matching torque
about the body CoG, world NED, N m. Both from the Kalman observer.

Exit status: 0 iff the mission reached DONE; 2 with one line on stderr when the scenario or the
requested pose is refused before anything flies; 1 otherwise (aborted, link silent).

Base install only: pymavlink, numpy, scipy, filterpy, pyserial. Nothing here (or in what it imports)
imports PyBullet or Rerun. The wall clock is read only by the CLI loop (link silence timeouts
and the per-step cost figure), never by the estimation or control code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from firmware_interface.companion_clock import ClockReport
from firmware_interface.dialects import Dialect, DialectError, Target, get_dialect
from firmware_interface.mavlink import (
    Dispatcher,
    HeartbeatMonitor,
    Link,
    LinkConfigError,
    LinkError,
    udp_peer,
    wall_clock,
)
from firmware_interface.scenario import Scenario, ScenarioError, resolve
from firmware_interface.signing import SigningConfig, SigningError, load_key
from firmware_interface.tap import Tap
from udt_sitl.companion import model
from udt_sitl.companion.mission import (
    Mission,
    MissionPlan,
    MissionPlanError,
    Phase,
    Request,
    Telemetry,
    plan_mission,
)
from udt_sitl.companion.observer import (
    HybridWrenchObserver,
    KalmanWrenchObserver,
    ObserverDivergedError,
    WrenchEstimate,
    sample_from_wire,
)
from udt_sitl.companion.thrust import RotorModel

__all__ = ["OffboardNode", "build_parser", "main"]

#: Heartbeat loss on sim time (MAVSDK's 3 s heartbeat timeout, PROTOCOLS.md sec. 2).
HEARTBEAT_TIMEOUT_US = 3_000_000
#: Wall-clock gap without an IMU sample after which the last setpoint is re-sent (s); PX4
#: needs > 2 Hz (PROTOCOLS.md sec. 2), this keeps 10 Hz.
KEEPALIVE_S = 0.1
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_LOCAL_POSITION_NED = 32
#: ATTITUDE, GLOBAL_POSITION_INT, ATTITUDE_TARGET, ODOMETRY (PX4 onboard defaults, unused here).
UNUSED_STREAMS = (30, 33, 83, 331)
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8


_DEBUG_VECT_ID = mavlink2.MAVLINK_MSG_ID_DEBUG_VECT
_DEBUG_VECT_CRC = bytes([mavlink2.MAVLink_debug_vect_message.crc_extra])
_SET_ATTITUDE_TARGET_ID = mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
_SET_ATTITUDE_TARGET_CRC = bytes([mavlink2.MAVLink_set_attitude_target_message.crc_extra])
_F_EXT = b"F_EXT"
_M_EXT = b"M_EXT"


def _msg_id(name: str) -> int:
    return int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))


#: How often an unanswered parameter is asked for again, and how long before it counts as
#: missing (sim time: a firmware that lacks the name answers nothing, PX4 and ArduPilot alike).
PARAM_RETRY_US = 1_000_000
#: The largest forward step of the autopilot's IMU time stamps taken as is (250 periods at
#: 250 Hz: a longer silence is a lost link, which the heartbeat timeout handles); a sample
#: further ahead counts only when IMU_RESYNC_SAMPLES in a row agree (a forged 2^62 had
#: jumped the node's clock, and every real sample after it was "stale")
IMU_MAX_STEP_US = 1_000_000
IMU_RESYNC_SAMPLES = 5
#: The keep-alive re-sends the last setpoint only this long (wall clock) after the last
#: control step: past it the autopilot's own offboard-loss failsafe must be free to act
KEEPALIVE_MAX_S = 3.0
#: The largest forward step of a mocap stream's time stamps that is still taken (a 1 s gap is
#: a stream stalled far beyond any EKF's patience; a bigger jump is a clock gone wrong)
MOCAP_MAX_GAP_US = 1_000_000
#: SET_GPS_GLOBAL_ORIGIN is sent again this often until the autopilot has a local position
ORIGIN_RETRY_US = 1_000_000
PARAM_TIMEOUT_US = 20_000_000


class ParamCheck:
    """Firmware parameters a run needs (``--expect-param NAME=VALUE``: the launcher's SITL
    settings), read back with PARAM_REQUEST_READ -> PARAM_VALUE before the mission arms. A value
    that differs, or none within PARAM_TIMEOUT_US of the first request, is the mission's abort
    line before flight, naming the parameter."""

    def __init__(self, expected: dict[str, float]) -> None:
        self.expected = dict(expected)
        self.got: dict[str, float] = {}
        self.t_first_us: int | None = None
        self._t_req_us = -(10**12)

    def on_value(self, name: str, value: float) -> None:
        if name in self.expected:
            self.got[name] = value

    @property
    def pending(self) -> list[str]:
        return [n for n in self.expected if n not in self.got]

    def due(self, t_us: int) -> list[str]:
        """The names to ask for now (every PARAM_RETRY_US while any is unanswered)."""
        todo = self.pending
        if not todo or t_us - self._t_req_us < PARAM_RETRY_US:
            return []
        self._t_req_us = t_us
        if self.t_first_us is None:
            self.t_first_us = t_us
        return todo

    def error(self, t_us: int) -> str:
        for n, want in self.expected.items():
            got = self.got.get(n)
            # the value as the firmware stores it: a float32 (relative eps 6e-8), or an integer
            if got is not None and abs(got - want) > 1e-6 * max(1.0, abs(want)):
                return f"parameter {n} is {got:g} on the autopilot, the run needs {want:g}"
        late = self.pending
        if late and self.t_first_us is not None and t_us - self.t_first_us > PARAM_TIMEOUT_US:
            return (
                f"parameter {', '.join(late)} not read back within {PARAM_TIMEOUT_US // 10**6} s "
                "(no PARAM_VALUE: the firmware may not have it)"
            )
        return ""


class OffboardNode:
    """Telemetry handlers, the control step, and the messages it sends. No sockets of its own:
    it sends through the given ``Link`` and is fed by ``dispatch``."""

    def __init__(
        self,
        scenario: Scenario,
        plan: MissionPlan,
        link: Link,
        dialect: Dialect,
        autopilot: str,
        tap: Tap | None = None,
        log: Any = sys.stderr,
        expect_params: dict[str, float] | None = None,
        setup_signing: bool = False,
    ) -> None:
        self.s = scenario
        self.plan = plan
        self.link = link
        self.d = dialect
        self.autopilot = autopilot
        self.tap = tap if tap is not None else Tap(None)
        self.log = log
        self.kalman = KalmanWrenchObserver(scenario)
        self.hybrid = HybridWrenchObserver(scenario)
        self.use_hybrid = scenario.companion.observer.kind == "hybrid"
        self.mission = Mission(scenario, plan, autopilot, on_transition=self._on_transition)
        self.hb = HeartbeatMonitor(HEARTBEAT_TIMEOUT_US)
        self.unsigned_heartbeats = 0
        #: hand the link's key to the autopilot with SETUP_SIGNING (ArduPilot) until it signs
        self.setup_signing = setup_signing and link.signed
        self.signing_setups = 0
        self.rotors = RotorModel(scenario.vehicle)
        #: Called between the stages of a control step (see ``--share-cpu``): a no-op, or
        #: os.sched_yield when the node has no CPU of its own in a lockstep run.
        self.yield_cpu: Callable[[], None] = _no_yield
        self._t_prev_us: int | None = None
        self.control_hz = scenario.companion.control_rate_hz
        # Latest telemetry (wire frames as received), as floats.
        self.q_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.pos_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.position_seen = False  # a LOCAL_POSITION_NED arrived (the mission arms after it)
        self.vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.m_b = scenario.vehicle.mass_body_kg
        self.motors: list[float] | None = None
        self.joint_rad: float | None = None
        self.armed = False
        self.mode = "UNKNOWN"
        self.heartbeats = 0
        self._hb_pending = False
        self.imu_count = 0
        self.steps = 0
        self.t_us = 0
        self.thrust_sp_n = 0.0
        self._last_hb_sent_us = -(10**12)
        self.acks: dict[int, int] = {}
        # The arguments of the last SET_ATTITUDE_TARGET (``last_setpoint`` builds the message).
        self._setpoint_fields: tuple[Any, ...] | None = None
        self.keepalives = 0
        self.said_goodbye = False
        self.mocap_forwarded = 0
        self.mocap_dropped = 0
        self.last_status = ""  # the autopilot's last STATUSTEXT, at the sim time it came
        self.last_status_t_us = -1
        self.imu_jumps = 0  # IMU samples dropped for a forward jump of their time stamp
        self.imu_stale = 0  # IMU samples dropped for a time stamp before the last one
        self.imu_nonfinite = 0  # IMU samples dropped for a non-finite value
        self._jump_run: list[int] = []
        self._t_origin_us = -(10**12)
        self._mocap_t_us: int | None = None
        self.est: WrenchEstimate | None = None
        self.est_h: WrenchEstimate | None = None
        self.estimate_ok = True
        self.hold: dict[str, list[float]] = {"des": [], "kalman": [], "hybrid": []}
        self.params = ParamCheck(expect_params or {})
        self.motor_messages = 0
        self.dispatcher = Dispatcher()
        d = self.dispatcher
        d.on("HEARTBEAT", self._on_heartbeat)
        d.on("ATTITUDE_QUATERNION", self._on_attitude)
        d.on("LOCAL_POSITION_NED", self._on_local_position)
        d.on(dialect.motor_message, self._on_motors)
        if dialect.motor_message != "ACTUATOR_OUTPUT_STATUS":
            d.on("ACTUATOR_OUTPUT_STATUS", self._on_motors)
        d.on("NAMED_VALUE_FLOAT", self._on_named_value)
        d.on("COMMAND_ACK", self._on_ack)
        d.on("STATUSTEXT", self._on_statustext)
        d.on("PARAM_VALUE", self._on_param_value)
        d.on(dialect.imu_message, self._on_imu)

    # -- telemetry handlers ------------------------------------------------------------------

    def _say(self, text: str) -> None:
        print(f"udt-offboard: {text}", file=self.log, flush=True)

    def _poweroff(self) -> Any:
        return self.d.mav.heartbeat_encode(
            MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_POWEROFF
        )

    def goodbye(self) -> None:
        """The last HEARTBEAT, MAV_STATE_POWEROFF: this component is shutting down (MAVLink's
        way to say so), so an autopilot waiting for it in lockstep stops waiting. Sent once:
        the step that ends the mission sends it with its setpoint (``step``)."""
        if self.said_goodbye:
            return
        self.said_goodbye = True
        with contextlib.suppress(LinkError, OSError):
            self.link.send(self._poweroff())

    def _send_signing_key(self, msg: Any) -> None:
        """SETUP_SIGNING with the link's key to an autopilot that does not sign yet, on each of
        its unsigned heartbeats until a signed one comes (ArduPilot stores the key and from then
        on signs on every link and refuses unsigned frames on all but its first)."""
        key = self.link.signing_key
        assert key is not None
        self.link.send(
            mavlink2.MAVLink_setup_signing_message(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                list(key),
                self.link.signing_timestamp(),
            )
        )
        self.signing_setups += 1
        if self.signing_setups == 1:
            self._say(
                f"sent the signing key to system {msg.get_srcSystem()} (SETUP_SIGNING); "
                "waiting for its signed heartbeat"
            )

    def _on_heartbeat(self, msg: Any) -> None:
        if not self.d.is_autopilot(msg):
            return  # a GCS or another companion
        if self.link.signed and not msg._signed:
            # the link lets unsigned HEARTBEATs through (discovery), but on a signed link the
            # autopilot signs its own: an unsigned one could fake a disarm or a mode change
            self.unsigned_heartbeats += 1
            if self.setup_signing and self.heartbeats == 0:
                self._send_signing_key(msg)
            return
        src = Target(msg.get_srcSystem(), msg.get_srcComponent())
        if self.heartbeats == 0:
            # commands and setpoints go to the autopilot that answered (PX4 instance N is
            # system N + 1: rcS sets MAV_SYS_ID from the instance)
            self.d.target = src
        elif src != self.d.target:
            return  # another autopilot on the same link
        self.heartbeats += 1
        self.armed = self.d.is_armed(msg)
        self.mode = self.d.decode_mode(msg)
        # HEARTBEAT has no time stamp: it counts at the sim time of the next IMU sample.
        self._hb_pending = True
        if self.heartbeats <= 3:
            # on the autopilot's first heartbeats (PX4's onboard link may stream HIGHRES_IMU
            # before its first one): the setup parameters and the streams, three times over
            # for a lossy link
            self._request_streams()

    def _request_streams(self) -> None:
        hz = self.control_hz
        # Streams of PX4's onboard set that the node does not read are switched off: every one
        # costs packing, parsing and dispatch in two programs per tick.
        msgs = [self.d.set_message_interval(m, 0.0) for m in UNUSED_STREAMS]
        msgs += [
            self.d.set_message_interval(MSG_ID_ATTITUDE_QUATERNION, hz),
            self.d.set_message_interval(MSG_ID_LOCAL_POSITION_NED, hz),
            self.d.set_message_interval(_msg_id(self.d.motor_message), hz),
            # The IMU stream last: the other streams of a tick then precede the step it triggers.
            self.d.set_message_interval(_msg_id(self.d.imu_message), hz),
        ]
        # The firmware parameters the mission needs (PX4: no RC, arm output function; ArduPilot:
        # GUID_OPTIONS = 8 thrust as thrust, a free servo output), before the mode switch.
        msgs[:0] = self.d.offboard_setup(arm_cfg=self.s.arm)
        self.link.send_many(msgs)

    def _on_attitude(self, msg: Any) -> None:
        self.q_ned_frd = (msg.q1, msg.q2, msg.q3, msg.q4)

    def _on_local_position(self, msg: Any) -> None:
        self.pos_ned = (msg.x, msg.y, msg.z)
        self.position_seen = True
        self.vel_ned = (msg.vx, msg.vy, msg.vz)

    def _on_motors(self, msg: Any) -> None:
        self.motors = self.d.motor_outputs(msg)
        self.motor_messages += 1

    def _on_param_value(self, msg: Any) -> None:
        raw = msg.param_id
        name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).split(
            "\x00", 1
        )[0]
        self.params.on_value(name, self.d.param_value(float(msg.param_value), int(msg.param_type)))

    def _on_named_value(self, msg: Any) -> None:
        name = msg.name
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        if name.rstrip("\x00") == "ARM_JOINT":
            self.joint_rad = float(msg.value)

    def _on_ack(self, msg: Any) -> None:
        self.acks[int(msg.command)] = int(msg.result)
        if msg.result not in (0, 5):  # ACCEPTED, IN_PROGRESS
            self._say(f"command {msg.command} answered with MAV_RESULT {msg.result}")

    def _on_statustext(self, msg: Any) -> None:
        text = msg.text.decode("ascii", "replace") if isinstance(msg.text, bytes) else str(msg.text)
        text = text.rstrip(chr(0))
        self._say(f"autopilot: {text}")
        self.last_status = text
        self.last_status_t_us = self.t_us
        # at the sim time of the last IMU sample (STATUSTEXT has no time stamp)
        self.tap.text(self.t_us, "companion/statustext", text, severity=int(msg.severity))

    # -- the control step --------------------------------------------------------------------

    def _on_imu(self, msg: Any) -> None:
        t_us = int(msg.time_usec) if hasattr(msg, "time_usec") else 1000 * int(msg.time_boot_ms)
        if t_us < self.t_us:
            self.imu_stale += 1
            return  # a stale or reordered sample: one step per new IMU time
        if self.imu_count and t_us - self.t_us > IMU_MAX_STEP_US and not self._resync(t_us):
            return  # a forward jump (a forged sample) is not the autopilot's clock
        acc, gyr = self.d.imu(msg)
        if not (all(map(math.isfinite, acc)) and all(map(math.isfinite, gyr))):
            self.imu_nonfinite += 1
            return  # the observer and the clock must not take it
        self.imu_count += 1
        self.t_us = t_us
        # Any fresh IMU sample proves the link as well as a heartbeat does; on a lossy radio
        # (10 % loss) three 1 Hz heartbeats in a row go missing every few minutes.
        if self._hb_pending or self.hb.seen:
            self.hb.feed(t_us)
            self._hb_pending = False
        self.step(t_us, acc, gyr)

    def _resync(self, t_us: int) -> bool:
        """A sample more than IMU_MAX_STEP_US ahead of the clock is dropped and counted, unless
        IMU_RESYNC_SAMPLES of them in a row agree on the new time (each within
        IMU_MAX_STEP_US of the one before): then the autopilot's clock did move (a reboot, a
        long outage) and the node follows it."""
        self.imu_jumps += 1
        run = self._jump_run
        if run and 0 <= t_us - run[-1] <= IMU_MAX_STEP_US:
            run.append(t_us)
        else:
            self._jump_run = run = [t_us]
        if len(run) < IMU_RESYNC_SAMPLES:
            return False
        self._say(f"IMU clock moved from {self.t_us} to {t_us} us: following it")
        self._jump_run = []
        return True

    def step(self, t_us: int, accel_frd: Sequence[float], gyro_frd: Sequence[float]) -> None:
        q = self.q_ned_frd
        dt = (t_us - self._t_prev_us) * 1e-6 if self._t_prev_us is not None else 0.0
        self._t_prev_us = t_us
        tau: tuple[float, float, float] = (0.0, 0.0, 0.0)
        if self.motors is not None:
            # Reported motor outputs -> rotor lag -> thrust and torques, once for both observers.
            thrust, tau = self.rotors.step_floats(self.motors, dt)
        else:
            # No motor feedback: the commanded collective thrust, torques unknown (taken as 0).
            thrust = float(self.thrust_sp_n if self.armed else 0.0)
        alpha = self.joint_rad if self.joint_rad is not None else self.mission.joint_cmd_rad
        # The wire -> body conversion once for both observers (and R for the mission).
        smp = sample_from_wire(accel_frd, gyro_frd, self.vel_ned, q, thrust, tau, self.m_b)
        yield_cpu = self.yield_cpu
        yield_cpu()
        try:
            self.est = self.kalman.update_sample(t_us, smp, alpha)
            yield_cpu()
            self.est_h = self.hybrid.update_sample(t_us, smp, alpha)
        except ObserverDivergedError as exc:
            if self.estimate_ok:
                self._say(str(exc))
            self.estimate_ok = False
        used = self.est_h if self.use_hybrid else self.est
        f_loop = used.f_e_n if (used is not None and self.estimate_ok) else math.nan
        R = smp.R
        p0, p1, p2 = self.pos_ned
        v0, v1, v2 = self.vel_ned
        tel = Telemetry(
            t_us,
            np.array([p0, -p1, -p2]),  # NED -> NWU (the bits of * (1, -1, -1))
            np.array([v0, -v1, -v2]),
            R,
            armed=self.armed,
            mode_ok=self.mode == self.d.offboard_mode,
            mode=self.mode,
            last_status=self.last_status,
            last_status_t_us=self.last_status_t_us,
            link_ok=not self.hb.lost(t_us),
            heartbeat_seen=self.hb.seen,
            position_seen=self.position_seen,
            joint_rad=self.joint_rad,
            force_n=f_loop,
            estimate_ok=self.estimate_ok,
            calibrated=self.kalman.calibrated and self.hybrid.calibrated,
            calibration_force_n=self.kalman.calibration_force_n,
            params_ok=not self.params.pending,
            params_error=self.params.error(t_us),
            waiting_for=self._waiting_for(),
        )
        yield_cpu()
        sp, requests = self.mission.step(tel)
        yield_cpu()
        self.thrust_sp_n = sp.thrust_n
        out: list[Any] = []  # message objects, or (msgid, crc_extra, payload) of the fast path
        if t_us - self._last_hb_sent_us >= 1_000_000:
            self._last_hb_sent_us = t_us
            out.append(
                self.d.mav.heartbeat_encode(
                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, 4
                )
            )
        for req, value in requests:
            out.extend(self._request(req, value, t_us))
        if self.hb.seen:
            out.extend(self.d.param_request_read(n) for n in self.params.due(t_us))
            if (
                self.d.external_pose_needs_origin
                and self.s.sensors.position_source == "mocap"
                and not self.position_seen
                and t_us - self._t_origin_us >= ORIGIN_RETRY_US
            ):
                # indoors there is no GPS to give the EKF its origin: the lab's, the world's
                # home, until the autopilot streams its local position (it does once it has one)
                self._t_origin_us = t_us
                w = self.s.world
                out.append(
                    self.d.set_global_origin(w.home_lat_deg, w.home_lon_deg, w.home_alt_m, t_us)
                )
        d = self.d
        if self.est is not None and self.estimate_ok:
            # world NED: (x, -y, -z) of W (the bits of * (1, -1, -1)); R @ tau numpy's product
            f0, f1, f2 = self.est.force_w_floats
            m0, m1, m2 = R.dot(np.array(self.est.torque_floats)).tolist()
            out.append(
                (_DEBUG_VECT_ID, _DEBUG_VECT_CRC, d.debug_vect_payload(_F_EXT, t_us, f0, -f1, -f2))
            )
            out.append(
                (_DEBUG_VECT_ID, _DEBUG_VECT_CRC, d.debug_vect_payload(_M_EXT, t_us, m0, -m1, -m2))
            )
        fields = d.attitude_target_fields(t_us // 1000, sp.q_ned_frd.tolist(), sp.thrust_norm)
        self._setpoint_fields = fields
        out.append(
            (
                _SET_ATTITUDE_TARGET_ID,
                _SET_ATTITUDE_TARGET_CRC,
                d.pack_attitude_target(fields),
            )
        )
        if self.mission.done:
            # the goodbye in the same datagram, after the setpoint: an autopilot in lockstep
            # reads both at the same tick, so a run's records do not depend on when it came
            self.said_goodbye = True
            out.append(self._poweroff())
        self._send_step(out)
        self.steps += 1
        yield_cpu()
        self._record(t_us, sp)

    def _waiting_for(self) -> str:
        """What arming waits for, in words (the ARM timeout's abort line)."""
        why = []
        if not self.position_seen:
            why.append("no LOCAL_POSITION_NED from the autopilot (its estimator has no position)")
        if self.params.pending:
            why.append(f"parameters not read back: {', '.join(self.params.pending)}")
        return "; ".join(why)

    @property
    def last_setpoint(self) -> Any:
        """The last SET_ATTITUDE_TARGET as a pymavlink message (the keep-alive re-sends it)."""
        f = self._setpoint_fields
        return None if f is None else self.d.mav.set_attitude_target_encode(*f)

    def _send_step(self, msgs: list[Any]) -> None:
        """The step's messages in order, as ONE write: on UDP one datagram with several MAVLink
        frames (PX4 and ArduPilot parse every frame of a datagram), which keeps the setpoint
        last and costs one sendto instead of three to five per step. An item is a pymavlink
        message (``Link.encode``) or (msgid, crc_extra, payload) of a message packed by the
        dialect, framed here as ``Link.encode`` frames it (the same bytes, tested): no
        pymavlink object per step on an unsigned link; a signed link frames everything through
        ``Link.encode``."""
        link = self.link
        mav = link.mav
        signed = mav.signing.sign_outgoing
        frames: list[bytes] = []
        for m in msgs:
            if type(m) is not tuple:
                frames.append(link.encode(m))
                continue
            msgid, crc_extra, payload = m
            if signed:
                frames.append(link.encode(self._message(msgid, payload)))
                continue
            frames.append(link.frame_unsigned(msgid, crc_extra, payload))
        link.counters.sent += len(frames)
        link.send_bytes(b"".join(frames))

    def _message(self, msgid: int, payload: bytes) -> Any:
        """The pymavlink message of a dialect-packed payload (the signed path only)."""
        cls = mavlink2.mavlink_map[msgid]
        values = list(cls.unpacker.unpack(payload))
        if msgid == _SET_ATTITUDE_TARGET_ID:
            t, q0, q1, q2, q3, r, p, y, thrust, sysid, comp, mask = values
            return self.d.mav.set_attitude_target_encode(
                t, sysid, comp, mask, [q0, q1, q2, q3], r, p, y, thrust
            )
        t, x, y, z, name = values
        return self.d.mav.debug_vect_encode(name.rstrip(b"\x00"), t, x, y, z)

    def _request(self, req: Request, value: float, t_us: int) -> list[Any]:
        d = self.d
        if req is Request.SET_MODE:
            return [d.set_mode(d.offboard_mode)]
        if req is Request.ARM:
            return [d.arm()]
        if req is Request.DISARM:
            return [d.disarm(force=value > 0.0)]
        if req is Request.JOINT:
            servo = max(-1.0, min(1.0, math.degrees(value) / self.s.arm.servo_range_deg))
            return [d.arm_servo(servo, self.s.arm)]
        if req is Request.CALIBRATE:
            self.kalman.start_calibration(t_us)
            self.hybrid.start_calibration(t_us)
            return []
        raise ValueError(f"unknown mission request {req!r}")

    def _record(self, t_us: int, sp: Any) -> None:
        tap = self.tap
        fk = self.est.f_e_n if self.est is not None else math.nan
        fh = self.est_h.f_e_n if self.est_h is not None else math.nan
        if self.mission.phase is Phase.HOLD:
            self.hold["des"].append(sp.force_des_n)
            self.hold["kalman"].append(fk)
            self.hold["hybrid"].append(fh)
        if not tap.enabled:
            return
        des, thr, thn = float(sp.force_des_n), float(sp.thrust_n), float(sp.thrust_norm)
        roll, alpha = float(sp.roll_rad), float(sp.alpha_rad)
        fe = self.est.force_e_floats if self.est is not None else None
        # the autopilot's own estimate in W (mapped at arming, docs/INTERFACES.md), beside truth
        p0, p1, p2 = self.pos_ned[0], -self.pos_ned[1], -self.pos_ned[2]
        off = self.mission.offset_w
        if off is not None:
            o0, o1, o2 = off.tolist()
            p0, p1, p2 = p0 + o0, p1 + o1, p2 + o2
        v0, v1, v2 = self.vel_ned[0], -self.vel_ned[1], -self.vel_ned[2]
        items: list[tuple[str, float | Sequence[float]]] = [
            ("companion/force_des_n", des),
            ("companion/force_est_n", fk),
            ("companion/force_est_hybrid_n", fh),
        ]
        if fe is not None:
            items.append(("companion/force_est_e", list(fe)))
        items += [
            ("companion/thrust_sp_n", thr),
            ("companion/thrust_sp_norm", thn),
            ("companion/roll_sp_rad", roll),
            ("companion/alpha_sp_rad", alpha),
            ("companion/ap/pos_w", [p0, p1, p2]),
            ("companion/ap/vel_w", [v0, v1, v2]),
        ]
        tap.log_many(t_us, items)

    def _on_transition(self, t_us: int, phase: Phase, why: str) -> None:
        self.tap.text(t_us, "companion/phase", phase.value, why=why)
        self._say(f"t={t_us * 1e-6:.3f} s phase {phase.value}: {why}")

    # -- summary -----------------------------------------------------------------------------

    def forward_mocap(self, msgs: Sequence[Any]) -> None:
        """The lab's pose stream (ODOMETRY datagrams on ``--mocap``) to the autopilot, as its
        estimator fuses it (``Dialect.external_pose``), once the autopilot has been heard.
        Anything else on that port, a pose that is not finite, or a time stamp that does not
        move forward by at most MOCAP_MAX_GAP_US, is counted and dropped."""
        out = []
        for m in msgs:
            if m.get_type() != "ODOMETRY" or not all(
                math.isfinite(v) for v in (m.x, m.y, m.z, *m.q)
            ):
                self.mocap_dropped += 1
                continue
            last = self._mocap_t_us
            t = int(m.time_usec)
            if last is not None and not 0 < t - last <= MOCAP_MAX_GAP_US:
                # a stream's time only moves forward, by its period: a stale, repeated or
                # far-future sample (a forged one) is not the lab's latest pose
                self.mocap_dropped += 1
                continue
            self._mocap_t_us = t
            if self.heartbeats == 0:
                continue  # no autopilot to send to yet (a udpin link has no peer address)
            out.append(self.d.external_pose(m))
        if out:
            self.link.send_many(out)
            self.mocap_forwarded += len(out)

    def summary(self) -> dict[str, Any]:
        def mean(v: list[float]) -> float | None:
            a = np.asarray(v, dtype=float)
            a = a[np.isfinite(a)]
            return float(a[len(a) // 2 :].mean()) if a.size else None

        return {
            "final_phase": self.mission.phase.value,
            "done": self.mission.phase is Phase.DONE,
            "aborted": self.mission.aborted,
            "abort_reason": self.mission.abort_reason,
            "plan": self.plan.describe(),
            "force_desired_n": self.plan.force_n,
            "thrust_desired_n": self.plan.thrust_n,
            "roll_desired_deg": math.degrees(self.plan.roll_rad),
            "alpha_desired_deg": math.degrees(self.plan.alpha_rad),
            "hold_force_est_kalman_n": mean(self.hold["kalman"]),
            "hold_force_est_hybrid_n": mean(self.hold["hybrid"]),
            "observer": self.s.companion.observer.kind,
            "transitions": [
                {"t_s": t * 1e-6, "phase": p, "why": w} for t, p, w in self.mission.transitions
            ],
            "steps": self.steps,
            "keepalives": self.keepalives,
            "imu_jumps_dropped": self.imu_jumps,
            "imu_stale_dropped": self.imu_stale,
            "imu_nonfinite_dropped": self.imu_nonfinite,
            "unsigned_heartbeats_ignored": self.unsigned_heartbeats,
            "signing_setups": self.signing_setups,
            "mocap_forwarded": self.mocap_forwarded,
            "mocap_dropped": self.mocap_dropped,
            "motor_messages": self.motor_messages,
            "params_read_back": dict(self.params.got),
            "sim_time_s": self.t_us * 1e-6,
        }


# ---------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="udt-offboard",
        description="Companion node: wrench observer, the paper's hybrid force controller and the "
        "interaction mission, over MAVLink to PX4, ArduPilot or the simulated autopilot.",
    )
    ap.add_argument(
        "--connect",
        required=True,
        help="udpin:0.0.0.0:14540 | tcp:HOST:PORT | serial:/dev/ttyAMA0:921600",
    )
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--case", type=int, default=None, help="paper case 1..6 (default 3)")
    g.add_argument("--scenario", default=None, help="scenario TOML file")
    ap.add_argument("--signing-key", default=None, help="32-byte MAVLink 2 signing key file")
    ap.add_argument(
        "--setup-signing",
        action="store_true",
        help="give the autopilot the --signing-key with SETUP_SIGNING before anything else "
        "(ArduPilot; the companion waits for its signed heartbeat)",
    )
    ap.add_argument("--record-to", default=None, help="write companion/* records (JSON lines)")
    ap.add_argument("--summary-out", default=None, help="write the mission summary (JSON)")
    ap.add_argument("--source-system", type=int, default=1, help="MAVLink system id (default 1)")
    ap.add_argument(
        "--source-component",
        type=int,
        default=191,
        help="MAVLink component id (191 onboard computer)",
    )
    ap.add_argument(
        "--clock-to",
        default=None,
        metavar="HOST:PORT",
        help="report the sim time of each autopilot batch acted on to a plant holding a "
        "lockstep with the companion (udt-sim --companion-gate)",
    )
    ap.add_argument(
        "--mocap",
        default=None,
        metavar="CONN",
        help="the lab's motion-capture pose stream (ODOMETRY datagrams, e.g. "
        "udpin:0.0.0.0:14560), forwarded to the autopilot as its estimator fuses it",
    )
    ap.add_argument(
        "--expect-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a firmware parameter the run needs: read back before arming, and the mission "
        "stops before flight naming it when it differs or never comes (repeatable)",
    )
    ap.add_argument(
        "--share-cpu",
        action="store_true",
        help="yield the CPU between the stages of each control step (a lockstep run in which "
        "the node has no CPU of its own: the plant's or the autopilot's next tick need not "
        "wait for the whole step)",
    )
    ap.add_argument(
        "--wait-timeout",
        type=float,
        default=120.0,
        help="wall-clock s to wait for the first message",
    )
    ap.add_argument(
        "--silence-timeout",
        type=float,
        default=10.0,
        help="wall-clock s of link silence that end the node",
    )
    ap.add_argument(
        "--lockstep",
        action="store_true",
        help="the autopilot waits for each setpoint (udt-autopilot --lockstep-companion): no "
        "wall-clock keep-alive, whose re-sends would make the run's records depend on timing",
    )
    return ap


def _refuse(text: str) -> int:
    print(f"udt-offboard: {text}", file=sys.stderr, flush=True)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = resolve(args.case, args.scenario)
    except ScenarioError as exc:
        return _refuse(str(exc))
    try:
        plan = plan_mission(scenario)
    except (model.ModelError, MissionPlanError) as exc:
        return _refuse(f"mission refused before take-off: {exc}")
    expect: dict[str, float] = {}
    for item in args.expect_param:
        name, sep, value = item.partition("=")
        try:
            expect[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            return _refuse(f"--expect-param {item!r}: expected NAME=VALUE with a number")
    signing = None
    if args.setup_signing and args.signing_key is None:
        return _refuse("--setup-signing needs --signing-key FILE (the key to give the autopilot)")
    if args.signing_key is not None:
        try:
            signing = SigningConfig(load_key(args.signing_key))
        except (SigningError, OSError) as exc:
            return _refuse(f"signing key: {exc}")
    try:
        dialect = get_dialect(args.autopilot)
        link = Link(
            args.connect,
            source_system=args.source_system,
            source_component=args.source_component,
            signing=signing,
            name="offboard",
        )
    except (LinkError, DialectError, ValueError, OSError) as exc:
        return _refuse(f"cannot open {args.connect}: {exc}")
    clock = None
    if args.clock_to is not None:
        try:
            clock = ClockReport(udp_peer(args.clock_to))
        except LinkConfigError as exc:
            link.close()
            return _refuse(f"--clock-to: {exc}")
    mocap_link = None
    if args.mocap is not None:
        try:
            mocap_link = Link(args.mocap, name="mocap")
        except (LinkError, ValueError, OSError) as exc:
            link.close()
            return _refuse(f"cannot open --mocap {args.mocap}: {exc}")
    tap = Tap(args.record_to, source="companion")
    node = OffboardNode(
        scenario,
        plan,
        link,
        dialect,
        args.autopilot,
        tap,
        expect_params=expect,
        setup_signing=args.setup_signing,
    )
    if args.share_cpu and hasattr(os, "sched_yield"):
        node.yield_cpu = os.sched_yield
    node._say(f"plan: {plan.describe()}; listening on {args.connect} ({args.autopilot})")
    rc = 1
    step_cost: list[float] = []
    cpu0 = time.process_time()
    steps0 = node.steps
    # SIGTERM (the launcher's stop, systemd's, a container's) leaves through the finally
    # block, as in udt-sim and udt-autopilot: the goodbye, the records and companion.json
    prev_term = signal.signal(signal.SIGTERM, _terminated)
    try:
        rc = _run(
            node,
            link,
            args.wait_timeout,
            args.silence_timeout,
            step_cost,
            mocap_link,
            clock,
            keepalive=not args.lockstep,
        )
    except KeyboardInterrupt:
        node._say("interrupted")
    except LinkError as exc:
        node._say(f"link lost: {exc}")
    finally:
        signal.signal(signal.SIGTERM, prev_term)
        finish(node, tap, [link, mocap_link], clock, args.summary_out, step_cost, cpu0, steps0)
    return rc


def finish(
    node: OffboardNode,
    tap: Tap,
    links: Sequence[Link | None],
    clock: ClockReport | None,
    summary_out: str | None,
    step_cost: Sequence[float] = (),
    cpu0: float | None = None,
    steps0: int = 0,
) -> None:
    """The end of the node, however it ended: the goodbye, the records closed, the links
    closed, the end reported to the plant's clock, and companion.json (``summary_out``)."""
    node.goodbye()
    tap.close()
    link = links[0]
    for lk in links:
        if lk is not None:
            lk.close()
    if clock is not None:
        clock.done(node.t_us)
    if summary_out is None:
        return
    summ = node.summary()
    if link is not None:
        summ["link"] = link.counters.as_dict()  # what arrived, and what was dropped and why
    if step_cost and cpu0 is not None:
        # Wall time of dispatch + step + send (includes preemption by the other programs of a
        # lockstep run), and the process CPU time per step (receive, parse, step, send).
        c = np.asarray(step_cost) * 1e6
        summ["step_cost_us"] = {"mean": float(c.mean()), "p99": float(np.percentile(c, 99))}
        n = max(1, node.steps - steps0)
        summ["cpu_per_step_us"] = (time.process_time() - cpu0) * 1e6 / n
    Path(summary_out).parent.mkdir(parents=True, exist_ok=True)
    Path(summary_out).write_text(json.dumps(summ, indent=1, allow_nan=False, default=str))


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def _no_yield() -> None:
    return None


def turn(
    node: OffboardNode,
    link: Link,
    mocap_link: Link | None = None,
    clock: ClockReport | None = None,
) -> bool:
    """One pass of the receive loop (``_run``) that does not wait: the mocap poses forwarded,
    what the autopilot sent dispatched (a control step on each IMU sample), the sim time
    reported to the plant's clock. The in-process stack steps the companion with it."""
    msgs = link.poll(0.0)
    if mocap_link is not None:
        poses = mocap_link.poll(0.0)
        if poses:
            node.forward_mocap(poses)
    if msgs:
        node.dispatcher.dispatch(msgs)
        if clock is not None:
            clock.report(node.t_us)
    return bool(msgs)


def _run(
    node: OffboardNode,
    link: Link,
    wait_timeout: float,
    silence_timeout: float,
    cost: list[float],
    mocap_link: Link | None = None,
    clock: ClockReport | None = None,
    keepalive: bool = True,
) -> int:
    """The receive loop. Wall clock only here: the silence timeouts, the step-cost figure, and
    the keep-alive (MAVSDK's habit, off with --lockstep): when no IMU sample arrived for
    KEEPALIVE_S, the last setpoint is sent again, so PX4's offboard-loss timer (COM_OF_LOSS_T)
    never sees a gap while the mission runs, even if the IMU stream stalls."""
    last_rx = wall_clock()
    last_step = last_real_step = last_rx
    got_any = False
    mission = node.mission
    steps = node.steps
    while not mission.done:
        msgs = link.poll(KEEPALIVE_S / 2)
        if mocap_link is not None:
            poses = mocap_link.poll(0.0)
            if poses:
                node.forward_mocap(poses)
        now = wall_clock()
        if msgs:
            got_any = True
            last_rx = now
            n0 = node.steps
            node.yield_cpu()  # after the receive and decode, before the step
            t0 = wall_clock()
            node.dispatcher.dispatch(msgs)
            if node.steps == n0 + 1:
                cost.append(wall_clock() - t0)
            if clock is not None:
                clock.report(node.t_us)
        if node.steps != steps:
            steps = node.steps
            last_step = last_real_step = now
        elif (
            keepalive
            and now - last_step > KEEPALIVE_S
            and now - last_real_step <= KEEPALIVE_MAX_S
            and node.last_setpoint is not None
        ):
            link.send(node.last_setpoint)
            node.keepalives += 1
            last_step = now
        if msgs:
            continue
        limit = silence_timeout if got_any else wait_timeout
        if now - last_rx > limit:
            what = "no message" if not got_any else "link silent"
            node._say(
                f"{what} for {limit:g} s (wall clock) in phase {mission.phase.value}: giving up"
            )
            return 1
    return 0 if mission.phase is Phase.DONE else 1


if __name__ == "__main__":
    sys.exit(main())
