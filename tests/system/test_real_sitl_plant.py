"""The plant against real firmware (PROTOCOLS.md sections 1 and 3); skipped unless
``PX4_SITL_BIN`` (the PX4 SITL ``px4`` binary of a ``px4_sitl_default`` build) or
``ARDUPILOT_SITL_BIN`` (an ``arducopter`` SITL binary) is set.

What they show: the real autopilot drives the plant in lockstep (the plant's status lines
advance in sim time, which only happens past free-run when answers come) and the plant exits 0
at its duration.

The firmware is started through ``udt_sitl.harness.sitl`` (``Px4Sitl`` / ``ArduPilotSitl``: the
working folder, PX4's ``px4-NAME`` links and ``px4-rc.params``, ArduPilot's defaults file) on
an instance taken with ``claim_instance``, so these run side by side with other runs; the plant
listens on that instance's port.
"""

from __future__ import annotations

import os
import re
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_interface.scenario import load_case
from tests.helpers.sitl_process import start_firmware
from udt_sitl.harness.sitl import (
    ArduPilotSitl,
    Px4Sitl,
    ardupilot_sitl_params,
    claim_instance,
    sitl_binary,
)

pytestmark = pytest.mark.system

# Real firmware boots in seconds to tens of seconds (PX4 15-20 s on an idle machine; a loaded
# 2-CPU one running other tests takes longer); these bound the whole run, each wait is on its
# event.
BOOT_S = 180.0
LISTEN_S = 30.0
STATUS = re.compile(r"udt-sim: t=\s*([\d.]+) s")
LISTEN = re.compile(r"udt-sim: listening on (tcp|udp):([\d.]+):(\d+) \((px4|ardupilot)\)")


class _Lines:
    """The lines a process prints, each read with a deadline: raw reads of the pipe split here,
    so a line already read is never left in a buffer that ``select`` does not see."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self.fd = proc.stdout.fileno()
        self.buf = b""
        self.eof = False

    def next(self, deadline: float) -> str | None:
        """The next line; None at the end of the output or at the deadline."""
        while b"\n" not in self.buf and not self.eof:
            left = deadline - time.monotonic()
            if left <= 0.0 or not select.select([self.fd], [], [], left)[0]:
                return None
            chunk = os.read(self.fd, 65536)
            self.eof = not chunk
            self.buf += chunk
        if not self.buf:
            return None
        line, _, self.buf = self.buf.partition(b"\n")
        return line.decode(errors="replace")


def _plant(autopilot: str, port: int, duration: float) -> tuple[subprocess.Popen[bytes], _Lines]:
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
    # one pipe (stderr merged), read to its end by _status_times: nothing is left unread
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, bufsize=0)
    lines = _Lines(proc)
    deadline = time.monotonic() + LISTEN_S
    seen: list[str] = []
    while (line := lines.next(deadline)) is not None:
        seen.append(line)
        m = LISTEN.search(line)
        if m and m.group(4) == autopilot:
            assert int(m.group(3)) == port, line
            return proc, lines
    proc.kill()
    proc.wait(timeout=15)
    raise AssertionError(f"udt-sim printed no listening line in {LISTEN_S:g} s: {seen[-20:]}")


def _status_times(lines: _Lines, timeout_s: float) -> list[float]:
    """The sim times of the plant's status lines, to the end of its output (it exits at its
    duration) or the deadline."""
    out: list[float] = []
    deadline = time.monotonic() + timeout_s
    while (line := lines.next(deadline)) is not None:
        m = STATUS.search(line)
        if m:
            out.append(float(m.group(1)))
    return out


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()  # ArduPilot ignores SIGTERM while it waits for the simulator
    for p in procs:
        p.wait(timeout=15)


@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_px4_sitl_drives_the_plant_in_lockstep(tmp_path: Path) -> None:
    claim = claim_instance("px4")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        sitl = Px4Sitl(sitl_binary("PX4_SITL_BIN"), tmp_path / "px4", claim.instance)
        plant, lines = _plant("px4", sitl.sim_port, 20.0)  # PX4 instance N connects to 4560 + N
        procs.append(plant)
        procs.append(start_firmware(sitl, tmp_path / "px4.log"))
        times = _status_times(lines, BOOT_S)
        assert plant.wait(timeout=BOOT_S) == 0
        assert times and times[-1] >= 19.0  # the whole duration ran
    finally:
        _stop(procs[::-1])
        claim.release()


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_ardupilot_sitl_drives_the_plant(tmp_path: Path) -> None:
    claim = claim_instance("ardupilot")
    procs: list[subprocess.Popen[bytes]] = []
    client = None
    try:
        sc = load_case(3)
        w = sc.world
        sitl = ArduPilotSitl(
            sitl_binary("ARDUPILOT_SITL_BIN"),
            tmp_path / "ardupilot",
            (w.home_lat_deg, w.home_lon_deg, w.home_alt_m, 0.0),  # the scenario's home
            claim.instance,
            # quad-X (PROTOCOLS.md section 3) and the plant's rotor law, as the launcher sets
            ardupilot_sitl_params(sc.arm.ardupilot_servo),
            speed=1.0,
        )
        plant, lines = _plant("ardupilot", sitl.json_port, 10.0)
        procs.append(plant)
        procs.append(start_firmware(sitl, tmp_path / "ardupilot.log"))
        # ArduPilot sends no servo packets until a MAVLink client is on its first port
        deadline = time.monotonic() + BOOT_S
        while client is None:
            try:
                client = socket.create_connection(("127.0.0.1", sitl.mavlink_port), timeout=1.0)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)  # connect retry pacing, not synchronisation
        times = _status_times(lines, BOOT_S)
        assert plant.wait(timeout=BOOT_S) == 0
        assert times and times[-1] >= 9.0
    finally:
        if client is not None:
            client.close()
        _stop(procs[::-1])
        claim.release()
