"""The link's own MAVLink 2 frame codec against pymavlink's (issue 4 "Link layer").

`Link.encode` must be byte-identical to pymavlink's `msg.pack(mav)` and `Link.feed` must accept
exactly what pymavlink's robust parser accepts, for every message of the common dialect,
signed and unsigned. Bad input is counted by reason and never raises."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_interface.mavlink import Link, LinkError, mavlink2, messages
from firmware_interface.mavlink.codec import HDR_V2
from firmware_interface.signing import SigningConfig

KEY = bytes(range(100, 132))

_INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def _random_args(cls: Any, rng: np.random.Generator) -> list[object]:
    """Constructor arguments (fieldnames order) with random in-range values; floats exactly
    representable in their wire type so decoded values compare equal."""
    alen = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args: list[object] = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = alen[name]

        def one(ftype: str = ftype) -> object:
            if ftype == "float":
                return _f32(float(rng.normal(0.0, 100.0)))
            if ftype == "double":
                return float(rng.normal(0.0, 1e6))
            lo, hi = _INT_RANGES[ftype]
            v = (int(rng.integers(0, 2**32)) << 32) | int(rng.integers(0, 2**32))
            return lo + v % (hi - lo + 1)

        if ftype == "char":
            k = int(rng.integers(0, n + 1)) if n else 1
            args.append(bytes(rng.integers(ord("a"), ord("z") + 1, size=k).astype(np.uint8)))
        elif n:
            args.append([one() for _ in range(n)])
        else:
            args.append(one())
    return args


class _FrozenClock:
    def __init__(self, t: int) -> None:
        self.t = t

    def now(self) -> int:
        return self.t


ALL_CLASSES = sorted(mavlink2.mavlink_map.values(), key=lambda c: c.id)


def _fields(m: mavlink2.MAVLink_message) -> dict[str, object]:
    d = m.to_dict()
    d.pop("mavpackettype")
    return d


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_encode_is_byte_identical_to_pymavlink_for_every_message(signed: bool) -> None:
    rng = np.random.default_rng(4)
    cfg = SigningConfig(KEY, link_id=7) if signed else None
    link = Link("udpout:127.0.0.1:9", source_system=17, source_component=42, signing=cfg)
    ref = mavlink2.MAVLink(None, 17, 42)
    if signed:
        ref.signing.secret_key = KEY
        ref.signing.link_id = 7
        ref.signing.sign_outgoing = True
    if signed:
        # Freeze the link's signing clock so both packers sign with the same timestamp.
        frozen = link._signing_timestamp()
        link._sign_clock = _FrozenClock(frozen)  # type: ignore[assignment]
    try:
        for cls in ALL_CLASSES:
            for _ in range(3):
                msg = cls(*_random_args(cls, rng))
                ref.seq = link.mav.seq
                if signed:
                    # the reference signs with the timestamp our link is about to use
                    ref.signing.timestamp = link._signing_timestamp()
                want = msg.pack(ref)
                got = link.encode(msg)
                assert got == want, cls.msgname
    finally:
        link.close()


def test_frame_unsigned_is_encode_for_every_message_through_the_sequence_wrap() -> None:
    # The hot paths that pack their own payloads (autopilot streams, companion step) frame them
    # with Link.frame_unsigned: the same bytes as Link.encode, truncation and sequence included.
    rng = np.random.default_rng(5)
    a = Link("udpout:127.0.0.1:9", source_system=17, source_component=42)
    b = Link("udpout:127.0.0.1:9", source_system=17, source_component=42)
    try:
        a.mav.seq = b.mav.seq = 250  # across the 255 -> 0 wrap
        for cls in ALL_CLASSES:
            for zeros in (False, True):
                args = _random_args(cls, rng)
                msg = cls(*args)
                if zeros:  # all-zero payload: MAVLink 2 keeps one byte
                    msg = cls(
                        *[type(v)() if not isinstance(v, list) else [0] * len(v) for v in args]
                    )
                payload = msg.pack(mavlink2.MAVLink(None, 17, 42))[10:-2]
                payload += bytes(cls.unpacker.size - len(payload))  # untruncated, as packed
                want = a.encode(msg)
                got = b.frame_unsigned(cls.id, bytes((cls.crc_extra,)), payload)
                assert got == want, cls.msgname
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_decode_agrees_with_pymavlink_for_every_message(signed: bool) -> None:
    rng = np.random.default_rng(5)
    cfg = SigningConfig(KEY, link_id=3) if signed else None
    tx = Link("udpout:127.0.0.1:9", source_system=9, source_component=8, signing=cfg)
    rx = Link("udpout:127.0.0.1:9", signing=cfg)
    ref = mavlink2.MAVLink(None, 1, 1)
    ref.robust_parsing = True
    if signed:
        ref.signing.secret_key = KEY
        ref.signing.allow_unsigned_callback = lambda _m, _i: False
    try:
        for cls in ALL_CLASSES:
            msg = cls(*_random_args(cls, rng))
            frame = tx.encode(msg)
            (want,) = ref.parse_buffer(frame)
            assert want.get_type() == cls.msgname, want
            (got,) = rx.feed(frame)
            # A subclass whose only difference is the lazily built _header (messages.WireHeader).
            assert isinstance(got, cls) and type(got).__name__ == cls.__name__
            assert _fields(got) == _fields(want), cls.msgname
            assert got.get_srcSystem() == 9 and got.get_srcComponent() == 8
            assert got.get_seq() == want.get_seq()
            assert got.get_signed() == signed
            assert got.get_msgbuf() == frame
        assert rx.counters.received == len(ALL_CLASSES)
        assert rx.counters.dropped == 0  # consecutive sequence numbers
    finally:
        tx.close()
        rx.close()


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_fast_builder_makes_the_constructor_object_for_every_message(signed: bool) -> None:
    """The generated builder fills the instance dict in one go; after `_header` is first read
    (it is built lazily) every attribute reads as the one pymavlink's constructor path makes
    (floats are random, never NaN, so == is exact)."""
    rng = np.random.default_rng(6)
    cfg = SigningConfig(KEY, link_id=5) if signed else None
    tx = Link("udpout:127.0.0.1:9", source_system=9, source_component=8, signing=cfg)
    rx = Link("udpout:127.0.0.1:9", signing=cfg)
    try:
        for cls in ALL_CLASSES:
            plan = messages.decode_plan(cls.id)
            assert plan is not None
            # Every class of the dialect gets the fast builder (no constructor fallback).
            assert "new" in plan.build.__code__.co_names, cls.msgname
            msg = cls(*_random_args(cls, rng))
            frame = tx.encode(msg)
            (got,) = rx.feed(frame)
            hd = HDR_V2.unpack_from(frame, 0)
            mlen = frame[1]
            t = plan.unpack((frame[10 : 10 + mlen] + plan.zeros)[: plan.size])
            link_id = frame[12 + mlen] if signed else None
            want = plan._ctor_builder()(t, hd, got._crc, frame, signed, link_id)
            assert "_wire" in vars(got)  # the header is not built before it is read
            assert vars(got._header) == vars(want._header), cls.msgname
            assert "_wire" not in vars(got)
            # Per-message attributes in the instance, the class-wide ones on the class.
            assert vars(got).keys() <= vars(want).keys(), cls.msgname
            assert vars(want).keys() - vars(got).keys() <= set(messages.CLASS_LEVEL)
            if signed:
                assert vars(got)["_signed"] is True and "_link_id" in vars(got)
            for k, v in vars(want).items():
                if k != "_header":
                    assert getattr(got, k) == v, (cls.msgname, k)
                    assert type(getattr(got, k)) is type(v), (cls.msgname, k)
            assert got == want and want == got
            got._header = mavlink2.MAVLink_header(cls.id)  # plain attribute once built
            assert got.get_srcSystem() == 0
    finally:
        tx.close()
        rx.close()


def test_fast_builder_falls_back_to_the_constructor_when_it_differs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A class whose constructor does something the generated dict does not (here: an extra
    attribute) is decoded through the constructor, so a pymavlink upgrade cannot silently
    change the objects handed to the handlers."""
    base = mavlink2.MAVLink_named_value_float_message

    class Odd(base):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any) -> None:
            super().__init__(*args)
            self.extra = 1

    plan = messages.DecodePlan(Odd)
    assert "new" not in plan.build.__code__.co_names
    t = plan.unpack(struct.pack("<If10s", 7, 0.5, b"ARM_JOINT"))
    m = plan.build(t, (0xFD, 18, 0, 0, 3, 1, 2, 251, 0), 0x1234, b"x", False, None)
    assert type(m) is Odd and m.extra == 1 and m.name == "ARM_JOINT" and m.get_seq() == 3


