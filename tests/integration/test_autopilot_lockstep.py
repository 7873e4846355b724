"""udt-autopilot + udt-sim in full lockstep with a companion played by this test (issue 4).

The plant steps only when the autopilot has answered, the autopilot (``--lockstep-companion``)
takes the next sensor tick only when this test's setpoint for the last HIGHRES_IMU arrived, so
the runs are deterministic and faster than real time. Covered: the offboard-loss failsafe
(land and hold), MAVLink 2 signing with an unsigned intruder process, and bad input (random
datagrams, truncated and CRC-corrupted frames) sent to the offboard port during a hover.
Truth comes from the plant's record file; the autopilot's link counters from its own record.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface import frames
from firmware_interface.mavlink import Link
from firmware_interface.signing import SigningConfig
from firmware_interface.tap import read_records
from tests.helpers.autopilot_stack import (
    WAIT_S,
    angle_deg,
    free_udp_port,
    start_autopilot,
    start_plant,
    truth_ned_frd,
)

pytestmark = pytest.mark.integration

HOVER_U = 0.76 * 9.80665 / (4 * 8.54858e-6 * 838.0**2)  # m_t g / T_max of case 3
OFFBOARD_CUSTOM = 6 << 16
LAND_CUSTOM = (4 << 16) | (6 << 24)
LOITER_CUSTOM = (4 << 16) | (3 << 24)


class Companion:
    """Answers every HIGHRES_IMU with a SET_ATTITUDE_TARGET stamped with its time (lockstep)."""

    def __init__(self, port: int, signing: SigningConfig | None = None) -> None:
        self.link = Link(
            f"udpin:127.0.0.1:{port}", source_system=1, source_component=191, signing=signing
        )
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.thrust = 0.0
        # Like the project's companion: a setpoint for every HIGHRES_IMU from the first one
        # (zero thrust before take-off); the autopilot meets it before connecting the plant.
        self.streaming = True
        self.sent = 0
        self.first_sp_us: int | None = None
        self.last_sp_us: int | None = None
        self.t_us = 0
        self.hb: Any = None
        self.acks: list[Any] = []
        self.health = 0

    def pump(self, timeout: float = 0.05) -> None:
        for m in self.link.poll(timeout):
            self.handle(m)

    def handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "HIGHRES_IMU":
            self.t_us = m.time_usec
            if self.streaming:
                self.link.send(
                    mav.MAVLink_set_attitude_target_message(
                        m.time_usec // 1000, 1, 1, 7, list(self.q), 0.0, 0.0, 0.0, self.thrust
                    )
                )
                self.sent += 1
                if self.first_sp_us is None:
                    self.first_sp_us = m.time_usec
                self.last_sp_us = m.time_usec
        elif t == "HEARTBEAT":
            self.hb = m
        elif t == "COMMAND_ACK":
            self.acks.append(m)
        elif t == "SYS_STATUS":
            self.health = m.onboard_control_sensors_health

    def until(self, cond: Any, what: str, timeout_s: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            self.pump()

    def command(self, command: int, *p: float) -> int:
        q = [*p, *([0.0] * (7 - len(p)))]
        self.acks.clear()
        self.link.send(mav.MAVLink_command_long_message(1, 1, command, 0, *q))
        self.until(lambda: any(a.command == command for a in self.acks), f"ACK of {command}")
        return int(next(a.result for a in self.acks if a.command == command))

    def set_attitude(self, roll_deg: float, thrust: float) -> None:
        q = frames.rot_to_quat(frames.euler_to_rot(math.radians(roll_deg), 0.0, 0.0))
        self.q = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        self.thrust = thrust

    def sim_wait(self, seconds: float) -> None:
        t0 = self.t_us
        self.until(lambda: self.t_us - t0 >= seconds * 1e6, f"{seconds} s of sim time")

    def take_off(self, climb_s: float = 1.5) -> None:
        """Arm when armable, stream, switch to OFFBOARD, climb, then hover thrust level."""
        self.until(lambda: self.hb is not None and self.health & 0x10000000, "armable")
        assert self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == 0
        self.set_attitude(0.0, HOVER_U * 1.15)
        self.streaming = True
        self.until(
            lambda: self.first_sp_us is not None and self.t_us - self.first_sp_us > 600_000,
            "stream",
        )
        assert self.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        self.sim_wait(climb_s)
        self.set_attitude(0.0, HOVER_U)
        self.sim_wait(1.0)

    def run_process(self, code: str) -> None:
        """Run another process while still answering every tick (the lockstep must not stall)."""
        p = subprocess.Popen([sys.executable, "-c", code])
        self.until(lambda: p.poll() is not None, "intruder process", 120.0)
        assert p.returncode == 0

    def close(self) -> None:
        self.link.close()


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    return tmp_path


def launch(
    tmp: Path, toml: str = "", ap_extra: tuple[str, ...] = ()
) -> tuple[list[subprocess.Popen[str]], int]:
    # A companion that stops answering is given up on after 0.3 s of wall clock, well inside
    # the plant's 2 s lockstep timeout, so the sim-time failsafe is what the test sees.
    (tmp / "scenario.toml").write_text(
        'base = "case3"\n[autopilot]\ncompanion_timeout_s = 0.3\n' + toml
    )
    port = free_udp_port()
    plant, sim_port = start_plant(
        tmp, "--lockstep", "--duration", "60", "--record-to", str(tmp / "plant.jsonl")
    )
    ap = start_autopilot(tmp, sim_port, port, "--lockstep-companion", *ap_extra)
    return [ap, plant], port


def stop(procs: list[subprocess.Popen[str]]) -> list[str]:
    outs = []
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            outs.append(p.communicate(timeout=10)[0])
        except subprocess.TimeoutExpired:
            p.kill()
            outs.append(p.communicate()[0])
    return outs


def modes(tmp: Path) -> list[tuple[int, str]]:
    return [
        (r["t"], r["s"])
        for r in read_records(tmp / "autopilot.jsonl")
        if r.get("p") == "autopilot/mode"
    ]


def counters(tmp: Path) -> dict[str, int]:
    last: dict[str, int] = {}
    prefix = "autopilot/link/offboard/"
    for r in read_records(tmp / "autopilot.jsonl"):
        p = r.get("p", "")
        if p.startswith(prefix):
            last[p[len(prefix) :]] = int(r["v"])
    return last


def tilt_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2]))))


@pytest.mark.parametrize("action", ["land", "hold"])
def test_offboard_loss_failsafe(run_dir: Path, action: str) -> None:
    procs, port = launch(run_dir, f'offboard_loss_action = "{action}"\n')
    comp = Companion(port)
    try:
        comp.take_off()
        comp.set_attitude(4.0, HOVER_U)
        comp.sim_wait(0.5)
        comp.streaming = False  # the companion goes silent mid-flight
        t_last = comp.last_sp_us
        want = LAND_CUSTOM if action == "land" else LOITER_CUSTOM
        comp.until(lambda: comp.hb.custom_mode == want, f"{action} mode in HEARTBEAT")
        if action == "land":
            comp.until(lambda: not comp.hb.base_mode & 128, "auto-disarm after landing", 60.0)
        else:
            comp.sim_wait(4.0)
            assert comp.hb.base_mode & 128
    finally:
        comp.close()
        outs = stop(procs)
    assert t_last is not None
    ms = modes(run_dir)
    t_fs, name = next((t, s) for t, s in ms if t > t_last and s != "OFFBOARD")
    assert name == ("AUTO.LAND" if action == "land" else "AUTO.LOITER")
    # Within COM_OF_LOSS_T (0.5 s sim) plus one control period (4 ms) of the last setpoint.
    assert t_fs - t_last <= 500_000 + 4000, t_fs - t_last
    assert "companion silent" in outs[0]
    after = [R for t, R in truth_ned_frd(run_dir) if t >= t_fs]
    assert len(after) > 50
    assert max(tilt_deg(R) for R in after) < 30.0  # issue 4: no more than 30 deg of tilt
    if action == "land":
        pos = [
            r["v"]
            for r in read_records(run_dir / "plant.jsonl")
            if r.get("p") == "plant/truth/pos_w"
        ]
        assert pos[-1][2] < 0.1  # on the ground (W z up; the body rests a few cm up)


def test_signing_rejects_unsigned_intruder(run_dir: Path) -> None:
    key = bytes(range(1, 33))
    (run_dir / "key.bin").write_bytes(key)
    procs, port = launch(run_dir, ap_extra=("--signing-key", str(run_dir / "key.bin")))
    comp = Companion(port, SigningConfig(key, link_id=3))
    n_bad = 200
    try:
        comp.take_off()
        comp.set_attitude(3.0, HOVER_U)
        comp.sim_wait(0.5)
        peer = comp.link.peer_address
        assert peer is not None
        # Another process sends unsigned setpoints that would flip the vehicle (60 deg, full
        # thrust) and an unsigned disarm.
        code = (
            "import socket, sys\n"
            "from pymavlink.dialects.v20 import common as mav\n"
            "m = mav.MAVLink(None, srcSystem=1, srcComponent=191)\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            f"sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [0.866, 0.5, 0.0, 0.0], 0, 0, 0, 1.0)\n"
            f"for i in range({n_bad}):\n"
            f"    s.sendto(sp.pack(m), ('{peer[0]}', {peer[1]}))\n"
            f"d = mav.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)\n"
            f"s.sendto(d.pack(m), ('{peer[0]}', {peer[1]}))\n"
        )
        t_attack = comp.t_us
        comp.run_process(code)
        comp.sim_wait(3.0)  # signed setpoints keep flying it
        assert comp.hb.base_mode & 128 and comp.hb.custom_mode == OFFBOARD_CUSTOM
    finally:
        comp.close()
        stop(procs)
    c = counters(run_dir)
    assert c["unsigned_rejected"] >= n_bad + 1, c
    R_sp = frames.euler_to_rot(math.radians(3.0), 0.0, 0.0)
    errs = [
        angle_deg(R_sp, R)
        for t, R in truth_ned_frd(run_dir)
        if t_attack <= t <= t_attack + 2_500_000
    ]
    assert len(errs) > 50 and max(errs) < 2.0, max(errs)


def test_bad_input_changes_nothing(run_dir: Path) -> None:
    procs, port = launch(run_dir)
    comp = Companion(port)
    try:
        comp.take_off()
        comp.set_attitude(0.0, HOVER_U)
        comp.sim_wait(0.5)
        peer = comp.link.peer_address
        assert peer is not None
        code = (
            "import socket, numpy as np\n"
            "from pymavlink.dialects.v20 import common as mav\n"
            "rng = np.random.default_rng(5)\n"
            "m = mav.MAVLink(None, srcSystem=1, srcComponent=191)\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            f"a = ('{peer[0]}', {peer[1]})\n"
            "for i in range(10000):\n"
            "    s.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), a)\n"
            "sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [0.5, 0.5, 0.5, 0.5], 0, 0, 0, 1.0).pack(m)\n"
            "for i in range(500):\n"
            "    s.sendto(sp[: int(rng.integers(1, len(sp) - 1))], a)\n"  # truncated
            "    b = bytearray(sp); b[-1] ^= 0x5A; s.sendto(bytes(b), a)\n"  # CRC corrupted
        )
        t_attack = comp.t_us
        comp.run_process(code)
        comp.sim_wait(3.0)
        assert comp.hb.base_mode & 128 and comp.hb.custom_mode == OFFBOARD_CUSTOM
    finally:
        comp.close()
        outs = stop(procs)
    for p in procs:
        # terminate() gives -15 (143 from the plant, which leaves through its finally blocks);
        # a crash would have shown up earlier as a non-None return code
        assert p.returncode in (0, -15, 143), outs
    c = counters(run_dir)
    assert c["bad_crc"] >= 500 and c["malformed"] > 0, c
    errs = [
        angle_deg(np.eye(3), R)
        for t, R in truth_ned_frd(run_dir)
        if t_attack <= t <= t_attack + 2_500_000
    ]
    # Attitude within 2 deg of the level command during and after the flood (issue 4).
    assert len(errs) > 50 and max(errs) < 2.0, max(errs)


class StampingCompanion(Companion):
    """Encodes each setpoint's HIGHRES_IMU stamp in its thrust and collects ATTITUDE_TARGET, the
    thrust the autopilot flew each tick: which answer applied at which tick."""

    STEP_U = 1e-4  # thrust units per companion period index (0.01 % of T_max: no flight effect)

    def __init__(self, port: int) -> None:
        super().__init__(port)
        self.targets: list[tuple[int, float]] = []
        self.stamp_thrust = False

    def handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "ATTITUDE_TARGET":
            self.targets.append((m.time_boot_ms, m.thrust))
        elif t == "HIGHRES_IMU" and self.stamp_thrust:
            k = (m.time_usec // 20_000) % 50
            self.thrust = HOVER_U + self.STEP_U * k
        super().handle(m)


@pytest.mark.parametrize(
    "pipelined, toml",
    [
        (True, ""),
        (True, "sim_busy_polls = 0\n"),
        (False, "companion_pipeline = false\n"),
    ],
    ids=["pipelined", "pipelined-no-busy-poll", "exact"],
)
def test_which_tick_a_companion_answer_applies_from(
    run_dir: Path, pipelined: bool, toml: str
) -> None:
    """Companion lockstep timing (docs/INTERFACES.md): the answer to the HIGHRES_IMU of t_k
    applies from the next HIGHRES_IMU tick t_k + 20 ms when pipelined, from the tick after
    t_k (t_k + 4 ms) otherwise; the same at every tick of a run (determinism), whether the
    autopilot busy-polls for the next HIL_SENSOR (autopilot.sim_busy_polls) or sleeps."""
    procs, port = launch(run_dir, toml)
    comp = StampingCompanion(port)
    try:
        comp.take_off(climb_s=1.0)
        assert comp.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 83, 4000) == 0  # every tick
        comp.stamp_thrust = True
        comp.sim_wait(0.2)  # the stamping setpoints reach the controller
        comp.targets.clear()
        comp.sim_wait(1.0)
    finally:
        comp.close()
        stop(procs)
    ticks = [(t_ms, u) for t_ms, u in comp.targets if abs(u - HOVER_U) < 60 * comp.STEP_U]
    assert len(ticks) >= 200  # one sim second at 250 Hz, less what the last datagrams missed
    for t_ms, u in ticks:
        k = round((u - HOVER_U) / comp.STEP_U)  # the period index of the answer flown at t_ms
        # pipelined: ticks t_k+1 .. t_k+2 - 4 ms fly the answer to t_k; exact: t_k + 4 .. t_k+1
        want = (t_ms // 20 - 1) % 50 if pipelined else ((t_ms - 4) // 20) % 50
        assert k == want, (t_ms, k, want)
