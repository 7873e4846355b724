"""Start `udt-sim` as a real process on a free port and wait for its listening line (an event,
with a deadline): shared by the integration tests that play a peer of the plant."""

from __future__ import annotations

import re
import selectors
import subprocess
import sys
import time
from pathlib import Path

LISTEN = re.compile(r"udt-sim: listening on (tcp|udp):([\d.]+):(\d+) \((px4|ardupilot)\)")


def start_udt_sim(
    autopilot: str,
    scenario: Path,
    *extra: str,
    timeout_s: float = 15.0,
    merge_stderr: bool = False,
) -> tuple[subprocess.Popen[str], int]:
    """(process, port) of a plant listening for `autopilot` ("px4" or "ardupilot")."""
    argv = [sys.executable, "-c", "import sys; from sim.cli import main; sys.exit(main())"]
    argv += ["--autopilot", autopilot, "--port", "0", "--scenario", str(scenario), *extra]
    stderr = subprocess.STDOUT if merge_stderr else subprocess.PIPE
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=stderr, text=True)
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(deadline - time.monotonic()):
            line = proc.stdout.readline()
            m = LISTEN.search(line)
            if m and m.group(4) == autopilot:
                return proc, int(m.group(3))
            if not line:
                break
    proc.kill()
    out, err = proc.communicate()
    raise AssertionError(f"udt-sim did not print its listening line: {(err or out or '')[-2000:]}")
