"""The link codec's hot paths never fall back to pymavlink's packer, parser or per-frame objects
(issue 4; the lockstep budget is ~200 us per 4 ms tick for all three programs).

What made them fast, checked as facts that do not depend on the machine's speed: once a
message class has been used (its first use builds its plans and checks them against pymavlink's
constructor, once per process), encode and feed run with pymavlink's pack, parse, header and
message constructors made to raise and still give the bytes and the messages pymavlink gives;
an idle ``poll(0)`` is one non-blocking readiness check
and no ``recvfrom``. The speed itself (microseconds, ours against pymavlink) is measured by
``tools/bench_link.py`` (``encode`` / ``parse`` rows, ``parse companion datagram``), not here.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import pytest

from firmware_interface.mavlink import Link, mavlink2


def _boom(*_a: object, **_k: object) -> None:
    raise AssertionError("the link fell back to pymavlink's own codec")


def _forbid_pymavlink_codec(mp: pytest.MonkeyPatch, classes: Iterable[type] = ()) -> None:
    """pymavlink's packer, parser and per-frame header object raise; so do the constructors of
    `classes` (the link's builders make decoded messages without them)."""
    mp.setattr(mavlink2.MAVLink_message, "pack", _boom)
    mp.setattr(mavlink2.MAVLink_header, "__init__", _boom)
    for name in ("parse_char", "parse_buffer", "decode"):
        mp.setattr(mavlink2.MAVLink, name, _boom)
    for cls in classes:
        mp.setattr(cls, "__init__", _boom)


def _fields(msgs: Iterable[Any]) -> list[dict[str, Any]]:
    return [m.to_dict() for m in msgs]


def test_encode_and_decode_do_not_fall_back_to_pymavlink(monkeypatch: pytest.MonkeyPatch) -> None:
    link = Link("udpout:127.0.0.1:9", source_system=1, source_component=200)
    ref = mavlink2.MAVLink(None, 1, 200)
    ref.robust_parsing = True
    try:
        msg = link.mav.hil_sensor_encode(
            1, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 20.0, 0x1FFF, 0
        )
        link.feed(link.encode(msg))  # warm-up: a class's first use builds and checks its plans
        ref.seq = link.mav.seq
        want_frame = msg.pack(ref)
        want = _fields(ref.parse_buffer(want_frame) or [])
        with monkeypatch.context() as mp:
            _forbid_pymavlink_codec(mp, [type(msg)])
            frame = link.encode(msg)
            got = link.feed(frame)
    finally:
        link.close()
    assert frame == want_frame
    assert _fields(got) == want and [m.get_type() for m in got] == ["HIL_SENSOR"]


def test_idle_poll_is_one_readiness_check_and_no_recv() -> None:
    """An idle ``poll(0)`` asks the registered poller once, without waiting, and never calls
    ``recvfrom`` (a recv that raises BlockingIOError on an empty socket is the slow way); a
    datagram that has arrived is read by one ``recvfrom``."""
    rx = Link("udpin:127.0.0.1:0")
    tx = Link(f"udpout:127.0.0.1:{rx.local_address[1]}", source_system=3)
    t = rx._t
    real_sock, real_ready = t.sock, t._ready  # type: ignore[attr-defined]
    waits: list[float | None] = []
    recvs = [0]

    def ready(ms: float | None) -> Any:
        waits.append(ms)
        return real_ready(ms)

    class CountingSocket:
        def __getattr__(self, name: str) -> Any:
            return getattr(real_sock, name)

        def recvfrom(self, n: int) -> Any:
            recvs[0] += 1
            return real_sock.recvfrom(n)

    t._ready, t.sock = ready, CountingSocket()  # type: ignore[attr-defined]
    try:
        for _ in range(1000):
            assert rx.poll(0.0) == []
        assert (len(waits), set(waits), recvs[0]) == (1000, {0}, 0)
        tx.send(tx.mav.heartbeat_encode(2, 12, 1, 0, 4))
        assert real_ready(5000.0)  # deadline for the loopback datagram, not a speed bound
        got = rx.poll(0.0)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and recvs[0] == 1
    finally:
        t._ready, t.sock = real_ready, real_sock  # type: ignore[attr-defined]
        tx.close()
        rx.close()


def test_companion_datagram_decodes_without_pymavlink(monkeypatch: pytest.MonkeyPatch) -> None:
    """The companion's per-step datagram (five telemetry messages, tools/bench_link.py) through
    Link.feed with pymavlink's parser and the five constructors made to raise: the messages
    pymavlink's parse_buffer gives, built by the link's own builders."""
    m = mavlink2
    msgs = [
        m.MAVLink_attitude_quaternion_message(1234, 0.99, 0.01, -0.02, 0.1, 0.001, 0.002, 0.003),
        m.MAVLink_local_position_ned_message(1234, 0.1, -0.2, -1.0, 0.01, 0.02, -0.03),
        m.MAVLink_actuator_output_status_message(1234567, 4, [0.55] * 4 + [0.0] * 28),
        m.MAVLink_named_value_float_message(1234, b"ARM_JOINT", 0.25),
        m.MAVLink_highres_imu_message(
            1234567, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013.0, 0, 0, 20.0, 0x3F
        ),
    ]
    link = Link("udpout:127.0.0.1:9")
    ref = mavlink2.MAVLink(None, 1, 1)
    ref.robust_parsing = True
    try:
        dgram = b"".join(link.encode(x) for x in msgs)
        want = _fields(ref.parse_buffer(dgram) or [])
        link.feed(dgram)  # warm-up: a class's first decode builds and checks its plan, once
        with monkeypatch.context() as mp:
            _forbid_pymavlink_codec(mp, [type(x) for x in msgs])
            got = link.feed(dgram)
    finally:
        link.close()
    assert len(want) == len(msgs)
    assert _fields(got) == want
    assert [x.get_type() for x in got] == [x.get_type() for x in msgs]
    assert link.counters.malformed == 0 and link.counters.bad_crc == 0
