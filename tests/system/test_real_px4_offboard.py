"""The offboard behaviour the simulated autopilot copies, checked on real PX4 SITL (PROTOCOLS.md
section 2); skipped unless ``PX4_SITL_BIN`` points at the ``px4`` binary of a
``px4_sitl_default`` build.

The same MAVSDK sequence as tests/integration/test_autopilot_mavsdk.py, against PX4 (none_iris,
airframe 10016) flying udt-sim: it is the reference the simulated autopilot is held to
(HEARTBEAT identity, OFFBOARD refused without a stream and accepted with one, OFFBOARD and
HOLD in custom_mode, arming, the attitude setpoint flown).
"""

from __future__ import annotations

import os
import re
import selectors
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

PX4 = os.environ.get("PX4_SITL_BIN")
if not PX4:
    pytest.skip("PX4_SITL_BIN not set (path to a PX4 SITL px4 binary)", allow_module_level=True)

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard  # noqa: E402
from mavsdk.plugins.offboard.offboard import OffboardError  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

from udt_sitl.launcher import PX4_SITL_PARAMS  # noqa: E402

# Real PX4 boots and gets its EKF ready in seconds to tens of seconds.
BOOT_S = 120.0
LISTEN = re.compile(r"udt-sim: listening on tcp:([\d.]+):(\d+) \(px4\)")


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = BOOT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)  # condition polling interval, not a synchronisation


@pytest.fixture
def px4_stack() -> Iterator[None]:
    argv = [sys.executable, "-c", "import sys; from sim.cli import main; sys.exit(main())"]
    argv += ["--autopilot", "px4", "--port", "4560", "--case", "3", "--speed", "1"]
    argv += ["--duration", "300"]
    plant = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert plant.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(plant.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and sel.select(deadline - time.monotonic()):
        if LISTEN.search(plant.stdout.readline()):
            break
    binary = Path(PX4)  # type: ignore[arg-type]
    tmp = tempfile.TemporaryDirectory(prefix="udt-px4-")
    env = dict(os.environ)
    env.update(
        {
            "PX4_SYS_AUTOSTART": "10016",
            "PX4_SIM_MODEL": "none_iris",
            "PX4_SIM_HOSTNAME": "127.0.0.1",
            # the plant's rotor law, as the launcher sets it (udt_sitl.launcher.PX4_SITL_PARAMS)
            **{f"PX4_PARAM_{k}": v for k, v in PX4_SITL_PARAMS.items()},
        }
    )
    px4 = subprocess.Popen(
        [str(binary), "-d", "-i", "0", "-w", tmp.name, str(binary.parent.parent / "etc")],
        cwd=tmp.name,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield
    finally:
        for p in (px4, plant):
            p.terminate()
        for p in (px4, plant):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        tmp.cleanup()


def test_px4_offboard_reference(px4_stack: None) -> None:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        m.add_any_connection("udpin://0.0.0.0:14540")
        system = m.first_autopilot(BOOT_S)
        assert system is not None
        action, offboard, tel = Action(system), Offboard(system), Telemetry(system)
        wait_until(lambda: tel.health().is_armable, "PX4 armable")
        action.arm()
        wait_until(tel.armed, "armed")
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
        deadline = time.monotonic() + 30.0
        while True:
            try:
                offboard.start()
                break
            except OffboardError:
                assert time.monotonic() < deadline, "PX4 never accepted OFFBOARD"
                time.sleep(0.1)
        wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, "OFFBOARD", 10.0)
        wait_until(lambda: tel.position().relative_altitude_m > 1.0, "climb", 30.0)
        offboard.set_attitude(Attitude(5.0, 0.0, 0.0, 0.5))
        t0 = time.monotonic()
        wait_until(lambda: time.monotonic() - t0 > 2.0, "hold")
        e = tel.attitude_euler()
        assert abs(e.roll_deg - 5.0) < 3.0  # PX4's own estimate; its loop tracks a few deg
        offboard.stop()
        wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, "HOLD", 10.0)
        action.land()
        wait_until(lambda: not tel.in_air(), "landed", 90.0)
        wait_until(lambda: not tel.armed(), "auto-disarm", 30.0)
    finally:
        m.destroy()
