"""The offboard behaviour the simulated autopilot copies, checked on real PX4 SITL (PROTOCOLS.md
section 2); skipped unless ``PX4_SITL_BIN`` points at the ``px4`` binary of a
``px4_sitl_default`` build.

The MAVSDK sequence of tests/integration/test_autopilot_mavsdk.py, against PX4 (none_iris,
airframe 10016) flying udt-sim: it is the reference the simulated autopilot is held to
(HEARTBEAT identity, MAVSDK's usual order set_attitude -> arm -> ``offboard.start()``
accepted on the first try, OFFBOARD and HOLD in custom_mode, arming, the attitude setpoint
flown, landing and auto-disarm).

PX4 is started through ``udt_sitl.harness.sitl.Px4Sitl`` (its own bin folder with the ``px4-NAME``
links, ``px4-rc.params``, a working folder in the test's tmp folder) on an instance taken with
``claim_instance``, so this runs side by side with other runs.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.helpers.sitl_process import start_firmware

pytestmark = pytest.mark.system

if not os.environ.get("PX4_SITL_BIN"):
    pytest.skip("PX4_SITL_BIN not set (path to a PX4 SITL px4 binary)", allow_module_level=True)

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard  # noqa: E402
from mavsdk.plugins.offboard.offboard import OffboardError  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

from udt_sitl.harness.sitl import Px4Sitl, claim_instance, sitl_binary  # noqa: E402

# Real PX4 boots and gets its EKF ready in 15-20 s on an idle machine; a loaded 2-CPU one
# running other tests takes longer. Each wait is on its event; this only bounds it.
BOOT_S = 120.0
# Case 3's hover thrust m_t g / T_max: px4-rc.params sets THR_MDL_FAC 1, so PX4's normalized
# thrust u gives T = u T_max on the plant's rotors (docs/INTERFACES.md).
HOVER_U = 0.76 * 9.80665 / (4 * 8.54858e-6 * 838.0**2)
LISTEN = re.compile(r"udt-sim: listening on tcp:([\d.]+):(\d+) \(px4\)")


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = BOOT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)  # condition polling interval, not a synchronisation


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=15)


@pytest.fixture
def px4_stack(tmp_path: Path) -> Iterator[Px4Sitl]:
    """udt-sim (case 3, real time) on the claimed instance's simulator port, then PX4."""
    claim = claim_instance("px4")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        sitl = Px4Sitl(sitl_binary("PX4_SITL_BIN"), tmp_path / "px4", claim.instance)
        plant_log = tmp_path / "plant.log"
        argv = [sys.executable, "-c", "import sys; from sim.cli import main; sys.exit(main())"]
        argv += ["--autopilot", "px4", "--port", str(sitl.sim_port), "--case", "3"]
        argv += ["--speed", "1", "--duration", "300"]
        # stdout to a file: nobody reads a pipe during the flight, and a full pipe would stall
        # the plant
        with plant_log.open("wb") as out:
            procs.append(subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT))
        wait_until(
            lambda: bool(LISTEN.search(plant_log.read_text())) or procs[0].poll() is not None,
            "udt-sim listening",
            30.0,
        )
        assert procs[0].poll() is None, plant_log.read_text()[-2000:]
        procs.append(start_firmware(sitl, tmp_path / "px4.log"))
        yield sitl
    finally:
        _stop(procs[::-1])  # PX4, then the plant
        claim.release()


def test_px4_offboard_reference(px4_stack: Px4Sitl) -> None:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        m.add_any_connection(f"udpin://0.0.0.0:{px4_stack.offboard_port}")
        system = m.first_autopilot(BOOT_S)
        assert system is not None
        action, offboard, tel = Action(system), Offboard(system), Telemetry(system)
        wait_until(lambda: tel.health().is_armable, "PX4 armable")
        # MAVSDK's usual order: set_attitude (one setpoint at once, then 20 Hz), arm, start().
        # PX4 takes it the first time: its rule is the last setpoint younger than COM_OF_LOSS_T
        # (commander/HealthAndArmingChecks/checks/offboardCheck.cpp), no count, no rate.
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, HOVER_U * 1.25))
        action.arm()
        try:
            offboard.start()  # the first try, no retry
        except OffboardError as exc:
            pytest.fail(f"PX4 refused offboard.start() after set_attitude + arm: {exc}")
        wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, "OFFBOARD", 10.0)
        wait_until(tel.armed, "armed", 10.0)
        wait_until(lambda: tel.position().relative_altitude_m > 1.0, "climb", 30.0)
        offboard.set_attitude(Attitude(5.0, 0.0, 0.0, HOVER_U))
        t0 = time.monotonic()
        wait_until(lambda: time.monotonic() - t0 > 2.0, "hold")  # the hold window
        e = tel.attitude_euler()
        assert abs(e.roll_deg - 5.0) < 3.0  # PX4's own estimate; its loop tracks a few deg
        offboard.stop()
        wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, "HOLD", 10.0)
        action.land()
        wait_until(lambda: not tel.in_air(), "landed", 90.0)
        wait_until(lambda: not tel.armed(), "auto-disarm", 30.0)
    finally:
        m.destroy()