@pytest.fixture
def pair() -> Iterator[tuple[Link, Link]]:
    tx = Link("udpout:127.0.0.1:9", source_system=1, source_component=1)
    rx = Link("udpout:127.0.0.1:9")
    yield tx, rx
    tx.close()
    rx.close()


def _hb(link: Link) -> bytes:
    return link.encode(link.mav.heartbeat_encode(2, 12, 1, 0, 4))


def _att(link: Link) -> bytes:
    return link.encode(
        link.mav.attitude_quaternion_encode(10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0] * 4)
    )


def test_mavlink2_truncated_extensions_decode_as_zero(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    frame = tx.encode(tx.mav.hil_sensor_encode(5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    # trailing zeros are cut on the wire (MAVLink 2), the receiver pads them back
    assert frame[1] < mavlink2.MAVLink_hil_sensor_message.unpacker.size
    (m,) = rx.feed(frame)
    assert m.time_usec == 5 and m.id == 0 and m.fields_updated == 0


def test_bad_crc_counted_and_next_frame_recovered(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    bad = bytearray(_att(tx))
    bad[12] ^= 0x40  # a payload bit
    got = rx.feed(bytes(bad) + _hb(tx))
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert rx.counters.bad_crc == 1
    assert rx.counters.malformed == 0


def test_corrupted_length_does_not_swallow_following_frames(pair: tuple[Link, Link]) -> None:
    """A length byte garbled upwards makes the frame look longer than it is; the scan resumes
    after the marker, so the stream frames behind it still decode (TCP case)."""
    tx, rx = pair
    bad = bytearray(_att(tx))
    bad[1] = 200
    stream = bytes(bad) + b"".join(_hb(tx) for _ in range(3)) + bytes(220)
    got = rx.feed(stream, datagram=False)
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 3
    assert rx.counters.bad_crc == 1


def test_truncated_frame_in_datagram_is_malformed(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    frame = _att(tx)
    for cut in (1, 5, 10, len(frame) - 1):
        assert rx.feed(frame[:cut]) == []
    assert rx.counters.malformed == 4
    assert rx.counters.received == 0


def test_stream_frame_split_across_chunks(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    data = b"".join(_att(tx) for _ in range(5))
    got = []
    for k in range(0, len(data), 7):  # 7-byte pieces: every frame straddles chunk borders
        got += rx.feed(data[k : k + 7], datagram=False)
    assert len(got) == 5
    assert rx.counters.malformed == rx.counters.bad_crc == 0


def test_unknown_id_counted(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    frame = bytearray(_hb(tx))
    frame[7:10] = (77777).to_bytes(3, "little")  # no such message in common.xml
    assert rx.feed(bytes(frame)) == []
    assert rx.counters.unknown_id == 1


def test_junk_prefix_counted_once_and_skipped(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    got = rx.feed(b"hello world" + _hb(tx))
    assert len(got) == 1
    assert rx.counters.malformed == 1


def test_sequence_gaps_count_as_dropped(pair: tuple[Link, Link]) -> None:
    tx, rx = pair
    frames = [_hb(tx) for _ in range(10)]
    for k in (0, 1, 2, 5, 9):  # frames 3, 4, 6, 7, 8 lost
        rx.feed(frames[k])
    assert rx.counters.received == 5
    assert rx.counters.dropped == 5


def test_mavlink1_frames_are_accepted(pair: tuple[Link, Link]) -> None:
    """Incoming MAVLink 1 is decoded (old GCS tools); this link itself always sends v2."""
    _, rx = pair
    ref = mavlink2.MAVLink(None, 3, 4)
    frame = ref.heartbeat_encode(6, 8, 0, 0, 4).pack(ref, force_mavlink1=True)
    assert frame[0] == 0xFE
    (m,) = rx.feed(frame)
    assert m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 3


def test_pymavlink_send_helpers_share_sequence_and_counters() -> None:
    link = Link("udpout:127.0.0.1:9")
    rx = Link("udpout:127.0.0.1:9")
    try:
        frames: list[bytes] = []

        def capture(data: bytes) -> bool:
            frames.append(data)
            return True

        link._t.write = capture  # type: ignore[method-assign]
        link.send(link.mav.heartbeat_encode(2, 12, 1, 0, 4))
        link.mav.heartbeat_send(2, 12, 1, 0, 4)  # pymavlink's own packer through mav.file
        link.send(link.mav.heartbeat_encode(2, 12, 1, 0, 4))
        assert [f[4] for f in frames] == [0, 1, 2]
        assert link.counters.sent == 3
        for f in frames:
            rx.feed(f)
        assert rx.counters.received == 3 and rx.counters.dropped == 0
    finally:
        link.close()
        rx.close()


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=600))
def test_random_bytes_never_raise_and_are_all_accounted(data: bytes) -> None:
    rx = Link("udpout:127.0.0.1:9")
    try:
        got = rx.feed(data)
        stream = rx.feed(data, datagram=False)
        c = rx.counters
        assert c.bytes_in == 2 * len(data)
        # random bytes essentially never form a valid frame (16-bit CRC + crc_extra)
        assert len(got) + len(stream) == c.received
    finally:
        rx.close()


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=0, max_value=10_000), st.integers(min_value=0, max_value=7))
def test_every_single_bit_flip_is_rejected_or_harmless(pos: int, bit: int) -> None:
    """Flip one bit anywhere in a frame: the frame is rejected and counted (CRC-16 detects all
    single-bit errors) and a following good frame still decodes."""
    tx = Link("udpout:127.0.0.1:9", source_system=1)
    rx = Link("udpout:127.0.0.1:9")
    try:
        frame = bytearray(_att(tx))
        k = pos % len(frame)
        frame[k] ^= 1 << bit
        # zeros behind: a length byte flipped upwards must be completable in a stream
        got = rx.feed(bytes(frame) + _hb(tx) + bytes(300), datagram=False)
        types = [m.get_type() for m in got]
        assert types[-1:] == ["HEARTBEAT"]
        assert "ATTITUDE_QUATERNION" not in types
        c = rx.counters
        assert c.bad_crc + c.malformed + c.unknown_id >= 1
    finally:
        tx.close()
        rx.close()


def test_nan_floats_survive_round_trip(pair: tuple[Link, Link]) -> None:
    """DO_SET_ACTUATOR uses NaN for "leave unchanged" (PX4); NaN must cross the codec."""
    tx, rx = pair
    nan = float("nan")
    msg = tx.mav.command_long_encode(1, 1, 187, 0, 0.5, nan, nan, nan, nan, nan, 0)
    (m,) = rx.feed(tx.encode(msg))
    assert m.param1 == 0.5
    assert all(math.isnan(v) for v in (m.param2, m.param3, m.param4, m.param5, m.param6))


def test_bad_field_values_are_typed_errors(pair: tuple[Link, Link]) -> None:
    tx, _ = pair
    short = mavlink2.MAVLink_hil_actuator_controls_message(1, [0.0] * 3, 0, 0)
    with pytest.raises(LinkError, match="HIL_ACTUATOR_CONTROLS: cannot pack"):
        tx.encode(short)
    overflow = tx.mav.heartbeat_encode(2, 12, 1, 0, 999)  # system_status is a uint8
    with pytest.raises(LinkError, match="HEARTBEAT: cannot pack"):
        tx.encode(overflow)
    seq = tx.mav.seq
    assert tx.encode(tx.mav.heartbeat_encode(2, 12, 1, 0, 4))[4] == seq  # no seq was used up


@pytest.mark.parametrize("alen", [4, 16, 32])
def test_encode_arrays_like_pymavlink_long_numpy_and_short(
    pair: tuple[Link, Link], alen: int
) -> None:
    """Arrays are packed by subscripts (short ones) or one slice (16+ elements): both take the
    first alen elements of a list, tuple or numpy array as pymavlink does, and a short array is
    a LinkError either way."""
    tx, _ = pair
    ref = mavlink2.MAVLink(None, 1, 1)
    make = {
        4: lambda a: mavlink2.MAVLink_attitude_quaternion_message(1, 1.0, 0, 0, 0, 0, 0, 0, a),
        16: lambda a: mavlink2.MAVLink_hil_actuator_controls_message(1, a, 129, 1),
        32: lambda a: mavlink2.MAVLink_actuator_output_status_message(1, 4, a),
    }[alen]
    values = [0.25 * k for k in range(alen)]
    for arr in ([*values, 9.0, 9.0], tuple(values), np.array(values)):
        msg = make(arr)
        ref.seq = tx.mav.seq
        assert tx.encode(msg) == msg.pack(ref)
    with pytest.raises(LinkError, match="cannot pack"):
        tx.encode(make(values[:-1]))


def test_decoded_messages_pickle_and_copy_as_pymavlink_objects(pair: tuple[Link, Link]) -> None:
    """The per-class subclass is made at run time; pickling and copying give the pymavlink
    class itself with all attributes, equal to the decoded message."""
    import copy
    import pickle

    tx, rx = pair
    (m,) = rx.feed(tx.encode(tx.mav.named_value_float_encode(5, b"ARM_JOINT", 0.5)))
    for other in (pickle.loads(pickle.dumps(m)), copy.deepcopy(m), copy.copy(m)):
        assert type(other) is mavlink2.MAVLink_named_value_float_message
        assert other == m and other.name == "ARM_JOINT" and other._name_raw == b"ARM_JOINT"
        assert other.get_srcSystem() == 1 and other.get_msgbuf() == m.get_msgbuf()
        assert other._type == "NAMED_VALUE_FLOAT" and other._signed is False
