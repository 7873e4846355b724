"""PX4 simulator-protocol codec (firmware_interface.px4_sim) against pymavlink, byte for byte.

PROTOCOLS.md section 1: the link must speak MAVLink 2 (HIL_SENSOR.id is an extension field),
so every frame here is compared with pymavlink's MAVLink 2 encoder for the same sequence
number and sender.
"""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from firmware_interface import px4_sim
from firmware_interface.mavlink.crc import crc16
from firmware_interface.px4_sim import (
    FrameParser,
    MavlinkPacker,
    SensorFields,
    decode,
    decode_hil_actuator_controls,
    decode_hil_sensor,
)


def _pm(seq: int, sysid: int = 1, compid: int = 200) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    return m


def test_fields_updated_groups_match_protocol() -> None:
    # PROTOCOLS.md section 1: accel 0b111, gyro 0b111000, mag 0b111000000, baro 0x1A00,
    # diff-press bit 10, everything 0x1FFF.
    assert SensorFields.ACCEL == 0b111
    assert SensorFields.GYRO == 0b111000
    assert SensorFields.MAG == 0b111000000
    assert SensorFields.BARO == 0x1A00
    assert SensorFields.DIFF_PRESS == 1 << 10
    assert SensorFields.ALL == 0x1FFF
    assert (
        SensorFields.ACCEL | SensorFields.GYRO | SensorFields.MAG | SensorFields.BARO
    ) | SensorFields.DIFF_PRESS == SensorFields.ALL


def test_the_codec_crc_is_pymavlinks_x25() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 9, 60, 280):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16(data) == mav.x25crc(data).crc
        ref = mav.x25crc()
        ref.crc = 0x1234
        ref.accumulate(data)
        assert crc16(data, 0x1234) == ref.crc
    # the CRC-16/MCRF4XX check value of "123456789"
    assert crc16(b"123456789") == 0x6F91


finite = st.floats(-1e4, 1e4, allow_nan=False, width=32)


@settings(max_examples=50, deadline=None)
@given(
    t=st.integers(0, 2**63),
    v=st.lists(finite, min_size=13, max_size=13),
    fields=st.integers(0, 0x1FFF),
    seq=st.integers(0, 255),
)
def test_hil_sensor_bytes_identical_to_pymavlink(
    t: int, v: list[float], fields: int, seq: int
) -> None:
    p = MavlinkPacker(1, 200)
    p.seq = seq
    ours = p.hil_sensor(
        t,
        (v[0], v[1], v[2]),
        (v[3], v[4], v[5]),
        (v[6], v[7], v[8]),
        v[9],
        v[10],
        v[11],
        v[12],
        fields,
        0,
    )
    ref = _pm(seq).hil_sensor_encode(t, *v, fields, 0).pack(_pm(seq))
    assert ours == ref
    frames = FrameParser().feed(ours)
    s = decode_hil_sensor(frames[0].payload)
    assert s.time_usec == t and s.fields_updated == fields and s.sensor_id == 0
    np.testing.assert_array_equal(
        s.acc_frd, np.array(v[0:3], dtype=np.float32)
    )  # float32 on the wire


def test_hil_gps_state_quaternion_named_value_bytes() -> None:
    p = MavlinkPacker(1, 200)
    ours = p.hil_gps(
        123456, 473977420, 85455940, 488000, (10, -20, 30), 100, 100, 22, 29656, 3, 10, 0, 0
    )
    m = _pm(0)
    ref = m.hil_gps_encode(
        123456, 3, 473977420, 85455940, 488000, 100, 100, 22, 10, -20, 30, 29656, 10, 0, 0
    ).pack(m)
    assert ours == ref
    ours = p.hil_state_quaternion(
        5, (1.0, 0.0, 0.1, 0.0), (0.1, 0.2, 0.3), 1, 2, 3, (4, 5, 6), (7, 8, -1000)
    )
    m = _pm(1)
    ref = m.hil_state_quaternion_encode(
        5, [1.0, 0.0, 0.1, 0.0], 0.1, 0.2, 0.3, 1, 2, 3, 4, 5, 6, 0, 0, 7, 8, -1000
    ).pack(m)
    assert ours == ref
    ours = p.named_value_float(1234, b"ARM_JOINT", -0.5)
    m = _pm(2)
    assert ours == m.named_value_float_encode(1234, b"ARM_JOINT", -0.5).pack(m)
    ours = p.command_ack(511, 0, 1, 1)
    m = _pm(3)
    assert ours == m.command_ack_encode(511, 0, 0, 0, 1, 1).pack(m)


