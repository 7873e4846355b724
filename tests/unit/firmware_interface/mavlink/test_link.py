"""Link layer pieces without the network: URLs, counters, Dispatcher, HeartbeatMonitor, signing
rules on the decoder, serial transport over a pseudo-terminal (issue 4 "Link layer")."""

from __future__ import annotations

import os
import sys
import types
from typing import Any

import pytest

from firmware_interface.mavlink import (
    Dispatcher,
    HeartbeatMonitor,
    Link,
    LinkConfigError,
    LinkCounters,
    LinkError,
    parse_url,
)
from firmware_interface.signing import SigningConfig

KEY = bytes(range(32))


# -- URLs --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
        ("udpin::14540", "udpin", "0.0.0.0", 14540),
        ("udp://:14540", "udpin", "0.0.0.0", 14540),  # MAVSDK style listens
        ("udpout:127.0.0.1:14550", "udpout", "127.0.0.1", 14550),
        ("tcp:localhost:4560", "tcp", "localhost", 4560),
        ("tcpin:0.0.0.0:0", "tcpin", "0.0.0.0", 0),
        ("serial:/dev/ttyAMA0:921600", "serial", "/dev/ttyAMA0", 921600),
        ("serial:COM3:57600", "serial", "COM3", 57600),
        ("udpin:[::1]:14540", "udpin", "::1", 14540),
    ],
)
def test_parse_url(url: str, kind: str, host: str, port: int) -> None:
    u = parse_url(url)
    assert (u.kind, u.host, u.port) == (kind, host, port)


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("udp-in:1.2.3.4:5", "expected udpin"),
        ("14540", "expected udpin"),
        ("udpin:1.2.3.4", "missing ':PORT'"),
        ("udpin:1.2.3.4:port", "not a number"),
        ("udpin:1.2.3.4:70000", "out of 0..65535"),
        ("udpout:127.0.0.1:0", "cannot send to port 0"),
        ("serial::57600", "missing serial device"),
        ("serial:/dev/ttyS0:0", "baud rate"),
    ],
)
def test_bad_urls_are_typed_errors(url: str, why: str) -> None:
    with pytest.raises(LinkConfigError, match=why):
        parse_url(url)


def test_port_in_use_is_a_link_error() -> None:
    with Link("udpin:127.0.0.1:0") as a, pytest.raises(LinkError, match="cannot open UDP"):
        Link(f"udpin:127.0.0.1:{a.local_address[1]}")
    with Link("tcpin:127.0.0.1:0") as a, pytest.raises(LinkError, match="cannot listen"):
        Link(f"tcpin:127.0.0.1:{a.local_address[1]}")


def test_bad_source_ids() -> None:
    with pytest.raises(LinkConfigError):
        Link("udpin:127.0.0.1:0", source_system=256)


def test_counters_as_dict() -> None:
    c = LinkCounters(received=3, bad_crc=1)
    d = c.as_dict()
    for name in ("received", "sent", "bad_crc", "unknown_id", "unsigned_rejected",
                 "bad_signature", "malformed", "dropped", "bytes_in", "bytes_out"):  # fmt: skip
        assert isinstance(d[name], int)
    assert d["received"] == 3 and d["bad_crc"] == 1


def test_udpin_send_before_peer_is_counted_not_raised() -> None:
    with Link("udpin:127.0.0.1:0") as a:
        a.send(a.mav.heartbeat_encode(2, 12, 1, 0, 4))
        assert a.counters.send_failed == 1 and a.counters.bytes_out == 0
        assert a.poll(0.0) == []


# -- Dispatcher ----------------------------------------------------------------------------


