"""udt-autopilot and udt-sim as real processes on 127.0.0.1 for the integration tests that play
the companion (MAVSDK, or a test's own lockstep companion), and the plant's record read back as
truth."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from firmware_interface import frames
from firmware_interface.tap import read_records
from tests.helpers.sim_process import start_udt_sim

# Wall-clock budget for one expected event on a loaded 2-core machine; the test waits on the
# event itself, a fast machine never waits this long.
WAIT_S = 20.0


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)  # polling interval of the condition, not a synchronisation


def start_plant(tmp: Path, *extra: str) -> tuple[subprocess.Popen[str], int]:
    return start_udt_sim("px4", tmp / "scenario.toml", *extra, timeout_s=WAIT_S, merge_stderr=True)


def start_autopilot(tmp: Path, sim_port: int, off_port: int, *extra: str) -> subprocess.Popen[str]:
    argv = [
        sys.executable,
        "-c",
        "import sys; from firmware_interface.autopilot.cli import main; sys.exit(main())",
    ]
    argv += ["--sim", f"tcp:127.0.0.1:{sim_port}", "--offboard", f"udpout:127.0.0.1:{off_port}"]
    argv += [
        "--scenario",
        str(tmp / "scenario.toml"),
        "--record-to",
        str(tmp / "autopilot.jsonl"),
        *extra,
    ]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def truth_ned_frd(tmp: Path) -> list[tuple[int, np.ndarray]]:
    out = []
    for r in read_records(tmp / "plant.jsonl"):
        if r.get("p") == "plant/truth/quat_w_b":
            q = frames.quat_w_b_to_ned_frd(r["v"])
            out.append((int(r["t"]), frames.quat_to_rot(q)))
    return out


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
