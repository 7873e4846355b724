"""Starting a prepared real SITL (udt_sitl.harness.sitl) from a system test: its working folder made
anew, its output to a log file in the test's folder (read it when a test fails)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from udt_sitl.harness.sitl import ArduPilotSitl, Px4Sitl


def start_firmware(sitl: Px4Sitl | ArduPilotSitl, log: Path) -> subprocess.Popen[bytes]:
    sitl.prepare()
    with log.open("wb") as out:
        return subprocess.Popen(
            sitl.argv(),
            cwd=sitl.work,
            env=sitl.env(dict(os.environ)),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
