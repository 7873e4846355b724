"""udt-sim over a real UDP socket, with this test playing ArduPilot's part (PROTOCOLS.md
section 3: SIM_JSON servo packets in, one compact JSON reply per new packet out)."""

from __future__ import annotations

import itertools
import json
import math
import re
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_interface.ardupilot_json import build_servo_packet
from firmware_interface.tap import read_records, series
from tests.helpers.sim_process import start_udt_sim

pytestmark = pytest.mark.integration

# Wall-clock budget for one expected event on a loaded 2-core machine; tests wait on the event.
WAIT_S = 15.0
# How long "no reply" is waited for: hundreds of frames' worth of this plant's step time.
QUIET_S = 0.3
LISTEN = re.compile(r"udt-sim: listening on udp:([\d.]+):(\d+) \(ardupilot\)")


def _start(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], int]:
    scen = tmp_path / "scenario.toml"
    scen.write_text('base = "case3"\n[run]\nlockstep_timeout_s = 5.0\n')
    return start_udt_sim("ardupilot", scen, *extra, timeout_s=WAIT_S)


class FakeArduPilot:
    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)

    def send(
        self, frame_count: int, pwm: list[int] | None = None, rate: int = 1000, n: int = 16
    ) -> None:
        # motors idle (1000 us) unless given; every other output at its 1500 us trim (servo centre)
        p = list(pwm) if pwm is not None else [1000] * 4
        p += [1500] * (n - len(p))
        self.sock.sendto(build_servo_packet(rate, frame_count, p), self.addr)

    def reply(self, timeout: float = WAIT_S) -> dict | None:
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return None
        text = data.decode()
        assert text.startswith("\n{") and text.endswith("}\n") and ": " not in text
        return json.loads(text)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], FakeArduPilot]]:
    proc, port = _start(tmp_path, "--lockstep", "--duration", "60")
    ap = FakeArduPilot(port)
    yield proc, ap
    ap.close()
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=WAIT_S)


def test_one_reply_per_packet_and_timestamps_advance_by_the_frame(sim) -> None:
    _, ap = sim
    stamps = []
    for k in range(1, 201):
        ap.send(k, rate=1000)
        r = ap.reply()
        assert r is not None
        stamps.append(r["timestamp"])
    # 1 kHz frames at 1 kHz physics: exactly one physics step (1 ms) per frame
    assert stamps[0] == pytest.approx(0.001, abs=1e-12)
    assert all(abs((b - a) - 0.001) < 1e-12 for a, b in itertools.pairwise(stamps))
    for k in range(201, 221):
        ap.send(k, rate=250)  # 250 Hz frames: four physics steps each
        t = ap.reply()["timestamp"]
        assert t == pytest.approx(stamps[-1] + 0.004, abs=1e-12)
        stamps.append(t)
    t0 = stamps[-1]
    for k in range(221, 241):
        ap.send(k, rate=400)  # 2.5 ms frames: 2 or 3 whole steps, carrying the remainder
        stamps.append(ap.reply()["timestamp"])
    steps = [round((b - a) * 1000) for a, b in zip(stamps[-21:], stamps[-20:], strict=False)]
    assert set(steps) == {2, 3} and stamps[-1] - t0 == pytest.approx(20 * 0.0025, abs=1e-9)
    assert ap.reply(timeout=QUIET_S) is None  # nothing unasked for


def test_fields_as_specified_at_rest(sim) -> None:
    _, ap = sim
    for k in range(1, 251):
        ap.send(k)
        r = ap.reply()
    imu = r["imu"]
    # specific force FRD at rest ~[0, 0, -g]; 0.5 m/s^2 covers turn-on bias plus noise
    assert abs(imu["accel_body"][2] + 9.80665) < 0.5 and abs(imu["accel_body"][0]) < 0.5
    assert max(abs(g) for g in imu["gyro"]) < 0.05  # turn-on bias 8.7e-3 + 1 kHz noise
    # NED: resting on the ground, centre of gravity 3 cm above it -> D = -0.03
    assert r["position"][2] == pytest.approx(-0.03, abs=1e-3)
    assert r["velocity"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    assert r["quaternion"] == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-4)


def test_duplicates_unanswered_and_restart_resets(sim) -> None:
    _, ap = sim
    for k in range(1, 301):
        ap.send(k, [1700] * 4)  # climbing (11.7 N of thrust on 7.45 N): the world state changes
        last = ap.reply()
    assert last["position"][2] < -0.1  # lifted off (D up is negative)
    ap.send(300, [1700] * 4)  # duplicate of the last frame: ArduPilot re-sending while waiting
    # the first re-send may have crossed the reply in flight: a second reply would leave
    # ArduPilot one frame behind for good (it takes the next datagram as the next frame's)
    assert ap.reply(timeout=QUIET_S) is None
    # a second re-send of the frame: the reply was lost (SIM_JSON.cpp re-sends every ~1 s
    # and would wait forever): the same reply again, no physics step
    ap.send(300, [1700] * 4)
    assert ap.reply() == last
    ap.send(300, [1000] * 4)  # a third: the same again (the frame's commands were used once)
    assert ap.reply() == last
    ap.send(301, [1700] * 4)
    assert ap.reply()["timestamp"] == pytest.approx(last["timestamp"] + 0.001, abs=1e-12)
    ap.send(1)  # frame_count went back: ArduPilot restarted -> fresh world at t = 0
    r = ap.reply()
    assert r["timestamp"] == pytest.approx(0.001, abs=1e-12)
    assert r["position"][2] == pytest.approx(-0.03, abs=1e-3)


