"""Link layer over real loopback sockets (issue 4 "Link layer"; PROTOCOLS.md sections 1, 2, 5).

Every transport in two directions, counters, signing between two Links sharing a key, an
unsigned third party, wrong keys and replays. Ports are picked by the OS (port 0)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from firmware_interface.mavlink import Link, LinkError, LinkLostError, mavlink2
from firmware_interface.signing import SigningConfig

pytestmark = pytest.mark.integration

# Wall-clock bound for one message to cross loopback on a loaded 2-core machine; generous
# because the tests wait on the message itself, so a fast machine never waits this long.
WAIT_S = 5.0

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _hil_sensor(mav: mavlink2.MAVLink, t_us: int = 1_000) -> mavlink2.MAVLink_message:
    return mav.hil_sensor_encode(
        t_us,
        0.1,
        -0.2,
        -9.81,
        0.01,
        0.02,
        -0.03,
        0.21,
        0.0,
        0.42,
        1013.25,
        0.0,
        12.0,
        20.0,
        0x1FFF,
        0,
    )


def _attitude_target(mav: mavlink2.MAVLink) -> mavlink2.MAVLink_message:
    return mav.set_attitude_target_encode(1234, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)


def _collect(link: Link, n: int, timeout: float = WAIT_S) -> list[mavlink2.MAVLink_message]:
    """Poll until n messages arrived or the wall-clock budget is spent."""
    out: list[mavlink2.MAVLink_message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        out.extend(link.poll(remaining))
    return out


def test_udp_in_out_both_directions_and_counters() -> None:
    with Link("udpin:127.0.0.1:0", source_system=1, source_component=200, name="plant") as srv:
        port = srv.local_address[1]
        assert port != 0
        assert not srv.connected
        with Link(f"udpout:127.0.0.1:{port}", source_component=1) as cli:
            cli.send(_hil_sensor(cli.mav, 42))
            (msg,) = _collect(srv, 1)
            assert msg.get_type() == "HIL_SENSOR"
            assert msg.time_usec == 42
            assert msg.get_srcComponent() == 1
            assert srv.connected  # udpin: after the first valid datagram
            # udpin replies go to the last sender
            srv.send(srv.mav.heartbeat_encode(2, 12, 1, 0, 4))
            (hb,) = _collect(cli, 1)
            assert hb.get_type() == "HEARTBEAT" and hb.get_srcComponent() == 200
            cli.send_many([_hil_sensor(cli.mav, t) for t in (1, 2, 3)])
            got = _collect(srv, 3)
            assert [m.time_usec for m in got] == [1, 2, 3]
            assert srv.counters.received == 4
            assert srv.counters.dropped == 0
            assert cli.counters.sent == 4
            assert srv.counters.bytes_in == cli.counters.bytes_out


def test_hil_sensor_extension_id_goes_on_the_wire() -> None:
    """HIL_SENSOR.id is a MAVLink 2 extension field (PROTOCOLS.md section 1): a nonzero id must
    survive the trip, which it only does in MAVLink 2 framing."""
    with Link("udpin:127.0.0.1:0") as srv, Link(f"udpout:127.0.0.1:{srv.local_address[1]}") as cli:
        m = _hil_sensor(cli.mav)
        m.id = 3
        frame = cli.encode(m)
        assert frame[0] == 0xFD
        cli.send_bytes(frame)
        (got,) = _collect(srv, 1)
        assert got.id == 3


def test_tcp_client_server_stream() -> None:
    with Link("tcpin:127.0.0.1:0", source_component=200) as srv:
        port = srv.local_address[1]
        with Link(f"tcp:127.0.0.1:{port}", connect_timeout=WAIT_S) as cli:
            assert srv.wait_connected(WAIT_S)
            assert cli.connected
            # 50 messages in one write: the stream splits them arbitrarily, all must arrive
            cli.send_many([_hil_sensor(cli.mav, t) for t in range(50)])
            got = _collect(srv, 50)
            assert [m.time_usec for m in got] == list(range(50))
            srv.send(srv.mav.hil_actuator_controls_encode(7, [0.25] * 16, 129, 1))
            (ac,) = _collect(cli, 1)
            assert ac.controls[3] == pytest.approx(0.25) and ac.flags == 1
        # peer closed: the next poll raises the typed error
        with pytest.raises(LinkLostError):
            _collect(srv, 1, timeout=WAIT_S)


def test_tcp_client_retries_until_server_listens() -> None:
    """PX4 connects to the simulator and retries until it listens (PROTOCOLS.md section 1)."""
    probe = Link("tcpin:127.0.0.1:0")
    port = probe.local_address[1]
    probe.close()  # the port is free now; a server appears there a little later
    result: dict[str, Link] = {}

    def connect() -> None:
        result["cli"] = Link(f"tcp:127.0.0.1:{port}", connect_timeout=WAIT_S)

    th = threading.Thread(target=connect)
    th.start()
    srv = Link(f"tcpin:127.0.0.1:{port}")
    try:
        assert srv.wait_connected(WAIT_S)
        th.join(WAIT_S)
        assert "cli" in result
        result["cli"].send(result["cli"].mav.heartbeat_encode(2, 12, 1, 0, 4))
        assert [m.get_type() for m in _collect(srv, 1)] == ["HEARTBEAT"]
    finally:
        srv.close()
        if "cli" in result:
            result["cli"].close()


def test_tcp_connect_gives_up_with_clear_error() -> None:
    probe = Link("tcpin:127.0.0.1:0")
    port = probe.local_address[1]
    probe.close()
    with pytest.raises(LinkError, match="could not connect within"):
        Link(f"tcp:127.0.0.1:{port}", connect_timeout=0.2)


def test_signed_links_exchange_and_unsigned_third_party_rejected() -> None:
    """PROTOCOLS.md section 5 / issue 4: with a key, unsigned SET_ATTITUDE_TARGET from another
    sender is rejected and counted, unsigned HEARTBEAT passes, signed traffic flows."""
    with Link("udpin:127.0.0.1:0", signing=SigningConfig(KEY, link_id=1), name="autopilot") as ap:
        url = f"udpout:127.0.0.1:{ap.local_address[1]}"
        with (
            Link(url, source_system=255, signing=SigningConfig(KEY, link_id=2)) as comp,
            Link(url, source_system=254) as intruder,
        ):
            comp.send(_attitude_target(comp.mav))
            (sp,) = _collect(ap, 1)
            assert sp.get_type() == "SET_ATTITUDE_TARGET" and sp.get_signed()
            ap.send(ap.mav.heartbeat_encode(2, 12, 1, 0, 4))  # to the last sender: comp
            (hb,) = _collect(comp, 1)
            assert hb.get_signed()

            intruder.send(_attitude_target(intruder.mav))
            intruder.send(intruder.mav.heartbeat_encode(6, 8, 0, 0, 4))
            got = _collect(ap, 1)
            assert [m.get_type() for m in got] == ["HEARTBEAT"]
            assert got[0].get_srcSystem() == 254 and not got[0].get_signed()
            assert ap.counters.unsigned_rejected == 1
            assert ap.counters.bad_signature == 0


def test_wrong_key_and_replay_are_rejected() -> None:
    with Link("udpin:127.0.0.1:0", signing=SigningConfig(KEY)) as ap:
        url = f"udpout:127.0.0.1:{ap.local_address[1]}"
        with (
            Link(url, source_system=200, signing=SigningConfig(OTHER_KEY)) as wrong,
            Link(url, source_system=201, signing=SigningConfig(KEY)) as good,
        ):
            wrong.send(_attitude_target(wrong.mav))
            frame = good.encode(_attitude_target(good.mav))
            good.send_bytes(frame)
            got = _collect(ap, 1)
            assert [m.get_srcSystem() for m in got] == [201]
            assert ap.counters.bad_signature == 1
            # the same signed frame again: its timestamp is not newer than the last one seen
            good.send_bytes(frame)
            good.send(good.mav.heartbeat_encode(6, 8, 0, 0, 4))  # marker that both arrived
            got = _collect(ap, 1)
            assert [m.get_type() for m in got] == ["HEARTBEAT"]
            assert ap.counters.bad_signature == 2
            assert ap.counters.received == 2


def test_flood_of_bad_datagrams_is_counted_and_changes_nothing() -> None:
    """Issue 4 "Bad input": 10,000 random datagrams plus truncated and CRC-corrupted frames
    sent to a udpin link while a real sender streams: every real message arrives, every bad one
    is counted, replies still go to the real sender, nothing raises."""
    rng = np.random.default_rng(2024)
    with (
        Link("udpin:127.0.0.1:0", name="offboard") as srv,
        Link(f"udpout:127.0.0.1:{srv.local_address[1]}", source_system=255) as legit,
    ):
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dest = srv.local_address
        good = legit.encode(_attitude_target(legit.mav))
        n_random = n_trunc = n_crc = 0
        got: list[mavlink2.MAVLink_message] = []
        try:
            for batch in range(100):
                for _ in range(100):  # random bytes, 1..300 long
                    junk.sendto(rng.bytes(int(rng.integers(1, 301))), dest)
                    n_random += 1
                for _ in range(10):  # a real frame cut short
                    junk.sendto(good[: int(rng.integers(1, len(good)))], dest)
                    n_trunc += 1
                for _ in range(10):  # a real frame with one payload byte changed
                    bad = bytearray(good)
                    k = int(rng.integers(10, len(good) - 2))
                    bad[k] ^= int(rng.integers(1, 256))
                    junk.sendto(bytes(bad), dest)
                    n_crc += 1
                legit.send(_hil_sensor(legit.mav, batch))
                # the real message is sent last: when it is out, the batch has been parsed
                got += _collect(srv, 1)
        finally:
            junk.close()
        assert [m.time_usec for m in got] == list(range(100))
        c = srv.counters
        assert c.received == 100 and c.dropped == 0
        assert c.bad_crc >= n_crc
        # every truncated frame, and every random datagram, is at least one counted failure
        assert c.malformed + c.bad_crc + c.unknown_id >= n_random + n_trunc + n_crc
        # replies still go to the real sender, not to the flood's source port
        assert srv.peer_address[1] == legit.local_address[1]
        srv.send(srv.mav.heartbeat_encode(2, 12, 1, 0, 4))
        assert [m.get_type() for m in _collect(legit, 1)] == ["HEARTBEAT"]
