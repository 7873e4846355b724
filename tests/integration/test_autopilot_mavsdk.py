"""MAVSDK (PyPI ``mavsdk`` 4.x, the native binding) flies udt-autopilot + udt-sim (issue 4).

Real processes on 127.0.0.1: the plant paced at real time (MAVSDK streams its setpoints at
20 Hz of wall clock, so sim time must run at wall speed for PX4's COM_OF_LOSS_T rule to mean
what it means on a vehicle), the autopilot connected to it, MAVSDK on the offboard port.
Truth comes from the plant's record file (plant/truth/quat_w_b), never from the autopilot.
"""

from __future__ import annotations

import contextlib
import math
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_interface import frames
from firmware_interface.tap import read_records
from tests.helpers.autopilot_stack import (
    WAIT_S,
    angle_deg,
    free_udp_port,
    start_autopilot,
    start_plant,
    truth_ned_frd,
    wait_until,
)

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard  # noqa: E402
from mavsdk.plugins.offboard.offboard import OffboardError  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

pytestmark = pytest.mark.integration

HOVER_U = 0.76 * 9.80665 / (4 * 8.54858e-6 * 838.0**2)  # m_t g / T_max of case 3


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    (tmp_path / "scenario.toml").write_text('base = "case3"\n')
    off_port = free_udp_port()
    plant, sim_port = start_plant(
        tmp_path, "--speed", "1", "--duration", "120", "--record-to", str(tmp_path / "plant.jsonl")
    )
    ap = start_autopilot(tmp_path, sim_port, off_port)
    try:
        yield tmp_path, off_port
    finally:
        for p in (ap, plant):
            p.terminate()
        for p in (ap, plant):
            try:
                p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@contextlib.contextmanager
def companion_mavsdk(port: int) -> Iterator[Any]:
    """MAVSDK as a companion computer on the autopilot's offboard port: its first autopilot."""
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    try:
        m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = m.first_autopilot(WAIT_S)
        assert system is not None, "MAVSDK found no autopilot (HEARTBEAT autopilot 12, compid 1)"
        yield system
    finally:
        m.destroy()


def test_mavsdk_usual_order_offboard_first_try(stack: tuple[Path, int]) -> None:
    """MAVSDK's usual order, as its examples do it: set_attitude once, arm, offboard.start().
    Real PX4 accepts it the first time (tests/system/test_real_px4_offboard.py): its OFFBOARD
    rule is only that the last setpoint is younger than COM_OF_LOSS_T (offboardCheck.cpp), and
    MAVSDK's set_attitude sends one at once and then keeps sending at 20 Hz."""
    _tmp, port = stack
    with companion_mavsdk(port) as system:
        action, offboard, tel = Action(system), Offboard(system), Telemetry(system)
        wait_until(lambda: tel.health().is_armable, "health: armable (SYS_STATUS / GPS_RAW_INT)")
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, HOVER_U * 1.12))
        action.arm()
        try:
            offboard.start()  # the first try, no retry: an OffboardError fails the test
        except OffboardError as exc:
            pytest.fail(f"offboard.start() refused after set_attitude + arm: {exc}")
        wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, "OFFBOARD in HEARTBEAT")
        assert tel.armed()
        # and it flies the setpoint (12 % above hover: it climbs)
        wait_until(lambda: tel.position().relative_altitude_m > 0.5, "climb to 0.5 m")
        offboard.stop()  # MAVSDK switches to HOLD
        wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, "HOLD after offboard stop")


def test_mavsdk_offboard_attitude_flight(stack: tuple[Path, int]) -> None:
    tmp, port = stack
    with companion_mavsdk(port) as system:
        action, offboard, tel, param = (
            Action(system),
            Offboard(system),
            Telemetry(system),
            Param(system),
        )
        wait_until(lambda: tel.health().is_armable, "health: armable (SYS_STATUS / GPS_RAW_INT)")
        # PARAM protocol through MAVSDK: faster landing so the test stays short.
        param.set_param_float("MPC_LAND_SPEED", 1.5)
        assert param.get_param_float("MPC_LAND_SPEED") == pytest.approx(1.5)
        action.arm()
        wait_until(tel.armed, "armed in HEARTBEAT base_mode")
        hover = HOVER_U
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover * 1.12))
        # set_attitude sent one setpoint at once: PX4's rule (the last one younger than
        # COM_OF_LOSS_T, offboardCheck.cpp) is met, start() is accepted on the first try.
        offboard.start()
        wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, "OFFBOARD in HEARTBEAT")
        wait_until(lambda: tel.position().relative_altitude_m > 1.5, "climb to 1.5 m")
        roll_sp = 5.0
        offboard.set_attitude(Attitude(roll_sp, 0.0, 0.0, hover))
        t_cmd_wall = time.monotonic()
        wait_until(lambda: time.monotonic() - t_cmd_wall > 3.0, "3 s hold")  # hold window
        offboard.stop()  # MAVSDK switches to HOLD
        wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, "HOLD after offboard stop")
        action.land()
        wait_until(lambda: not tel.in_air(), "landed", 60.0)
        action.disarm()
        wait_until(lambda: not tel.armed(), "disarmed")
    # Attitude truth over the hold: from 1 s after the roll command (transient of the ~9 rad/s
    # attitude loop and of the plant's real-time pacing) to its end.
    recs = [(t, R) for t, R in truth_ned_frd(tmp)]
    ap_modes = [r for r in read_records(tmp / "autopilot.jsonl") if r.get("p") == "autopilot/mode"]
    t_off = next(r["t"] for r in ap_modes if r["s"] == "OFFBOARD")
    t_hold = next(r["t"] for r in ap_modes if r["s"] == "AUTO.LOITER" and r["t"] > t_off)
    R_sp = frames.euler_to_rot(math.radians(roll_sp), 0.0, 0.0)
    # The roll command went out ~3 s of wall (= sim) before the HOLD switch.
    window = [R for t, R in recs if t_hold - 1_800_000 <= t <= t_hold - 100_000]
    assert len(window) > 20
    errs = [angle_deg(R_sp, R) for R in window]
    # Issue 4: the commanded attitude held within 2 deg (truth, roll/pitch/yaw together).
    assert max(errs) < 2.0, f"max attitude error {max(errs):.2f} deg"