def test_dispatcher_every_message_to_its_handler() -> None:
    tx = Link("udpout:127.0.0.1:9")
    try:
        frames = [
            tx.encode(tx.mav.heartbeat_encode(2, 12, 1, 0, 4)),
            tx.encode(tx.mav.hil_sensor_encode(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
            tx.encode(tx.mav.heartbeat_encode(2, 12, 1, 0, 4)),
            tx.encode(tx.mav.timesync_encode(1, 2)),
        ]
        msgs = tx.feed(b"".join(frames))
    finally:
        tx.close()
    d = Dispatcher()
    seen: list[str] = []
    d.on("HEARTBEAT", lambda m: seen.append("hb"))
    d.on("hil_sensor", lambda m: seen.append(f"sensor {m.time_usec}"))
    d.dispatch(msgs)
    assert seen == ["hb", "sensor 1", "hb"]  # in arrival order, none skipped
    assert d.handled == 3
    assert d.unhandled == {"TIMESYNC": 1}


def test_dispatcher_refuses_unknown_type_and_double_registration() -> None:
    d = Dispatcher()
    with pytest.raises(LinkConfigError, match="not a MAVLink"):
        d.on("HEARTBEET", print)
    d.on("HEARTBEAT", print)
    with pytest.raises(LinkConfigError, match="already"):
        d.on("HEARTBEAT", print)
    d.on("HEARTBEAT", repr, replace=True)
    assert d.handler("HEARTBEAT") is repr


# -- HeartbeatMonitor ----------------------------------------------------------------------


def test_heartbeat_monitor_on_sim_time() -> None:
    mon = HeartbeatMonitor(timeout_us=3_000_000)  # MAVSDK's 3 s (PROTOCOLS.md section 2)
    assert not mon.seen and not mon.lost(10**9) and not mon.alive(0)
    mon.feed(1_000_000)
    assert mon.alive(4_000_000) and not mon.lost(4_000_000)  # exactly the timeout: not yet
    assert mon.lost(4_000_001)
    mon.feed(500_000)  # a stale (reordered) stamp does not move the last time back
    assert mon.last_us == 1_000_000
    mon.feed(4_000_001)
    assert not mon.lost(4_000_001)
    with pytest.raises(LinkConfigError):
        HeartbeatMonitor(0)


# -- signing on the decoder ----------------------------------------------------------------


def _signed_pair(**rx_kwargs: Any) -> tuple[Link, Link]:
    tx = Link("udpout:127.0.0.1:9", source_system=5, signing=SigningConfig(KEY, link_id=2))
    rx = Link("udpout:127.0.0.1:9", signing=SigningConfig(KEY, **rx_kwargs))
    return tx, rx


def _att(link: Link) -> bytes:
    return link.encode(
        link.mav.set_attitude_target_encode(1, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    )


def test_signed_frame_layout() -> None:
    """PROTOCOLS.md section 5: incompat flag 0x01, 13 bytes appended: link_id, 48-bit timestamp
    in 10 us units since 2015, 48-bit signature."""
    tx, rx = _signed_pair()
    try:
        frame = _att(tx)
        assert frame[2] == 0x01
        assert len(frame) == 12 + frame[1] + 13
        assert frame[-13] == 2
        ts = int.from_bytes(frame[-12:-6], "little")
        # a timestamp after 2025-01-01 (10 years of 10 us ticks) and before 2100
        assert 10 * 365 * 86400 * 100_000 < ts < 85 * 365 * 86400 * 100_000
        (m,) = rx.feed(frame)
        assert m.get_signed() and m.get_link_id() == 2
        t2 = int.from_bytes(_att(tx)[-12:-6], "little")
        assert t2 > ts  # strictly increasing per frame
    finally:
        tx.close()
        rx.close()


def test_replay_and_forgery_do_not_poison_the_stream() -> None:
    tx, rx = _signed_pair()
    try:
        old = _att(tx)
        new = _att(tx)
        assert len(rx.feed(new)) == 1
        assert rx.feed(old) == []  # older timestamp than the last one seen: replay
        assert rx.counters.bad_signature == 1
        # A forged frame with a huge timestamp and a wrong signature must not advance the
        # stream's timestamp (pymavlink's own check does, before verifying).
        forged = bytearray(_att(tx))
        forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")
        assert rx.feed(bytes(forged)) == []
        assert rx.counters.bad_signature == 2
        assert len(rx.feed(_att(tx))) == 1  # the genuine stream goes on
    finally:
        tx.close()
        rx.close()


def test_new_stream_more_than_a_minute_behind_is_rejected() -> None:
    tx, rx = _signed_pair()
    try:
        # Move the sender's clock 61 s into the past (6.1e6 ticks of 10 us).
        tx.mav.signing.timestamp = 0
        tx._sign_clock._base -= 6_100_000  # type: ignore[union-attr]
        assert rx.feed(_att(tx)) == []
        assert rx.counters.bad_signature == 1
        tx._sign_clock._base += 6_100_000 - 5_900_000  # type: ignore[union-attr]  # 59 s behind
        tx.mav.signing.timestamp = 0
        tx.mav.srcSystem = 6  # a new stream: (link_id, sysid, compid)
        assert len(rx.feed(_att(tx))) == 1
    finally:
        tx.close()
        rx.close()


def test_accept_unsigned_list_is_configurable() -> None:
    plain = Link("udpout:127.0.0.1:9")
    rx = Link("udpout:127.0.0.1:9", signing=SigningConfig(KEY, accept_unsigned=("TIMESYNC",)))
    try:
        assert rx.feed(plain.encode(plain.mav.heartbeat_encode(2, 12, 1, 0, 4))) == []
        assert len(rx.feed(plain.encode(plain.mav.timesync_encode(1, 2)))) == 1
        assert rx.counters.unsigned_rejected == 1
        with pytest.raises(LinkConfigError, match="unknown message types"):
            Link("udpout:127.0.0.1:9", signing=SigningConfig(KEY, accept_unsigned=("NOPE",)))
    finally:
        plain.close()
        rx.close()


def test_sign_outgoing_false_checks_but_does_not_sign() -> None:
    tx = Link("udpout:127.0.0.1:9", signing=SigningConfig(KEY, sign_outgoing=False))
    try:
        assert tx.encode(tx.mav.heartbeat_encode(2, 12, 1, 0, 4))[2] == 0
    finally:
        tx.close()


# -- serial over a pseudo-terminal ---------------------------------------------------------


def _fake_pyserial() -> types.ModuleType:
    """A minimal stand-in for pyserial (not a dependency) on a POSIX tty, enough to run the
    link's serial transport for real over a pty."""
    import fcntl
    import termios

    mod = types.ModuleType("serial")

    class SerialException(OSError):
        pass

    class Serial:
        def __init__(self, port: str, baudrate: int, timeout: float, write_timeout: float):
            self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            self.baudrate = baudrate

        @property
        def in_waiting(self) -> int:
            buf = fcntl.ioctl(self.fd, termios.FIONREAD, b"\0\0\0\0")
            return int.from_bytes(buf, sys.byteorder)

        def read(self, n: int) -> bytes:
            try:
                return os.read(self.fd, n)
            except BlockingIOError:
                return b""

        def write(self, data: bytes) -> int:
            return os.write(self.fd, data)

        def fileno(self) -> int:
            return self.fd

        def close(self) -> None:
            os.close(self.fd)

    mod.Serial = Serial  # type: ignore[attr-defined]
    mod.SerialException = SerialException  # type: ignore[attr-defined]
    return mod


@pytest.mark.skipif(sys.platform == "win32", reason="needs a POSIX pseudo-terminal")
def test_serial_link_over_pty(monkeypatch: pytest.MonkeyPatch) -> None:
    import pty
    import select
    import tty

    master, slave = pty.openpty()
    tty.setraw(slave)  # no echo, no newline translation: a byte pipe like a UART
    monkeypatch.setitem(sys.modules, "serial", _fake_pyserial())
    link = Link(f"serial:{os.ttyname(slave)}:921600", source_system=1, source_component=1)
    peer = Link("udpout:127.0.0.1:9", source_system=42)
    try:
        # peer -> link: two frames in one write, split across reads as a UART would
        data = peer.encode(peer.mav.heartbeat_encode(2, 12, 1, 0, 4)) + peer.encode(
            peer.mav.timesync_encode(5, 6)
        )
        os.write(master, data)
        got: list[Any] = []
        for _ in range(50):
            got += link.poll(1.0)
            if len(got) == 2:
                break
        assert [m.get_type() for m in got] == ["HEARTBEAT", "TIMESYNC"]
        # link -> peer
        link.send_many([link.mav.heartbeat_encode(2, 12, 1, 0, 4)] * 3)
        out = b""
        while len(out) < 3 * 21:
            r, _, _ = select.select([master], [], [], 5.0)
            assert r, "no bytes from the serial link"
            out += os.read(master, 1024)
        assert [m.get_type() for m in peer.feed(out, datagram=False)] == ["HEARTBEAT"] * 3
    finally:
        link.close()
        peer.close()
        os.close(master)
        os.close(slave)


def test_serial_without_pyserial_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial -> ImportError
    with pytest.raises(LinkError, match="pip install pyserial"):
        Link("serial:/dev/ttyUSB0:57600")


def test_dispatcher_counts_a_raising_handler_as_handled() -> None:
    """`handled` is added once per dispatch call; a handler that raises still counted."""
    tx = Link("udpout:127.0.0.1:9")
    try:
        msgs = tx.feed(b"".join(tx.encode(tx.mav.heartbeat_encode(2, 12, 1, 0, 4)) for _ in "ab"))
    finally:
        tx.close()
    d = Dispatcher()

    def boom(_m: object) -> None:
        raise RuntimeError("handler failed")

    d.on("HEARTBEAT", boom)
    with pytest.raises(RuntimeError, match="handler failed"):
        d.dispatch(msgs)
    assert d.handled == 1  # the first heartbeat reached its handler, the second never did


def test_udp_poll_waits_its_timeout_and_wakes_on_a_datagram(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """UDP waits go through the registered poller in milliseconds: an empty wait asks it for
    its whole timeout, once (neither returns at once nor blocks without limit), a datagram
    already queued is returned by a waiting poll, and a negative remaining time means no wait.

    The link's clock is frozen for the empty wait, so the wait it asks for is exactly the
    timeout whatever the machine's speed; the poller itself really waits those 50 ms."""
    import threading

    from firmware_interface.mavlink import link as link_mod

    rx = Link("udpin:127.0.0.1:0")
    tx = Link(f"udpout:127.0.0.1:{rx.local_address[1]}", source_system=3)
    real_ready = rx._t._ready  # type: ignore[attr-defined]
    waits: list[float | None] = []

    def ready(ms: float | None) -> Any:
        waits.append(ms)
        return real_ready(ms)

    try:
        with monkeypatch.context() as mp:
            mp.setattr(link_mod, "time", types.SimpleNamespace(monotonic=lambda: 100.0))
            mp.setattr(rx._t, "_ready", ready)
            assert rx.poll(0.05) == []
        # one non-blocking check of what is queued, then one wait of the whole 50 ms
        assert waits == [0, pytest.approx(50.0)]
        assert rx._t.wait_readable(-1.0) is False  # clamped to 0: returns at once
        sent = threading.Event()

        def send() -> None:
            tx.send(tx.mav.heartbeat_encode(2, 12, 1, 0, 4))
            sent.set()

        threading.Thread(target=send).start()
        got = rx.poll(5.0)
        assert sent.wait(5.0)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].get_srcSystem() == 3
    finally:
        tx.close()
        rx.close()
