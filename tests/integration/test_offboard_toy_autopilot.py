"""``udt-offboard`` as a real process against a toy autopilot on 127.0.0.1 (companion lockstep).

The toy autopilot speaks the PX4 offboard wire (PROTOCOLS.md sec. 2, docs/INTERFACES.md): HEARTBEAT
with PX4's custom_mode, COMMAND_ACK for every command, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
ACTUATOR_OUTPUT_STATUS and NAMED_VALUE_FLOAT ARM_JOINT, then HIGHRES_IMU last in a tick, and it
waits for the SET_ATTITUDE_TARGET stamped with that tick before it steps on. Its vehicle is a
point mass with the commanded attitude and thrust and a frictionless spring-damper surface, so
this checks the node's wire behaviour (one setpoint per IMU sample, its stamp, everything else of
the step before it, mission to DONE, exit code, records) independent of the plant and the
simulated autopilot.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.frames import (
    quat_ned_frd_to_w_b,
    quat_to_rot,
    quat_w_b_to_ned_frd,
    rot_to_quat,
)
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case
from firmware_interface.tap import read_records
from udt_sitl.companion.observer import rot_x

pytestmark = pytest.mark.integration

E3 = np.array([0.0, 0.0, 1.0])
FLIP = np.array([1.0, -1.0, -1.0])
OFFBOARD = 6 << 16  # PX4 custom_mode of OFFBOARD


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ToyAutopilot:
    def __init__(self, scenario, port: int, flavour: str = "px4") -> None:
        self.s = scenario
        self.flavour = flavour
        self.params: dict[str, float] = {}
        self.link = Link(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.m = scenario.mass_total_kg
        self.g = scenario.world.gravity_m_s2
        self.t_max = scenario.vehicle.thrust_max_n
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.T = 0.0
        self.q_cmd = np.array([1.0, 0, 0, 0])
        self.u_cmd = 0.0
        self.alpha = 0.0
        self.alpha_cmd = 0.0
        self.armed = False
        self.offboard = False
        self.t_us = 0
        self.n = np.asarray(scenario.surface.normal_w)
        self.point = np.asarray(scenario.surface.point_w)
        self.f_c = np.zeros(3)
        self.f_e = 0.0
        self.setpoints: list[int] = []
        self.between: list[list[str]] = []  # message types received before each setpoint
        self._pending: list[str] = []
        self.stamp_ms = -1
        self.acks = 0

    # -- physics -------------------------------------------------------------------------------
    def tip(self) -> np.ndarray:
        a = self.s.arm
        return (
            self.p
            + self.R @ (a.joint_offset_m * E3)
            + self.R @ rot_x(self.alpha) @ (a.total_reach_m * E3)
        )

    def physics(self, dt: float = 0.004) -> None:
        R_cmd = quat_to_rot(quat_ned_frd_to_w_b(self.q_cmd))
        self.R = self.R + (dt / 0.03) * (R_cmd - self.R)
        u, _, vt = np.linalg.svd(self.R)
        self.R = u @ vt
        T = self.u_cmd * self.t_max if self.armed else 0.0
        self.T += (dt / 0.02) * (T - self.T)
        self.alpha += float(np.clip(self.alpha_cmd - self.alpha, -math.pi * dt, math.pi * dt))
        pen = float(self.n @ (self.tip() - self.point))
        self.f_c = np.zeros(3)
        self.f_e = 0.0
        if pen > 0:
            fn = max(0.0, 3000.0 * pen + 30.0 * float(self.n @ self.v))
            self.f_e = fn
            self.f_c = -fn * self.n
        f = self.T * self.R[:, 2] + self.f_c - self.m * self.g * E3
        self.v = self.v + dt * f / self.m
        self.p = self.p + dt * self.v
        if self.p[2] < 0:
            self.p[2] = 0.0
            self.v = np.zeros(3)
            f = f * 0.0
        self.t_us += 4000

    # -- wire ----------------------------------------------------------------------------------
    def handle(self, msgs) -> None:
        for m in msgs:
            t = m.get_type()
            if t == "SET_ATTITUDE_TARGET":
                self.q_cmd = np.array(m.q)
                self.u_cmd = m.thrust
                self.setpoints.append(m.time_boot_ms)
                self.between.append(self._pending)
                self._pending = []
                self.stamp_ms = max(self.stamp_ms, m.time_boot_ms)
            else:
                self._pending.append(t)
            if t == "PARAM_SET":
                pid = m.param_id.decode() if isinstance(m.param_id, bytes) else m.param_id
                self.params[pid.rstrip("\x00")] = m.param_value
            if t == "COMMAND_LONG":
                # PX4 OFFBOARD is main mode 6; ArduPilot GUIDED_NOGPS is mode 20 (PROTOCOLS.md 2, 4).
                want = 6 if self.flavour == "px4" else 20
                if m.command == mav.MAV_CMD_DO_SET_MODE and int(m.param2) == want:
                    self.offboard = True
                elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.armed = m.param1 > 0.5 and self.offboard
                elif m.command == mav.MAV_CMD_DO_SET_ACTUATOR:
                    self.alpha_cmd = math.radians(m.param1 * self.s.arm.servo_range_deg)
                elif (
                    m.command == mav.MAV_CMD_DO_SET_SERVO
                    and int(m.param1) == self.s.arm.ardupilot_servo
                ):
                    v = (m.param2 - 1500.0) / 500.0
                    self.alpha_cmd = math.radians(v * self.s.arm.servo_range_deg)
                self.acks += 1
                self.link.send(mav.MAVLink_command_ack_message(m.command, 0, 0, 0, 1, 191))

    def tick_messages(self) -> list:
        t_ms = self.t_us // 1000
        q = quat_w_b_to_ned_frd(rot_to_quat(self.R))
        acc_b = self.R.T @ ((self.T * self.R[:, 2] + self.f_c) / self.m)
        if self.p[2] <= 0.0 and self.m * self.g > self.T:
            acc_b = self.R.T @ (self.g * E3)  # on the ground: the ground carries the weight
        kf, wmax = self.s.vehicle.k_f, self.s.vehicle.omega_max_rad_s
        c = math.sqrt(max(0.0, self.T) / (4 * kf)) / wmax
        pos, vel = self.p * FLIP, self.v * FLIP
        a = acc_b * FLIP
        out = []
        if self.t_us % 1_000_000 == 0:
            base = 1 | (128 if self.armed else 0)
            if self.flavour == "px4":
                hb = mav.MAVLink_heartbeat_message(
                    2, 12, base, OFFBOARD if self.offboard else 0, 4, 3
                )
            else:  # ArduCopter: autopilot 3, custom_mode the mode number (GUIDED_NOGPS 20)
                hb = mav.MAVLink_heartbeat_message(2, 3, base, 20 if self.offboard else 0, 4, 3)
            out.append(hb)
        if self.flavour == "px4":
            motors = mav.MAVLink_actuator_output_status_message(self.t_us, 15, [c] * 4 + [0.0] * 28)
        else:  # ArduPilot reports PWM in SERVO_OUTPUT_RAW
            pwm = [round(1000 + 1000 * c)] * 4 + [1500] * 4
            motors = mav.MAVLink_servo_output_raw_message(self.t_us & 0xFFFFFFFF, 0, *pwm)
        out += [
            mav.MAVLink_attitude_quaternion_message(t_ms, *q, 0, 0, 0, [0.0] * 4),
            mav.MAVLink_local_position_ned_message(t_ms, *pos, *vel),
            motors,
            mav.MAVLink_named_value_float_message(t_ms, b"ARM_JOINT", self.alpha),
            mav.MAVLink_highres_imu_message(
                self.t_us, *a, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x1FFF, 0
            ),
        ]
        return out

    def run(self, proc: subprocess.Popen, sim_s: float = 60.0) -> None:
        while self.t_us < sim_s * 1e6 and proc.poll() is None:
            if self.t_us % 20_000 == 0:
                msgs = self.tick_messages()
                want = self.t_us // 1000
                self.link.send_many(msgs)
                deadline = time.monotonic() + 30.0
                resend = time.monotonic() + 0.5
                while self.stamp_ms < want:
                    self.handle(self.link.poll(0.05))
                    if proc.poll() is not None:
                        return
                    now = time.monotonic()
                    if now > deadline:
                        raise AssertionError(f"no setpoint for t = {want} ms within 30 s")
                    if now > resend and not self.setpoints:
                        self.link.send_many(msgs)  # the node may not have bound its port yet
                        resend = now + 0.5
            self.handle(self.link.poll(0.0))
            self.physics()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_node_flies_toy_mission_in_lockstep(tmp_path: Path, flavour: str) -> None:
    # The toy surface has no friction: in contact the altitude loop must hold the tangential
    # position, so the contact altitude gains are the free-flight ones (scenario.py).
    s = load_case(3).override(
        {"surface.friction": 0.0, "companion.z_kp_contact": 6.0, "companion.z_kd_contact": 4.0}
    )
    scen = tmp_path / "s.toml"
    scen.write_text(
        'base = "case3"\n[surface]\nfriction = 0.0\n'
        "[companion]\nz_kp_contact = 6.0\nz_kd_contact = 4.0\n"
    )
    port = free_udp_port()
    rec, summ = tmp_path / "companion.jsonl", tmp_path / "companion.json"
    argv = [
        sys.executable,
        "-m",
        "udt_sitl.companion.offboard",
        "--connect",
        f"udpin:127.0.0.1:{port}",
    ]
    argv += [
        "--autopilot",
        flavour,
        "--scenario",
        str(scen),
        "--record-to",
        str(rec),
        "--summary-out",
        str(summ),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ap = ToyAutopilot(s, port, flavour)
    try:
        ap.run(proc)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        ap.link.close()
    assert proc.returncode == 0, err[-3000:]
    # One setpoint per IMU sample, stamped with that sample's milliseconds (lockstep contract).
    # (A keep-alive re-send of the last setpoint, after 0.1 s of wall-clock silence on a loaded
    # machine, repeats a stamp; it never skips or reorders one.)
    sp = [t for i, t in enumerate(ap.setpoints) if i == 0 or t != ap.setpoints[i - 1]]
    assert len(sp) > 500
    assert sp == list(range(sp[0], sp[0] + 20 * len(sp), 20))
    # DEBUG_VECT of a step precede its setpoint.
    flying = [b for b in ap.between[100:] if b]
    assert len(flying) > 400
    assert all(b.count("DEBUG_VECT") == 2 for b in flying)
    summary = json.loads(summ.read_text())
    assert summary["final_phase"] == "DONE"
    if flavour == "ardupilot":
        # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is thrust (PROTOCOLS.md sec. 4).
        assert ap.params.get("GUID_OPTIONS") == 8.0
    else:
        # PX4 stores an INT32 parameter from the float's bits (bytewise encoding,
        # mavlink_parameters.cpp): COM_RC_IN_MODE 4 must arrive as the bits of int 4.
        from firmware_interface.dialects import param_float_as_int32

        assert param_float_as_int32(ap.params["COM_RC_IN_MODE"]) == 4
    # Case 3's f_E^d = 1.6895 N held; the node's Kalman estimate in HOLD within 10 % (the toy's
    # motor report ignores its own thrust lag and the estimate runs on the body-mass model).
    assert abs(summary["hold_force_est_kalman_n"] - 1.6895) < 0.17
    phases = [r["s"] for r in read_records(rec) if r["p"] == "companion/phase"]
    assert phases[-1] == "DONE" and "HOLD" in phases
    # One stderr line per transition.
    assert err.count("phase ") >= len(phases)


def test_refused_pose_exits_2(tmp_path: Path) -> None:
    scen = tmp_path / "bad.toml"
    scen.write_text('base = "case3"\n[mission]\nroll_deg = -59.9\n')
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "udt_sitl.companion.offboard",
            "--connect",
            "udpin:127.0.0.1:0",
            "--scenario",
            str(scen),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "singularity" in lines[0]