def test_actuator_controls_round_trip_through_pymavlink() -> None:
    ctl = [0.1 * i for i in range(16)]
    p = MavlinkPacker(1, 1)
    ours = p.hil_actuator_controls(4000, ctl, 129, 1)
    m = _pm(0, 1, 1)
    assert ours == m.hil_actuator_controls_encode(4000, ctl, 129, 1).pack(m)
    a = decode_hil_actuator_controls(FrameParser().feed(ours)[0].payload)
    assert a.time_usec == 4000 and a.mode == 129 and a.flags == 1 and a.armed and a.lockstep
    np.testing.assert_allclose(a.controls, ctl, atol=1e-7)  # float32 rounding


def test_parser_survives_garbage_bad_crc_and_split_frames() -> None:
    p = MavlinkPacker(1, 1)
    good = [p.hil_actuator_controls(t, [0.0] * 16, 0, 1) for t in (1, 2, 3)]
    corrupt = bytearray(good[1])
    corrupt[20] ^= 0xFF
    stream = b"\x00junk\xfd\x01" + good[0] + bytes(corrupt) + b"\xfe\xfd" + good[2]
    parser = FrameParser()
    frames = []
    for k in range(0, len(stream), 7):  # arbitrary TCP segmentation
        frames += parser.feed(stream[k : k + 7])
    times = [decode_hil_actuator_controls(f.payload).time_usec for f in frames]
    assert times == [1, 3]
    assert parser.bad_crc >= 1 and parser.garbage_bytes > 0


def test_pymavlink_frames_and_mavlink1_and_signed_are_parsed() -> None:
    m = _pm(0, 255, 190)
    raw = m.command_long_encode(1, 200, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(m)
    m1 = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    m1.WIRE_PROTOCOL_VERSION = "1.0"
    raw1 = m1.heartbeat_encode(6, 8, 0, 0, 0, 3).pack(m1, force_mavlink1=True)
    ms = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    ms.signing.secret_key = bytes(32)
    ms.signing.sign_outgoing = True
    ms.signing.link_id = 0
    ms.signing.timestamp = 1
    raws = ms.heartbeat_encode(6, 8, 0, 0, 0, 3).pack(ms)
    frames = FrameParser().feed(raw + raw1 + raws)
    assert [f.msgid for f in frames] == [76, 0, 0]
    msg = decode(frames[0])
    assert msg.name == "COMMAND_LONG" and msg.fields["command"] == 511
    assert msg.fields["param1"] == 115.0 and msg.fields["param2"] == 5000.0
    assert decode(frames[1]).fields["type"] == 6


def test_generic_pack_matches_pymavlink_for_odometry() -> None:
    p = MavlinkPacker(1, 200)
    cov = [float("nan")] + [0.0] * 20
    ours = p.pack(
        "ODOMETRY",
        time_usec=9,
        frame_id=1,
        child_frame_id=12,
        x=1.0,
        y=2.0,
        z=-3.0,
        q=[1.0, 0.0, 0.0, 0.0],
        vx=0.1,
        vy=0.2,
        vz=0.3,
        rollspeed=0.0,
        pitchspeed=0.0,
        yawspeed=0.0,
        pose_covariance=cov,
        velocity_covariance=cov,
        reset_counter=0,
        estimator_type=6,
        quality=100,
    )
    m = _pm(0)
    ref = m.odometry_encode(
        9, 1, 12, 1.0, 2.0, -3.0, [1.0, 0, 0, 0], 0.1, 0.2, 0.3, 0, 0, 0, cov, cov, 0, 6, 100
    ).pack(m)
    assert ours == ref
    assert struct.unpack("<Q", FrameParser().feed(ours)[0].payload[:8])[0] == 9


@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=400), max_size=8))
def test_parser_frames_do_not_depend_on_segmentation(cuts: list[int]) -> None:
    # feed() reads a whole-frame read without copying it into its buffer (the lockstep case)
    # and buffers only leftovers: any segmentation of one stream gives the same frames.
    p = MavlinkPacker(1, 1)
    frames_in = [p.hil_actuator_controls(t, [0.25] * 16, 129, 1) for t in range(1, 6)]
    stream = frames_in[0] + b"\x00\xfd" + b"".join(frames_in[1:3]) + b"junk" + frames_in[3]
    stream += frames_in[4]
    whole = FrameParser().feed(stream)
    parser = FrameParser()
    parts: list = []
    k = 0
    for c in [*sorted({min(c, len(stream)) for c in cuts}), len(stream)]:
        parts += parser.feed(stream[k:c])
        k = c
    assert parts == whole
    assert [decode_hil_actuator_controls(f.payload).time_usec for f in whole] == [1, 2, 3, 4, 5]


