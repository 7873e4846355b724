"""Faults during whole runs (issue 6, "Faults"): a lossy link, killed programs, a flood of junk.

Each test is a real three-process run on loopback; the fault is injected from the test while the
mission goes on, triggered by the mission phase the companion records (never by a sleep).
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_interface.scenario import load_case
from firmware_interface.tap import read_records, series
from udt_sitl.harness.launcher import Stack, Tail, apply_overrides, free_port, run

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
PUSHING = ("INTERACT", "HOLD")


def tilt_deg(q: list[float]) -> float:
    _w, x, y, _z = q
    # angle between body z and world z: cos = 1 - 2 (x^2 + y^2)
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


def read_rrd_entities(path: Path) -> set[str]:
    import rerun.chunk as rc

    return {c.entity_path for c in rc.RrdReader(str(path)).store().stream()}


def test_lossy_link_still_meets_5pct(tmp_path: Path) -> None:
    """10 % loss and 20 ms jitter both ways between companion and autopilot, paced at real time
    (the companion free-runs, as on a bench): the force bound relaxes to 5 % (issue 6)."""
    procs: list[subprocess.Popen[str]] = []

    def via(companion_port: int) -> int:
        port = free_port(socket.SOCK_DGRAM)
        p = subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "tools" / "lossy_proxy.py"),
                "--listen",
                f"127.0.0.1:{port}",
                "--to",
                f"127.0.0.1:{companion_port}",
                "--loss",
                "0.1",
                "--jitter-ms",
                "20",
                "--seed",
                "5",
                "--duration",
                "900",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        procs.append(p)
        assert p.stdout is not None
        first = p.stdout.readline()  # the proxy says when it listens
        assert "listen" in first.lower(), first
        return port

    try:
        res = run(
            load_case(3),
            tmp_path / "lossy",
            realtime=True,
            speed=1.0,
            offboard_via=via,
            record=False,
        )
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=10)
    sm = res.summary
    assert sm["mission_ok"], sm
    assert abs(sm["force_true_ss_n"] - sm["force_desired_n"]) <= 0.05 * sm["force_desired_n"], sm


def test_killed_companion_failsafe_holds_or_lands(tmp_path: Path) -> None:
    killed: dict[str, Any] = {}

    def during(st: Stack) -> None:
        if not killed and st.phase in PUSHING:
            st.kill("companion")
            killed["phase"] = st.phase

    s = apply_overrides(load_case(3), duration_s=45.0)
    res = run(s, tmp_path / "kc", during=during, until="plant")
    assert killed, "the mission never reached the pushing phases"
    assert res.returncodes["plant"] == 0, "the plant must survive the companion"
    assert res.summary["mission_ok"] is False
    ap = list(read_records(tmp_path / "kc" / "autopilot.jsonl"))
    modes = [r["s"] for r in ap if r.get("p") == "autopilot/mode"]
    assert any(m in ("AUTO.LAND", "AUTO.LOITER") for m in modes), modes
    # After the failsafe the vehicle holds or lands without exceeding 30 deg of tilt (issue 4).
    t_fs = next(
        r["t"]
        for r in ap
        if r.get("p") == "autopilot/mode" and r["s"] in ("AUTO.LAND", "AUTO.LOITER")
    )
    ts, qs = series(read_records(tmp_path / "kc" / "plant.jsonl"), "plant/truth/quat_w_b")
    after = [tilt_deg(q) for t, q in zip(ts, qs, strict=True) if t >= t_fs]
    assert after and max(after) < 30.0
    ents = read_rrd_entities(tmp_path / "kc" / "recording.rrd")
    assert "/world/body" in ents and "/autopilot/mode" in ents


def test_killed_autopilot_stops_plant_with_message(tmp_path: Path) -> None:
    killed: dict[str, Any] = {}

    def during(st: Stack) -> None:
        if not killed and st.phase in PUSHING:
            st.kill("autopilot")
            killed["phase"] = st.phase

    res = run(load_case(3), tmp_path / "ka", during=during, until="plant")
    assert killed
    assert res.returncodes["plant"] not in (0, None)
    # the plant's last words name what happened (a clear message, not a silent fall)
    last = " ".join(res.lines["plant"][-3:]).lower()
    assert "autopilot" in last or "lockstep" in last, res.lines["plant"][-5:]
    ents = read_rrd_entities(tmp_path / "ka" / "recording.rrd")
    assert "/world/body" in ents and "/companion/phase" in ents
    recs = list(read_records(tmp_path / "ka" / "plant.jsonl"))
    assert recs, "the plant's records survive"


def test_flood_of_junk_changes_nothing(tmp_path: Path) -> None:
    """Random datagrams, truncated and CRC-corrupted MAVLink frames to every UDP port of the three
    programs and junk on a second TCP connection to the plant, during the whole push."""
    import psutil

    stop = threading.Event()
    sent = {"n": 0}

    def flood(ports: list[int], tcp_port: int) -> None:
        rng = random.Random(1234)
        frame = bytes.fromhex(
            "fd0900000001010000000000000000000203510403"
        )  # a HEARTBEAT-shaped frame
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            try:
                t = socket.create_connection(("127.0.0.1", tcp_port), timeout=1.0)
                t.sendall(bytes(rng.getrandbits(8) for _ in range(4096)))
            except OSError:
                t = None
            while not stop.is_set() and sent["n"] < 30000:
                kind = rng.randrange(3)
                if kind == 0:
                    data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 280)))
                elif kind == 1:
                    data = frame[: rng.randrange(1, len(frame))]
                else:
                    b = bytearray(frame)
                    b[rng.randrange(len(b))] ^= 0xFF
                    data = bytes(b)
                for p in ports:
                    with contextlib.suppress(OSError):
                        u.sendto(data, ("127.0.0.1", p))
                sent["n"] += 1
                if sent["n"] % 200 == 0:
                    stop.wait(0.002)  # bounded rate: ~100k datagrams/s at most
            if t is not None:
                t.close()

    started: dict[str, Any] = {}

    def during(st: Stack) -> None:
        if started or st.phase not in (
            "TAKEOFF",
            "SET_JOINT",
            "GOTO_APPROACH",
            "APPROACH",
            "CONTACT",
            *PUSHING,
        ):
            return
        ports: set[int] = set()
        for prog in st.programs.values():
            if prog.proc is None:
                continue
            try:
                for c in psutil.Process(prog.proc.pid).net_connections(kind="udp"):
                    if (c.laddr and c.laddr.ip.startswith("127.")) or (
                        c.laddr and c.laddr.ip == "0.0.0.0"
                    ):
                        ports.add(c.laddr.port)
            except psutil.Error:
                continue
        th = threading.Thread(target=flood, args=(sorted(ports), st.sim_port), daemon=True)
        th.start()
        started["ports"] = sorted(ports)
        started["thread"] = th

    try:
        res = run(load_case(3), tmp_path / "flood", during=during, record=False)
    finally:
        stop.set()
        if "thread" in started:
            started["thread"].join(timeout=10)
    assert started and len(started["ports"]) >= 2, started
    assert sent["n"] > 1000
    sm = res.summary
    assert sm["mission_ok"], sm
    assert abs(sm["force_true_ss_n"] - sm["force_desired_n"]) <= 0.02 * sm["force_desired_n"], sm
    # the junk was seen and counted by the link layers (autopilot link counters in its records)
    ap = list(read_records(tmp_path / "flood" / "autopilot.jsonl"))
    bad = [
        r["v"]
        for r in ap
        if isinstance(r.get("p"), str)
        and r["p"].startswith("autopilot/link/")
        and ("bad" in r["p"] or "malformed" in r["p"] or "unknown" in r["p"])
    ]
    assert bad and float(np.max(bad)) > 0


def test_ctrl_c_stops_the_run_and_leaves_a_readable_recording(tmp_path: Path) -> None:
    """SIGINT to `udt-sitl run` mid-mission (Ctrl-C at the terminal; the launcher's pump runs in
    an idle-priority thread then): exit 130 with one line saying where the records are, no
    program left running, and the recording and records so far readable."""
    import os
    import signal
    import time

    import psutil

    out = tmp_path / "int"
    cmd = [sys.executable, "-m", "udt_sitl.harness.cli", "run", "--case", "3", "--out", str(out)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait on the event (the plant's records past 3 s of sim time), bounded in wall time
        deadline = time.monotonic() + 120.0
        tail = Tail(out / "plant.jsonl")  # the new complete lines at each look
        seen = False
        while time.monotonic() < deadline and p.poll() is None and not seen:
            seen = any(r.get("t", 0) >= 3_000_000 for r in tail.read())
        assert seen, "sim time never reached 3 s"
        children = psutil.Process(p.pid).children(recursive=True)
        assert len(children) >= 3
        os.kill(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert f"interrupted; the records and the recording so far are in {out}" in err
    assert "Traceback" not in err, err
    _gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, alive
    assert (out / "recording.rrd").exists(), (err, sorted(x.name for x in out.iterdir()))
    ents = read_rrd_entities(out / "recording.rrd")
    assert "/world/body" in ents
    # the companion, stopped with SIGTERM, still wrote its summary (its counters, its phase)
    comp = json.loads((out / "companion.json").read_text())
    assert comp["steps"] > 0, comp


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_a_forged_far_future_imu_sample_changes_nothing(tmp_path: Path, signing: bool) -> None:
    # issue 13: one HIGHRES_IMU stamped 2^62 us, sent to the companion's port by a stranger,
    # had jumped the companion's clock; every real sample after it was "stale" and the
    # keep-alive flew the last setpoint to 1497 m. Now it is dropped and counted.
    from pymavlink.dialects.v20 import common as mav

    sent: dict[str, Any] = {}

    def during(st: Stack) -> None:
        if not sent and st.phase in PUSHING and st.offboard_port:
            m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
            imu = mav.MAVLink_highres_imu_message(2**62, 0.0, 0.0, -9.8, *([0.0] * 10), 0x1FFF, 0)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.sendto(imu.pack(m), ("127.0.0.1", st.offboard_port))
            s.close()
            sent["phase"] = st.phase

    s = apply_overrides(load_case(3), duration_s=45.0)
    res = run(s, tmp_path / "forged", during=during, record=False, signing=signing)
    assert sent, "the forged sample was never sent"
    sm = res.summary
    assert sm["mission_ok"] and sm["signed"] is signing, sm
    assert sm["sim_time_s"] < 45.0 + 1.0  # the plant's clock, not the forged one
    comp = json.loads((tmp_path / "forged" / "companion.json").read_text())
    if signing:
        # signed (the default): the stranger's unsigned frame never reaches the node
        assert comp["link"]["unsigned_rejected"] >= 1 and comp["imu_jumps_dropped"] == 0, comp
    else:
        # unsigned: the node's clock guard drops it
        assert comp["imu_jumps_dropped"] == 1, comp


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_a_strangers_mode_change_is_named_or_refused(tmp_path: Path, signing: bool) -> None:
    # issue 13: system 77 sent DO_SET_MODE AUTO.LAND during HOLD. Unsigned, the autopilot obeys
    # (as PX4 does) and the companion's abort line now says who changed the mode; signed (the
    # default), the unsigned command is refused and the mission ends DONE.
    from pymavlink.dialects.v20 import common as mav

    sent: dict[str, Any] = {}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)

    def during(st: Stack) -> None:
        if "bound" not in sent and st.gcs_port:
            sock.bind(("127.0.0.1", st.gcs_port))  # the GCS the autopilot streams to
            sent["bound"] = True
        if "cmd" in sent or st.phase not in PUSHING:
            return
        try:
            _, peer = sock.recvfrom(65536)  # the autopilot's own address
        except BlockingIOError:
            return
        m = mav.MAVLink(None, srcSystem=77, srcComponent=1)
        cmd = mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0
        )
        sock.sendto(cmd.pack(m), peer)
        sent["cmd"] = st.phase

    s = apply_overrides(load_case(3), duration_s=45.0)
    try:
        res = run(s, tmp_path / "stranger", during=during, record=False, signing=signing)
    finally:
        sock.close()
    assert "cmd" in sent, sent
    comp = json.loads((tmp_path / "stranger" / "companion.json").read_text())
    if signing:
        assert res.summary["mission_ok"], comp["abort_reason"]
    else:
        assert not res.summary["mission_ok"]
        why = comp["abort_reason"]
        # the contact is lost before the 1 Hz HEARTBEAT tells of the new mode; the abort line
        # carries what the autopilot said just before
        assert "Mode AUTO.LAND by command of system 77/1" in why, why