def test_only_the_first_sender_drives_the_plant(sim) -> None:
    """Issue 13: another address's servo packets (one that would reset the world with a lower
    frame count, one that would step it) are counted and dropped, and so is a frame rate that
    would jump the sim time (1 Hz: a second per frame)."""
    proc, ap = sim
    for k in range(1, 101):
        ap.send(k)
        last = ap.reply()
    stranger = FakeArduPilot(ap.addr[1])
    try:
        stranger.send(1)  # a "restart"
        stranger.send(101)  # the next frame
        assert stranger.reply(timeout=QUIET_S) is None
        assert ap.reply(timeout=QUIET_S) is None
    finally:
        stranger.close()
    ap.send(101, rate=1)
    assert ap.reply(timeout=QUIET_S) is None
    ap.send(101)
    assert ap.reply()["timestamp"] == pytest.approx(last["timestamp"] + 0.001, abs=1e-12)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=WAIT_S)
    err = proc.stderr.read() if proc.stderr else ""
    m = re.search(r"malformed=(\d+) resets=(\d+) missed_frames=\d+ foreign=(\d+)", err)
    assert m and tuple(map(int, m.groups())) == (1, 0, 2), err


def test_32_channel_packets_drive_the_servo_and_records_are_written(tmp_path: Path) -> None:
    rec = tmp_path / "plant.jsonl"
    proc, port = _start(tmp_path, "--lockstep", "--duration", "1", "--record-to", str(rec))
    ap = FakeArduPilot(port)
    try:
        pwm = [1000] * 32
        pwm[4] = 1750  # arm.ardupilot_servo = 5 (SERVO5): +0.5 of the 90 deg range -> +45 deg
        for k in range(1, 1001):  # one sim second of 1 kHz frames, 32-channel packets
            ap.send(k, pwm, n=32)
            assert ap.reply() is not None
        assert proc.wait(timeout=WAIT_S) == 0  # --duration reached
    finally:
        ap.close()
        if proc.poll() is None:
            proc.kill()
    ts, joint = series(list(read_records(rec)), "plant/truth/joint_rad")
    # record_rate_hz = 50 over 1 s; 0.01 rad for the servo loop's error under link gravity
    assert abs(len(ts) - 50) <= 1 and joint[-1] == pytest.approx(math.radians(45.0), abs=0.01)
    paths = {r["p"] for r in read_records(rec)}
    for name in (
        "pos_w",
        "vel_w",
        "acc_w",
        "quat_w_b",
        "omega_b",
        "roll_rad",
        "joint_rad",
        "rotor_omega",
        "thrust_n",
        "force_w",
        "force_e",
        "contact",
        "contact_point_w",
    ):
        assert f"plant/truth/{name}" in paths


def test_malformed_input_counted_and_survived(sim) -> None:
    proc, ap = sim
    ap.send(1)
    assert ap.reply() is not None
    for junk in (b"", b"\x00", b"hello world", build_servo_packet(1000, 2, [1000] * 16)[:30]):
        ap.sock.sendto(junk, ap.addr)
    assert ap.reply(timeout=QUIET_S) is None  # no reply to garbage
    ap.send(2)
    assert ap.reply()["timestamp"] == pytest.approx(0.002, abs=1e-12)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)  # stop it; it prints its link counters on the way out
    proc.wait(timeout=WAIT_S)
    err = proc.stderr.read() if proc.stderr else ""
    assert "malformed=4 " in err and "replies=2 " in err, err


def test_silence_after_the_first_packet_is_a_lockstep_timeout(tmp_path: Path) -> None:
    scen = tmp_path / "s.toml"
    scen.write_text('base = "case3"\n[run]\nlockstep_timeout_s = 0.3\n')
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from sim.cli import main; sys.exit(main())",
            "--autopilot",
            "ardupilot",
            "--port",
            "0",
            "--scenario",
            str(scen),
            "--lockstep",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        m = LISTEN.search(proc.stdout.readline())
        assert m
        ap = FakeArduPilot(int(m.group(2)))
        ap.send(1)
        assert ap.reply() is not None
        assert proc.wait(timeout=WAIT_S) == 3
        assert "lockstep timeout" in (proc.stderr.read() if proc.stderr else "")
        ap.close()
    finally:
        if proc.poll() is None:
            proc.kill()
