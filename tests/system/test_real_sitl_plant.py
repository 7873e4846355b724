"""The plant against real firmware (PROTOCOLS.md sections 1 and 3); skipped unless
``PX4_SITL_BIN`` (the PX4 SITL ``px4`` binary of a ``px4_sitl_default`` build) or
``ARDUPILOT_SITL_BIN`` (an ``arducopter`` SITL binary) is set.

What they show: the real autopilot drives the plant in lockstep (the plant's status lines
advance in sim time, which only happens past free-run when answers come) and the plant exits 0
at its duration.
"""

from __future__ import annotations

import os
import re
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

# Real firmware boots in seconds to tens of seconds; these bound the whole run.
BOOT_S = 90.0
STATUS = re.compile(r"udt-sim: t=\s*([\d.]+) s")


def _plant(autopilot: str, port: int, duration: float) -> tuple[subprocess.Popen[str], int]:
    argv = [
        sys.executable,
        "-c",
        "import sys; from sim.cli import main; sys.exit(main())",
        "--autopilot",
        autopilot,
        "--port",
        str(port),
        "--case",
        "3",
        "--duration",
        str(duration),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    m = re.search(r":(\d+) \(", proc.stdout.readline())
    assert m, "no listening line"
    return proc, int(m.group(1))


def _status_times(proc: subprocess.Popen[str], timeout_s: float) -> list[float]:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    out: list[float] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if sel.select(max(0.0, deadline - time.monotonic())):
            line = proc.stdout.readline()
            if not line:
                break
            m = STATUS.search(line)
            if m:
                out.append(float(m.group(1)))
    return out


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_px4_sitl_drives_the_plant_in_lockstep(tmp_path: Path) -> None:
    px4_bin = Path(os.environ["PX4_SITL_BIN"]).resolve()
    etc = px4_bin.parent.parent / "etc"  # build/px4_sitl_default/etc
    plant, _port = _plant("px4", 4560, 20.0)  # PX4 instance 0 connects to 4560
    env = dict(
        os.environ,
        PX4_SYS_AUTOSTART="10016",
        PX4_SIM_MODEL="none_iris",
        PX4_SIM_HOSTNAME="127.0.0.1",
    )
    rootfs = tmp_path / "rootfs"
    rootfs.mkdir()
    # the same invocation as udt_sitl.launcher: daemon mode, instance 0, a fresh working dir
    px4 = subprocess.Popen(
        [str(px4_bin), "-d", "-i", "0", "-w", str(rootfs), str(etc)],
        cwd=rootfs,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        times = _status_times(plant, BOOT_S)
        assert plant.wait(timeout=BOOT_S) == 0
        assert times and times[-1] >= 19.0  # the whole duration ran
    finally:
        for p in (px4, plant):
            if p.poll() is None:
                p.kill()


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_ardupilot_sitl_drives_the_plant(tmp_path: Path) -> None:
    plant, _port = _plant("ardupilot", 9002, 10.0)
    params = tmp_path / "quadx.parm"
    params.write_text("FRAME_CLASS 1\nFRAME_TYPE 1\n")  # PROTOCOLS.md section 3: quad-X
    ap = subprocess.Popen(
        [
            os.environ["ARDUPILOT_SITL_BIN"],
            "--model",
            "JSON:127.0.0.1",
            "--speedup",
            "1",
            "--defaults",
            str(params),
            "-I0",
            "--home",
            "47.397742,8.545594,488.0,0",  # the scenario's home (world section)
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    client = None
    try:
        # ArduPilot sends no servo packets until a MAVLink client is on its first port
        deadline = time.monotonic() + BOOT_S
        while client is None:
            try:
                client = socket.create_connection(("127.0.0.1", 5760), timeout=1.0)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)  # connect retry pacing, not synchronisation
        times = _status_times(plant, BOOT_S)
        assert plant.wait(timeout=BOOT_S) == 0
        assert times and times[-1] >= 9.0
    finally:
        if client is not None:
            client.close()
        for p in (ap, plant):
            if p.poll() is None:
                p.kill()
