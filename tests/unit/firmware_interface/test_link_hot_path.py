"""The link codec stays faster than pymavlink's own packer and parser (issue 4; the lockstep
budget is ~200 us per 4 ms tick for all three programs).

Relative, not absolute: both are timed in the same process back to back, so a loaded machine
slows both alike. Best of several repeats removes scheduler noise."""

from __future__ import annotations

import timeit

from firmware_interface.link import Link, mavlink2


def _best(fn: object, number: int = 2000, repeat: int = 5) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number  # type: ignore[arg-type]


def test_encode_and_decode_beat_pymavlink() -> None:
    link = Link("udpout:127.0.0.1:9", source_system=1, source_component=200)
    ref = mavlink2.MAVLink(None, 1, 200)
    ref.robust_parsing = True
    try:
        msg = link.mav.hil_sensor_encode(
            1, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 0.0, 10.0, 20.0, 0x1FFF, 0
        )
        frame = link.encode(msg)
        ours_pack = _best(lambda: link.encode(msg))
        ref_pack = _best(lambda: msg.pack(ref))
        ours_parse = _best(lambda: link.feed(frame))
        ref_parse = _best(lambda: ref.parse_buffer(frame))
    finally:
        link.close()
    print(
        f"\nHIL_SENSOR pack {ours_pack * 1e6:.2f} us (pymavlink {ref_pack * 1e6:.2f}), "
        f"parse {ours_parse * 1e6:.2f} us (pymavlink {ref_parse * 1e6:.2f})"
    )
    # Measured about 2.3x (pack) and 2.7x (parse) faster; 0.8 leaves room for noise while still
    # failing if the hot path falls back to pymavlink's per-frame objects or parse_char.
    assert ours_pack < 0.8 * ref_pack
    assert ours_parse < 0.8 * ref_parse


def test_idle_poll_is_cheap() -> None:
    with Link("udpin:127.0.0.1:0") as link:
        idle = _best(lambda: link.poll(0.0), number=5000)
    print(f"\nidle poll(0) {idle * 1e6:.2f} us")
    # select.poll readiness check ~1 us here; a recv raising BlockingIOError costs ~2.5x that.
    # 20 us is a bound for a badly loaded machine that still catches a blocking call.
    assert idle < 20e-6


def test_companion_datagram_decodes_well_under_pymavlink() -> None:
    """The companion's per-step datagram (five telemetry messages, tools/bench_link.py) through
    Link.feed against pymavlink's parse_buffer."""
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
        assert [x.get_type() for x in link.feed(dgram)] == [x.get_type() for x in msgs]
        ours = _best(lambda: link.feed(dgram), number=500)
        theirs = _best(lambda: ref.parse_buffer(dgram), number=500)
    finally:
        link.close()
    print(f"\ncompanion datagram parse {ours * 1e6:.1f} us (pymavlink {theirs * 1e6:.1f})")
    # Measured about 0.28x (29 vs 103 us; 0.38x before the generated builders). 0.5 leaves
    # room for a loaded machine and fails on a return to pymavlink's per-byte parser or its
    # per-frame objects; the builders themselves are checked without a clock in
    # test_link_codec.py (every class gets the fast builder).
    assert ours < 0.5 * theirs
