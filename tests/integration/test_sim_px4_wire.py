"""udt-sim over a real TCP socket, with this test playing PX4's part (PROTOCOLS.md section 1).

The plant runs as its own process (the ``udt-sim`` entry point); frames are decoded here with
pymavlink's parser, independent of the plant's hand-written packers.
"""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface import frames
from tests.helpers.sim_process import start_udt_sim

pytestmark = pytest.mark.integration

# Wall-clock budget for any one expected event on a loaded 2-core machine (PyBullet start-up
# is ~0.5 s); tests wait on the event itself, so a fast machine never waits this long.
WAIT_S = 15.0
PERIOD_US = 4000  # 250 Hz HIL_SENSOR (sensors.imu_rate_hz)


def _start(tmp_path: Path, *extra: str, toml: str = "") -> tuple[subprocess.Popen[str], int]:
    scen = tmp_path / "scenario.toml"
    scen.write_text('base = "case3"\n' + toml)
    return start_udt_sim("px4", scen, *extra, timeout_s=WAIT_S)


class FakePx4:
    """PX4's side of the simulator link, pymavlink-decoded."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.pending: list[mav.MAVLink_message] = []

    def send(self, msg: mav.MAVLink_message) -> None:
        self.sock.sendall(msg.pack(self.mav))

    def messages(self, timeout: float = WAIT_S) -> list[mav.MAVLink_message]:
        """What arrived (waits up to timeout for the first bytes)."""
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(1 << 16)
        except TimeoutError:
            return []
        if not data:
            raise EOFError
        out = self.rx.parse_buffer(data) or []
        return [m for m in out if m.get_type() != "BAD_DATA"]

    def next_sensor(self, timeout: float = WAIT_S) -> tuple[mav.MAVLink_message, list]:
        """The next HIL_SENSOR and the other messages of its tick (one socket write per tick)."""
        deadline = time.monotonic() + timeout
        before: list[mav.MAVLink_message] = []
        while True:
            while self.pending:
                m = self.pending.pop(0)
                if m.get_type() == "HIL_SENSOR":
                    # the rest of the tick follows the HIL_SENSOR in the same write
                    rest = []
                    while self.pending and self.pending[0].get_type() != "HIL_SENSOR":
                        rest.append(self.pending.pop(0))
                    return m, before + rest
                before.append(m)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("no HIL_SENSOR")
            self.pending.extend(self.messages(remaining))

    def answer(self, t_us: int, controls: list[float] | None = None, mode: int = 1) -> None:
        c = controls if controls is not None else [0.0] * 16
        self.send(self.mav.hil_actuator_controls_encode(t_us, c, mode, 1))

    def close(self) -> None:
        self.sock.close()


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=WAIT_S)


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], FakePx4]]:
    proc, port = _start(tmp_path, "--lockstep", "--duration", "30")
    px4 = FakePx4(port)
    yield proc, px4
    px4.close()
    _stop(proc)


def test_free_run_then_one_step_per_answer(sim: tuple[subprocess.Popen[str], FakePx4]) -> None:
    _, px4 = sim
    # free-run: sensors keep coming with no answer, one sensor period apart, from t = 4000 us
    s, _ = px4.next_sensor()
    assert s.time_usec == PERIOD_US
    t = s.time_usec
    for _ in range(4):
        s, _ = px4.next_sensor()
        assert s.time_usec == t + PERIOD_US
        t = s.time_usec
    # answering every HIL_SENSOR as PX4 does: the first accepted answer switches to lockstep
    # (a free-run tick already in flight may come first; either way the next one is one period
    # on), then exactly one HIL_SENSOR, one period later, per answer
    for _ in range(100):
        px4.answer(t)
        s, _ = px4.next_sensor()
        assert s.time_usec == t + PERIOD_US
        t = s.time_usec
    # no answer, no step: nothing arrives (0.5 s is ~1000 ticks at this plant's speed)
    assert px4.messages(timeout=0.5) == []
    px4.answer(t)
    s, _ = px4.next_sensor()
    assert s.time_usec == t + PERIOD_US


def test_units_fields_and_rates(sim: tuple[subprocess.Popen[str], FakePx4]) -> None:
    _, px4 = sim
    s, _ = px4.next_sensor()
    t = s.time_usec
    ticks = []
    for _ in range(250):  # one sim second in lockstep
        px4.answer(t)
        s, others = px4.next_sensor()
        t = s.time_usec
        ticks.append((s, others))
    fu = [s.fields_updated for s, _ in ticks]
    imu = 0b111 | 0b111000
    assert all(f & imu == imu for f in fu)  # accel and gyro every tick
    # each group is all-or-nothing; mag at 100 Hz, baro at 50 Hz (+-1 for where the second starts)
    assert all(f & 0x1C0 in (0, 0x1C0) and f & 0x1A00 in (0, 0x1A00) for f in fu)
    assert abs(sum(1 for f in fu if f & 0x1C0) - 100) <= 1
    assert abs(sum(1 for f in fu if f & 0x1A00) - 50) <= 1
    assert all(f & 0x400 == 0 for f in fu)  # no airspeed sensor
    assert all(s.id == 0 for s, _ in ticks)
    s = ticks[-1][0]
    # at rest on the ground: specific force ~[0, 0, -g] FRD; 0.5 m/s^2 bounds the turn-on bias
    # (0.196) plus 4 sigma of white noise (1.86e-3 * sqrt(250) = 0.03)
    assert abs(s.xacc) < 0.5 and abs(s.yacc) < 0.5 and abs(s.zacc + 9.80665) < 0.5
    assert max(abs(s.xgyro), abs(s.ygyro), abs(s.zgyro)) < 0.02  # turn-on bias 8.7e-3 + noise
    # mag: the NED field in FRD at zero attitude (gauss), noise 4e-4 * sqrt(100) = 4e-3
    assert s.xmag == pytest.approx(0.21523, abs=0.02) and s.zmag == pytest.approx(0.42741, abs=0.02)
    # baro in hPa at 488 m AMSL + 0.03 m, ISA; 1 Pa noise = 0.01 hPa
    assert s.abs_pressure == pytest.approx(frames.isa_pressure_pa(488.03) / 100.0, abs=0.05)
    assert s.pressure_alt == pytest.approx(488.03, abs=1.0)
    assert s.temperature == pytest.approx(frames.isa_temperature_c(488.03), abs=0.01)
    gps = [m for _, o in ticks for m in o if m.get_type() == "HIL_GPS"]
    assert abs(len(gps) - 10) <= 1  # sensors.gps_rate_hz = 10
    g = gps[-1]
    assert g.fix_type >= 3 and g.satellites_visible == 10 and g.eph == 100 and g.epv == 100
    # 1e7 deg; 0.2 m horizontal noise is ~2e-6 deg; alt in mm AMSL with 0.4 m noise
    assert g.lat == pytest.approx(473977420, abs=200) and g.lon == pytest.approx(85455940, abs=300)
    assert g.alt == pytest.approx(488030, abs=2500)
    joints = [m for _, o in ticks for m in o if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert abs(len(joints) - 50) <= 1 and all(j.name == "ARM_JOINT" for j in joints)
    assert abs(joints[-1].value) < 1e-3  # servo centred: alpha = 0
    assert not [m for _, o in ticks for m in o if m.get_type() == "HIL_STATE_QUATERNION"]
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 200 for m, _ in ticks)


def test_state_quaternion_after_set_message_interval(
    sim: tuple[subprocess.Popen[str], FakePx4],
) -> None:
    _, px4 = sim
    s, _ = px4.next_sensor()
    t = s.time_usec
    px4.send(px4.mav.heartbeat_encode(0, 12, 1, 0, 0, 3))  # ignored by the plant
    px4.send(px4.mav.command_long_encode(1, 200, 511, 0, 115, 8000, 0, 0, 0, 0, 0))
    acks, states = [], []
    for _ in range(100):
        px4.answer(t)
        s, others = px4.next_sensor()
        t = s.time_usec
        acks += [m for m in others if m.get_type() == "COMMAND_ACK"]
        states += [m for m in others if m.get_type() == "HIL_STATE_QUATERNION"]
    assert len(acks) == 1 and acks[0].command == 511 and acks[0].result == 0
    # 8000 us interval over 100 ticks of 4000 us: every second tick (+-2 for the start)
    assert abs(len(states) - 50) <= 2
    q = states[-1].attitude_quaternion
    assert q[0] == pytest.approx(1.0, abs=1e-3)  # level on the ground
    assert states[-1].alt == pytest.approx(488030, abs=5)  # truth, mm AMSL


def test_armed_controls_drive_the_motors_and_disarmed_do_not(
    sim: tuple[subprocess.Popen[str], FakePx4],
) -> None:
    _, px4 = sim
    s, _ = px4.next_sensor()
    t = s.time_usec
    full = [1.0] * 4 + [0.0] * 12
    for _ in range(50):  # disarmed (mode 1): PX4 sends zeros, but even ones must not spin up
        px4.answer(t, full, mode=1)
        s, _ = px4.next_sensor()
        t = s.time_usec
    assert s.zacc == pytest.approx(-9.80665, abs=0.5)  # still resting
    for _ in range(50):  # armed (mode 129), full thrust: 24 N on 0.76 kg, ~3 g of specific force
        px4.answer(t, full, mode=129)
        s, _ = px4.next_sensor()
        t = s.time_usec
    assert s.zacc < -25.0


def test_servo_channel_moves_the_joint(sim: tuple[subprocess.Popen[str], FakePx4]) -> None:
    _, px4 = sim
    s, _ = px4.next_sensor()
    t = s.time_usec
    ctl = [0.0] * 16
    ctl[4] = -0.5  # arm.channel = 4: -0.5 * 90 deg
    joints = []
    for _ in range(250):
        px4.answer(t, ctl, mode=1)
        s, others = px4.next_sensor()
        t = s.time_usec
        joints += [m.value for m in others if m.get_type() == "NAMED_VALUE_FLOAT"]
    # 1 s at 180 deg/s is enough to get to -45 deg; 0.01 rad for the servo's loop error under
    # the link's gravity torque
    assert joints[-1] == pytest.approx(math.radians(-45.0), abs=0.01)


def _into_lockstep(px4: FakePx4) -> int:
    """Answer 20 ticks; the time of the HIL_SENSOR now waiting for its answer."""
    s, _ = px4.next_sensor()
    t = s.time_usec
    for _ in range(20):
        px4.answer(t)
        s, _ = px4.next_sensor()
        t = s.time_usec
    return int(t)


def test_malformed_bytes_are_survived(sim: tuple[subprocess.Popen[str], FakePx4]) -> None:
    proc, px4 = sim
    t = _into_lockstep(px4)
    good = px4.mav.hil_actuator_controls_encode(t, [0.0] * 16, 1, 1).pack(px4.mav)
    bad = bytearray(px4.mav.hil_actuator_controls_encode(t, [0.0] * 16, 1, 1).pack(px4.mav))
    bad[-1] ^= 0x55  # broken CRC: must not count as an answer
    px4.sock.sendall(b"\x00\xffgarbage\xfd\x09" + bytes(bad) + b"\xfe\x03\x00")
    assert px4.messages(timeout=0.3) == []  # no step for garbage
    px4.sock.sendall(good)
    s, _ = px4.next_sensor()
    assert s.time_usec == t + PERIOD_US
    assert proc.poll() is None
    px4.close()  # autopilot gone: the plant exits 4 and prints its link counters
    assert proc.wait(timeout=WAIT_S) == 4
    err = proc.stderr.read() if proc.stderr else ""
    m = re.search(r"bad_crc=(\d+) garbage_bytes=(\d+)", err)
    assert m and int(m.group(1)) >= 1 and int(m.group(2)) >= 10, err


def test_answers_to_samples_never_sent_or_not_finite_do_not_step(
    sim: tuple[subprocess.Popen[str], FakePx4],
) -> None:
    """Issue 13: an answer stamped after the newest HIL_SENSOR (2^62, or one period ahead) and
    one with a NaN motor command are counted and dropped: the world does not step on them."""
    proc, px4 = sim
    t = _into_lockstep(px4)
    px4.answer(2**62)
    px4.answer(t + PERIOD_US)
    px4.answer(t, [math.nan] + [0.0] * 15, mode=129)
    assert px4.messages(timeout=0.3) == []  # no step
    px4.answer(t)
    s, _ = px4.next_sensor()
    assert s.time_usec == t + PERIOD_US
    px4.close()
    assert proc.wait(timeout=WAIT_S) == 4
    err = proc.stderr.read() if proc.stderr else ""
    m = re.search(r"future_answers=(\d+) bad_controls=(\d+)", err)
    assert m and (int(m.group(1)), int(m.group(2))) == (2, 1), err


def test_duration_ends_with_exit_0(tmp_path: Path) -> None:
    proc, port = _start(tmp_path, "--lockstep", "--duration", "1")
    px4 = FakePx4(port)
    try:
        s, _ = px4.next_sensor()
        t = s.time_usec
        last = t
        try:
            while True:
                px4.answer(t)
                s, _ = px4.next_sensor()
                t = last = s.time_usec
        except (EOFError, TimeoutError, ConnectionError):
            pass
        assert proc.wait(timeout=WAIT_S) == 0
        assert last == 1_000_000  # exactly the duration in sim time
        out = proc.stdout.read() if proc.stdout else ""
        assert "udt-sim: t=   1.000 s" in out  # the status line of sim second 1
    finally:
        px4.close()
        _stop(proc)


def test_lockstep_timeout_stops_with_a_message(tmp_path: Path) -> None:
    proc, port = _start(tmp_path, "--lockstep", toml="[run]\nlockstep_timeout_s = 0.3\n")
    px4 = FakePx4(port)
    try:
        s, _ = px4.next_sensor()
        px4.answer(s.time_usec)
        rc = proc.wait(timeout=WAIT_S)
        err = proc.stderr.read() if proc.stderr else ""
        assert rc == 3, err
        assert "lockstep timeout" in err and "0.3 s" in err
    finally:
        px4.close()
        _stop(proc)


def test_autopilot_gone_exits_non_zero(tmp_path: Path) -> None:
    proc, port = _start(tmp_path, "--lockstep")
    px4 = FakePx4(port)
    s, _ = px4.next_sensor()
    px4.answer(s.time_usec)
    px4.close()
    rc = proc.wait(timeout=WAIT_S)
    err = proc.stderr.read() if proc.stderr else ""
    assert rc == 4 and "autopilot gone" in err
    _stop(proc)


def test_bad_scenario_value_exits_2(tmp_path: Path) -> None:
    scen = tmp_path / "bad.toml"
    scen.write_text('base = "case3"\n[surface]\nfriction = -1.0\n')
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from sim.cli import main; sys.exit(main())",
            "--autopilot",
            "px4",
            "--scenario",
            str(scen),
        ],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert r.returncode == 2 and "surface.friction" in r.stderr


def test_paced_run_keeps_sim_time_at_speed_times_wall_time(tmp_path: Path) -> None:
    proc, port = _start(tmp_path, "--speed", "2", "--duration", "1")
    px4 = FakePx4(port)
    try:
        s, _ = px4.next_sensor()
        t = s.time_usec
        w0 = time.monotonic()
        try:
            while True:
                px4.answer(t)
                s, _ = px4.next_sensor()
                t = s.time_usec
                w1 = time.monotonic()
        except (EOFError, TimeoutError, ConnectionError):
            pass
        assert proc.wait(timeout=WAIT_S) == 0 and t == 1_000_000
        # (1 s - 4 ms) of sim time at 2x real time cannot take less than 498 ms of wall time;
        # unpaced this takes ~0.1 s. Only a lower bound: a loaded machine may be slower.
        assert w1 - w0 >= (1.0 - 0.004) / 2.0 * 0.99
    finally:
        px4.close()
        _stop(proc)


def test_pipelined_lockstep_keeps_one_sample_in_flight(tmp_path: Path) -> None:
    """``--pipeline``: the step t_k -> t_k+1 uses the answer to the sample of t_k-1, so after
    each answer the plant sends the sample two periods on; an answer that arrives early (the
    one to the newest sample, in the same write) is held for its step, not applied at once."""
    proc, port = _start(tmp_path, "--lockstep", "--pipeline", "--duration", "30")
    px4 = FakePx4(port)
    try:
        s, _ = px4.next_sensor()
        t = s.time_usec
        px4.answer(t)  # entering lockstep on the answer to the newest sample
        # free-run samples already in flight come first; then the entering answer drives two
        # steps (it is also the one the second step uses: held one more period)
        while True:
            s, _ = px4.next_sensor()
            if s.time_usec == t + 2 * PERIOD_US:
                break
            assert s.time_usec == t + PERIOD_US
        t1, t2 = t + PERIOD_US, t + 2 * PERIOD_US
        # now the plant waits for the answer to t1 (not t2): answering t2 alone steps nothing
        px4.answer(t2)
        assert px4.messages(timeout=0.5) == []  # (0.5 s is ~1000 ticks at this plant's speed)
        # the answer to t1 releases the step to t3; the early answer to t2 is then the one for
        # the step after it, so t4 follows without another answer
        px4.answer(t1)
        s3, _ = px4.next_sensor()
        assert s3.time_usec == t2 + PERIOD_US
        s4, _ = px4.next_sensor()
        assert s4.time_usec == t2 + 2 * PERIOD_US
        assert px4.messages(timeout=0.5) == []  # waiting for the answer to t3
        # in steady state one answer per sample, each releasing the sample two periods on
        t = s4.time_usec
        px4.answer(s3.time_usec)
        for _ in range(100):
            s, _ = px4.next_sensor()
            assert s.time_usec == t + PERIOD_US
            px4.answer(t)
            t = s.time_usec
    finally:
        px4.close()
        _stop(proc)
