"""The one MAVLink codec (firmware_interface.mavlink, issue 14 item 1): frames byte-identical to
pymavlink's pack, signed and unsigned; one parser whose resync rule and counters are the same
for stream and datagram input (codec module docstring); every message the programs use
round-trips through both of its decoders (pymavlink objects for Link, Frames for px4_sim)."""

from __future__ import annotations

import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_interface import px4_sim
from firmware_interface.mavlink import messages
from firmware_interface.mavlink.codec import CRC_EXTRA, MESSAGES, Parser, Signing, frame, mavlink2
from firmware_interface.signing import SigningConfig

KEY = bytes(range(7, 39))

#: What the plant, the autopilot and the companion send or parse (PROTOCOLS.md sections 1, 2).
USED = (
    "HEARTBEAT", "HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS",
    "NAMED_VALUE_FLOAT", "COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK", "ODOMETRY", "ATTITUDE",
    "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
    "ACTUATOR_OUTPUT_STATUS", "HIGHRES_IMU", "SET_ATTITUDE_TARGET",
    "SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
    "PARAM_VALUE", "PARAM_SET", "PING", "TIMESYNC", "SYS_STATUS", "EXTENDED_SYS_STATE",
    "AUTOPILOT_VERSION", "FILE_TRANSFER_PROTOCOL", "SETUP_SIGNING", "RADIO_STATUS",
    "MESSAGE_INTERVAL", "SYSTEM_TIME",
)  # fmt: skip
_BY_NAME = {c.msgname: c for c in MESSAGES.values()}
_INT = {"uint8_t": 255, "int8_t": 127, "uint16_t": 65535, "int16_t": 32767,
        "uint32_t": 2**32 - 1, "int32_t": 2**31 - 1, "uint64_t": 2**64 - 1, "int64_t": 2**63 - 1}  # fmt: skip


class _Clock:
    def now(self) -> int:
        return 10**14  # ahead of every real clock: signing stamps T, T + 1, ...


