"""A serial link, as a companion computer is wired to a flight controller (issue 13 item 7),
over a pseudo-terminal pair: pyserial (base install) on the slave end, raw bytes on the master
end as the flight controller's UART would give them."""

from __future__ import annotations

import os
import select
import termios
import tty
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.mavlink import Link

pytestmark = pytest.mark.integration


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)  # a UART passes bytes, no line discipline
    name = os.ttyname(slave)
    yield master, name
    os.close(master)
    os.close(slave)


def _read_frames(fd: int, timeout_s: float = 5.0) -> list:
    """The MAVLink messages in what the far end wrote (5 s: a bound on bytes already written
    into the pty, not a delay)."""
    parser = mav.MAVLink(None)
    msgs: list = []
    while not msgs:
        r, _, _ = select.select([fd], [], [], timeout_s)
        if not r:
            break
        for b in os.read(fd, 4096):
            m = parser.parse_char(bytes([b]))
            if m is not None:
                msgs.append(m)
    return msgs


def test_frames_both_ways_over_a_pty(pty_pair: tuple[int, str]) -> None:
    master, name = pty_pair
    link = Link(f"serial:{name}:921600", source_system=1, source_component=191)
    fc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        hb = mav.MAVLink_heartbeat_message(2, 12, 129, 393216, 4, 3).pack(fc)
        imu = mav.MAVLink_highres_imu_message(
            5_000_000, 0.1, 0.2, -9.8, *([0.0] * 10), 0x1FFF, 0
        ).pack(fc)
        # the flight controller's bytes, split mid-frame as a UART read may give them
        blob = hb + imu
        os.write(master, blob[:7])
        os.write(master, blob[7:])
        got: list = []
        for _ in range(50):
            got += link.poll(0.1)
            if len(got) >= 2:
                break
        assert [m.get_type() for m in got] == ["HEARTBEAT", "HIGHRES_IMU"]
        assert got[1].time_usec == 5_000_000 and got[1].zacc == pytest.approx(-9.8)
        # and the companion's setpoint back down the wire
        sp = mav.MAVLink_set_attitude_target_message(1234, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
        link.send(sp)
        msgs = _read_frames(master)
        assert [m.get_type() for m in msgs] == ["SET_ATTITUDE_TARGET"]
        assert msgs[0].time_boot_ms == 1234 and msgs[0].thrust == pytest.approx(0.5)
    finally:
        link.close()