def _stream_pieces() -> list[bytes]:
    """Frames of every kind the parser distinguishes: unsigned MAVLink 2 (truncated or not),
    signed, MAVLink 1, unknown id, bad CRC, a lone magic byte and junk."""
    p = MavlinkPacker(1, 1)
    good = [
        p.hil_actuator_controls(7, [0.25] * 16, 129, 1),
        p.hil_sensor(
            8, (0.1, 0.2, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), 1013.0, 0.0, 1.0, 20.0, 0x1FFF
        ),
        p.named_value_float(9, b"ARM_JOINT", 0.5),
    ]
    ms = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    ms.signing.secret_key = bytes(range(32))
    ms.signing.sign_outgoing = True
    ms.signing.timestamp = 1
    signed = ms.heartbeat_encode(6, 8, 0, 0, 0, 3).pack(ms)
    m1 = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    v1 = m1.heartbeat_encode(6, 8, 0, 0, 0, 3).pack(m1, force_mavlink1=True)
    bad = bytearray(good[0])
    bad[-1] ^= 0x55
    unknown = bytearray(good[2])
    unknown[7] = 0xEE  # no such message id in the common dialect
    # NAMED_VALUE_FLOAT with two bytes more than the dialect knows (a newer extension)
    nvf = mav.MAVLink_named_value_float_message
    body = struct.pack("<BBBBBBHB", nvf.unpacker.size + 2, 0, 0, 5, 1, 1, nvf.id, 0)
    body += nvf.unpacker.pack(9, 0.5, b"ARM_JOINT") + b"\x01\x02"
    crc = crc16(bytes((nvf.crc_extra,)), crc16(body))
    long_payload = b"\xfd" + body + crc.to_bytes(2, "little")
    return [
        *good,
        bytes(signed),
        bytes(v1),
        bytes(bad),
        bytes(unknown),
        b"\xfd",
        b"junk\x00",
        bytes(long_payload),
    ]


@settings(max_examples=80, deadline=None)
@given(
    order=st.lists(st.integers(0, 10), min_size=1, max_size=12),
    cuts=st.lists(st.integers(0, 600), max_size=6),
)
def test_parser_frames_do_not_depend_on_segmentation_for_any_mix(
    order: list[int], cuts: list[int]
) -> None:
    """Any mix of frames and junk, in any segmentation, gives the frames the whole stream
    gives (one parser, one resync rule: tests/unit/firmware_interface/mavlink/test_mavlink_codec.py
    checks its counters)."""
    pieces = _stream_pieces()
    stream = b"".join(pieces[k % len(pieces)] for k in order)
    bounds = [*sorted({min(c, len(stream)) for c in cuts}), len(stream)]
    want = FrameParser().feed(stream)
    parser = FrameParser()
    got: list[px4_sim.Frame] = []
    k = 0
    for c in bounds:
        got += parser.feed(stream[k:c])
        k = c
    assert got == want
    assert all(type(f.payload) is bytes for f in got)


def test_named_tuple_decoders_build_the_named_tuples() -> None:
    p = MavlinkPacker(1, 1)
    fr = FrameParser().feed(p.hil_actuator_controls(5, [0.5] * 16, 129, 1))[0]
    a = decode_hil_actuator_controls(fr.payload)
    assert type(a) is px4_sim.ActuatorControls
    assert a == px4_sim.ActuatorControls(5, (0.5,) * 16, 129, 1) and a.armed
    s = decode_hil_sensor(
        FrameParser()
        .feed(
            p.hil_sensor(6, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0), 10, 11, 12, 13, 3)
        )[0]
        .payload
    )
    assert type(s) is px4_sim.HilSensor
    assert s == px4_sim.HilSensor(
        6, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0), 10, 11, 12, 13, 3, 0
    )