def _message(name: str, k: int) -> Any:
    """An instance of the message with distinct in-range field values (k varies them)."""
    cls = _BY_NAME[name]
    alen = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args: list[Any] = []
    for j, (fname, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
        n = alen[fname]
        if ftype == "char":
            args.append(b"ab%d" % (k + j))
            continue

        def one(i: int, ftype: str = ftype, j: int = j) -> Any:
            if ftype in ("float", "double"):
                return struct.unpack("<f", struct.pack("<f", 0.25 * (k + j + i) - 3.5))[0]
            return (k * 31 + j * 7 + i) % (_INT[ftype] + 1)

        args.append([one(i) for i in range(n)] if n else one(0))
    return cls(*args)


def _zero(v: Any) -> Any:
    if isinstance(v, list):
        return [0] * len(v)
    return b"" if isinstance(v, str) else type(v)()


def _payload(msg: Any) -> bytes:
    return messages.pack_plan(msg).payload(msg)


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_frames_are_pymavlinks_pack(signed: bool) -> None:
    ref = mavlink2.MAVLink(None, 17, 42)
    signing = None
    if signed:
        signing = Signing(SigningConfig(KEY, link_id=5))
        signing.clock = _Clock()
        ref.signing.secret_key = KEY
        ref.signing.link_id = 5
        ref.signing.sign_outgoing = True
    for k in range(3):
        for name in USED:
            msg = _message(name, k)
            if k == 2:  # all-zero payload: MAVLink 2 keeps one byte
                msg = _BY_NAME[name](*[_zero(getattr(msg, f)) for f in msg.fieldnames])
            seq = (250 + k * len(USED) + USED.index(name)) & 0xFF  # across the wrap
            ref.seq = seq
            if signing is not None:
                ref.signing.timestamp = signing.timestamp()
            want = msg.pack(ref)
            got = frame(type(msg).id, CRC_EXTRA[type(msg).id], _payload(msg), seq, 17, 42, signing)
            assert got == want, name


def _decoded(name: str, k: int) -> tuple[Any, bytes]:
    msg = _message(name, k)
    return msg, frame(type(msg).id, CRC_EXTRA[type(msg).id], _payload(msg), k, 3, 4)


@pytest.mark.parametrize("name", USED)
def test_every_message_the_programs_use_round_trips(name: str) -> None:
    pm = Parser(messages.decoder)
    fp = px4_sim.FrameParser()
    for k in range(2):
        msg, data = _decoded(name, k)
        (got,) = pm.feed(data, final=True)
        assert got.to_dict() == msg.to_dict()
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (3, 4, k)
        (fr,) = fp.feed(data)
        assert fr.msgid == type(msg).id and (fr.sysid, fr.compid) == (3, 4)
        want = {f: getattr(msg, f) for f in msg.fieldnames}
        fields = px4_sim.decode(fr).fields
        assert {f: list(v) if isinstance(v, tuple) else v for f, v in fields.items()} == {
            f: v.decode() if isinstance(v, bytes) else v for f, v in want.items()
        }
    assert pm.frames == fp.frames == 2


# --------------------------------------------------------------------------------------------
# the resync rule


def _wire(msg: Any, seq: int = 0) -> bytes:
    return frame(type(msg).id, CRC_EXTRA[type(msg).id], _payload(msg), seq, 1, 1)


HB = _wire(_message("HEARTBEAT", 1))
SENSOR = _wire(_message("HIL_SENSOR", 1))


def _bad_crc() -> bytes:
    b = bytearray(_wire(_message("ATTITUDE", 1)))
    b[14] ^= 0x40
    return bytes(b)


def _unknown() -> bytes:
    b = bytearray(HB)
    b[7:10] = (77777).to_bytes(3, "little")
    return bytes(b)


def _bad_flags() -> bytes:
    b = bytearray(HB)
    b[2] = 0x04
    return bytes(b)


def _totals(buf: bytes, i: int, *args: Any) -> int:
    return args[2]  # the frame's wire length: decode(buf, i, hlen, mlen, total, ...)


def _length_decoder(msgid: int) -> Any:
    return (CRC_EXTRA[msgid], _totals) if msgid in CRC_EXTRA else None


# (input, counters after it) with HB delivered after each piece; the documented rule
CASES = [
    (b"hello", {"garbage_runs": 1, "garbage_bytes": 5}),
    (_bad_crc(), {"bad_crc": 1, "garbage_bytes": len(_bad_crc())}),
    (_unknown(), {"unknown_msgid": 1, "garbage_bytes": len(HB)}),
    (_bad_flags(), {"garbage_runs": 1, "garbage_bytes": len(HB)}),
    # a frame cut short: its claimed length runs past the good frame behind it
    (SENSOR[:10], {"garbage_runs": 1, "garbage_bytes": 10}),
    (b"\xfd", {"garbage_runs": 1, "garbage_bytes": 1}),
    (b"\xfe\x03", {"bad_crc": 1, "garbage_bytes": 2}),  # a complete MAVLink 1 frame by length
]


@pytest.mark.parametrize(("bad", "counts"), CASES, ids=[str(k) for k in range(len(CASES))])
def test_stream_and_datagram_resync_alike_and_as_documented(
    bad: bytes, counts: dict[str, int]
) -> None:
    data = bad + HB
    zero = dict.fromkeys(Parser(_length_decoder).counters(), 0)
    for final in (False, True):
        p = Parser(_length_decoder)
        assert p.feed(data, final) == [len(HB)]
        assert p.counters() == {**zero, **counts, "frames": 1}, final
        assert p.pending == 0


def test_only_the_end_of_input_differs_a_datagram_ends_there() -> None:
    data = HB + SENSOR[:30]
    s, d = Parser(_length_decoder), Parser(_length_decoder)
    assert s.feed(data) == d.feed(data, final=True) == [len(HB)]
    assert (s.pending, s.garbage_runs, s.garbage_bytes) == (30, 0, 0)  # waits for the rest
    assert (d.pending, d.garbage_runs, d.garbage_bytes) == (0, 1, 30)  # nothing can complete it
    assert s.feed(SENSOR[30:]) == [len(SENSOR)]


def test_a_failure_inside_a_counted_failure_is_not_counted_again_until_a_frame() -> None:
    bad = bytearray(_wire(_message("ATTITUDE", 1)))
    bad[1] = 200  # the garbled length covers the frames behind it
    data = bytes(bad) + _bad_crc() + b"junk" + HB + b"junk" + bytes(220)
    for final in (False, True):
        p = Parser(_length_decoder)
        assert p.feed(data, final) == [len(HB)]
        # the second bad frame and the first junk lie inside the first one's claimed length;
        # the junk after the delivered HEARTBEAT is counted again
        assert (p.bad_crc, p.garbage_runs) == (1, 1)


pieces = st.sampled_from(
    [HB, SENSOR, _bad_crc(), _unknown(), _bad_flags(), SENSOR[:10], b"\xfd", b"junk\x00", b""]
)


@settings(max_examples=80, deadline=None)
@given(mix=st.lists(pieces, max_size=12), cuts=st.lists(st.integers(0, 700), max_size=6))
def test_one_rule_for_any_mix_and_segmentation(mix: list[bytes], cuts: list[int]) -> None:
    """Ending on a good frame, a stream and a datagram of the same bytes give the same frames
    and counters; any segmentation of the stream the same frames; and every byte is in a
    delivered frame, counted as garbage or waiting."""
    data = b"".join(mix) + HB
    d = Parser(_length_decoder)
    want = d.feed(data, final=True)
    s = Parser(_length_decoder)
    assert s.feed(data) == want and s.counters() == d.counters()
    assert sum(want) + d.garbage_bytes == len(data)
    seg = Parser(_length_decoder)
    got: list[int] = []
    k = 0
    for c in [*sorted({min(c, len(data)) for c in cuts}), len(data)]:
        got += seg.feed(data[k:c])
        k = c
    assert got == want
    assert sum(got) + seg.garbage_bytes + seg.pending == len(data)


# --------------------------------------------------------------------------------------------
# signing


def _signed(msg: Any, seq: int, key: bytes = KEY) -> bytes:
    sg = Signing(SigningConfig(key, link_id=2))
    return frame(type(msg).id, CRC_EXTRA[type(msg).id], _payload(msg), seq, 1, 1, sg)


def test_signing_accepts_verified_and_allowed_frames_and_counts_the_rest() -> None:
    rx = Parser(messages.decoder, Signing(SigningConfig(KEY)))
    cmd = _message("COMMAND_LONG", 1)
    good = _signed(cmd, 0)
    assert [m.get_signed() for m in rx.feed(good, final=True)] == [True]
    assert rx.feed(good, final=True) == []  # a replay: its timestamp is not newer
    assert rx.feed(_signed(cmd, 1, bytes(32)), final=True) == []  # another key
    assert rx.feed(_wire(cmd), final=True) == []  # unsigned, and not accepted unsigned
    assert [m.get_type() for m in rx.feed(HB, final=True)] == ["HEARTBEAT"]  # accepted unsigned
    assert (rx.frames, rx.bad_signature, rx.unsigned_rejected) == (2, 2, 1)
    # a refused frame is consumed whole: nothing of it is counted again
    assert rx.bad_crc == rx.garbage_runs == rx.unknown_msgid == 0
