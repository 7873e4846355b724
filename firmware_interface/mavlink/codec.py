"""MAVLink 2 framing, signing and the one incremental parser (PROTOCOLS.md sections 1, 2, 5).

Message ids, CRC_EXTRA bytes and payload lengths come from pymavlink's generated `common`
dialect (`MESSAGES`, `CRC_EXTRA`, `PAYLOAD_LEN`); nothing here repeats a number by hand.

* `frame(msgid, crc_extra, payload, seq, sysid, compid, signing=None)`: one MAVLink 2 frame,
  trailing zeros of the payload cut (at least one byte stays), signed when `signing` signs;
  byte-identical to pymavlink's `msg.pack(mav)`.
* `Signing`: the signing layer (mavlink-devguide message_signing.md) over pymavlink's
  `MAVLinkSigning` state, so pymavlink's own `mav.xxx_send()` and these frames share one
  timestamp; a stream's timestamp only advances on a verified signature (unlike pymavlink's
  `check_signature`), so a forged frame cannot poison replay protection.
* `Parser`: one incremental parser for stream (TCP, serial) and datagram (UDP) input. What a
  valid frame becomes is the caller's (a `decode` per message id); the parser counts what it
  drops, never raises on bad input.

The resync rule, the same for both kinds of input (a datagram is a stream that ends after it):

1. Bytes that are not a start marker (0xFD, 0xFE) up to the next marker are one garbage run.
2. At a marker with a complete frame: unknown incompat flags are a garbage run, an id the
   dialect lacks is `unknown_msgid`, a wrong CRC `bad_crc`; after any of these the scan
   resumes one byte after the marker, so a corrupted length cannot swallow the frames behind.
3. A frame with a good CRC is consumed whole: delivered (`frames`), or refused by signing
   (`bad_signature`, `unsigned_rejected`) or by its decoder (`bad_payload`).
4. At a marker whose frame is incomplete: if a complete frame with a good CRC starts later in
   the input, or the input ended (a datagram), the stretch up to that frame (or the end) is one
   garbage run; otherwise the rest waits for more input (stream). So a stray marker announcing
   a long frame cannot stall a lockstep link that sends nothing more until it is answered.

A failure that starts inside the claimed length of a failure already counted, with no frame
delivered in between, is not counted again (one count per bad stretch). `garbage_bytes` counts every byte not delivered in a frame:
bytes fed = bytes of delivered frames + garbage_bytes + bytes waiting. `seq_gaps` counts
sequence-number gaps per sender (frames lost on the way, as mavutil counts mav_loss).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from firmware_interface.mavlink.crc import crc16
from firmware_interface.signing import SigningClock, SigningConfig, SigningError

__all__ = [
    "CRC_EXTRA",
    "HDR_V2",
    "MESSAGES",
    "PAYLOAD_LEN",
    "Decoder",
    "Parser",
    "Signing",
    "frame",
    "mavlink2",
]

# MAVLink 2 always: HIL_SENSOR.id and other extension fields only exist in v2 frames.
assert mavlink2.WIRE_PROTOCOL_VERSION == "2.0"

STX_V2 = 0xFD
STX_V1 = 0xFE
HEADER_V2 = 10
HEADER_V1 = 6
SIG_LEN = 13
IFLAG_SIGNED = 0x01
#: A new signed stream may be at most one minute behind our own timestamp (10 us units).
NEW_STREAM_WINDOW = 60 * 100_000
#: The MAVLink 2 header: stx, len, incompat, compat, seq, sysid, compid, id (low 16, high 8).
HDR_V2 = struct.Struct("<BBBBBBBHB")
_HDR9 = struct.Struct("<BBBBBBHB")  # the same after the start marker

MESSAGES: dict[int, Any] = mavlink2.mavlink_map
CRC_EXTRA: dict[int, bytes] = {i: bytes((c.crc_extra,)) for i, c in MESSAGES.items()}
PAYLOAD_LEN: dict[int, int] = {i: c.unpacker.size for i, c in MESSAGES.items()}


# --------------------------------------------------------------------------------------------
# signing


class Signing:
    """One link's signing state and rules (PROTOCOLS.md section 5).

    `state` is pymavlink's `MAVLinkSigning` (secret_key, link_id, sign_outgoing, timestamp,
    stream_timestamps), configured here from `cfg`; `clock` keeps the timestamp on real time."""

    __slots__ = ("_allowed", "clock", "key", "state")

    def __init__(self, cfg: SigningConfig, state: Any = None) -> None:
        names = {c.msgname: i for i, c in MESSAGES.items()}
        unknown = set(cfg.accept_unsigned) - names.keys()
        if unknown:
            raise SigningError(f"accept_unsigned names unknown message types: {sorted(unknown)}")
        self._allowed = frozenset(names[n] for n in cfg.accept_unsigned)
        st = mavlink2.MAVLinkSigning() if state is None else state
        st.secret_key = cfg.key
        st.link_id = cfg.link_id
        st.sign_outgoing = cfg.sign_outgoing
        self.clock: Any = SigningClock()
        st.timestamp = self.clock.now()
        allowed = self._allowed
        st.allow_unsigned_callback = lambda _mav, msgid: msgid in allowed
        self.state = st
        self.key = cfg.key

    @property
    def sign_outgoing(self) -> bool:
        return bool(self.state.sign_outgoing)

    def allow_unsigned(self, msgid: int) -> bool:
        return msgid in self._allowed

    def timestamp(self) -> int:
        """The current signing timestamp: never behind the clock, never decreasing."""
        st = self.state
        now = self.clock.now()
        if now > st.timestamp:
            st.timestamp = now
        return int(st.timestamp)

    def sign(self, unsigned: bytes) -> bytes:
        """Append the signature block to a frame whose header has the signed flag set."""
        st = self.state
        ts = self.timestamp()
        out = unsigned + bytes((st.link_id,)) + ts.to_bytes(6, "little")
        st.timestamp = ts + 1
        return out + hashlib.sha256(self.key + out).digest()[:6]

    def verify(self, buf: bytes, i: int, total: int, sysid: int, compid: int) -> bool:
        """The signature of the frame buf[i : i + total], then its timestamp: increasing per
        (link_id, sysid, compid), a new stream at most a minute behind ours."""
        end = i + total
        if hashlib.sha256(self.key + buf[i : end - 6]).digest()[:6] != buf[end - 6 : end]:
            return False
        link_id = buf[end - SIG_LEN]
        ts = int.from_bytes(buf[end - 12 : end - 6], "little")
        st = self.state
        stream = (link_id, sysid, compid)
        last = st.stream_timestamps.get(stream)
        if last is None:
            if ts + NEW_STREAM_WINDOW < self.timestamp():
                return False
        elif ts <= last:
            return False  # replay or reordering
        st.stream_timestamps[stream] = ts
        if ts > st.timestamp:
            st.timestamp = ts
        return True


# --------------------------------------------------------------------------------------------
# framing


def frame(
    msgid: int,
    crc_extra: bytes,
    payload: bytes,
    seq: int,
    sysid: int,
    compid: int,
    signing: Signing | None = None,
) -> bytes:
    """The MAVLink 2 frame of a full-length payload (signed if `signing` signs outgoing)."""
    if not payload[-1]:  # else nothing to cut (rstrip in C only when the last byte is zero)
        payload = payload.rstrip(b"\x00") or b"\x00"
    signed = signing is not None and signing.state.sign_outgoing
    body = _HDR9.pack(len(payload), signed, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    body += payload
    # X.25 is a running CRC: over body + crc_extra in one call = body, then crc_extra
    out = b"\xfd" + body + crc16(body + crc_extra).to_bytes(2, "little")
    return signing.sign(out) if signed else out  # type: ignore[union-attr]


# --------------------------------------------------------------------------------------------
# parsing

#: decode(buf, i, hlen, mlen, total, hd, crc, signed, link_id) -> the delivered object, for the
#: frame buf[i : i + total] with a hlen-byte header, an mlen-byte payload and the header hd as
#: HDR_V2 unpacks it (MAVLink 1: the same fields, incompat 0). May raise: counted bad_payload.
DecodeFn = Callable[[bytes, int, int, int, int, tuple[int, ...], int, bool, Any], Any]
#: What the parser needs per message id: its CRC_EXTRA byte and its decode.
Decoder = tuple[bytes, DecodeFn]


class Parser:
    """Incremental MAVLink 1 / 2 parser with the module's resync rule and counters.

    lookup(msgid) gives the Decoder of a message id, or None (counted unknown_msgid); known
    ones are cached. With `signing`, a frame needs a verified signature unless its type is
    accepted unsigned. `feed(data)` takes the next chunk of a stream; `feed(data, final=True)`
    takes a whole datagram (nothing of it is kept, nothing of the stream's buffer is used)."""

    __slots__ = (
        "_decoders",
        "_last_seq",
        "_lookup",
        "_quiet",
        "_rx",
        "bad_crc",
        "bad_payload",
        "bad_signature",
        "frames",
        "garbage_bytes",
        "garbage_runs",
        "seq_gaps",
        "signing",
        "unknown_msgid",
        "unsigned_rejected",
    )

    def __init__(
        self, lookup: Callable[[int], Decoder | None], signing: Signing | None = None
    ) -> None:
        self._lookup = lookup
        self._decoders: dict[int, Decoder] = {}
        self.signing = signing
        self._rx = b""  # stream input not parsed yet (an incomplete frame)
        self._quiet = 0  # _rx positions before this belong to an already counted failure
        self._last_seq: dict[int, int] = {}
        self.frames = 0
        self.bad_crc = 0
        self.unknown_msgid = 0
        self.garbage_bytes = 0
        self.garbage_runs = 0
        self.bad_signature = 0
        self.unsigned_rejected = 0
        self.bad_payload = 0
        self.seq_gaps = 0

    @property
    def pending(self) -> int:
        """Stream bytes waiting for the rest of their frame."""
        return len(self._rx)

    def counters(self) -> dict[str, int]:
        return {
            k: getattr(self, k)
            for k in (
                "frames",
                "bad_crc",
                "unknown_msgid",
                "garbage_bytes",
                "garbage_runs",
                "bad_signature",
                "unsigned_rejected",
                "bad_payload",
                "seq_gaps",
            )
        }

    def feed(self, data: bytes, final: bool = False) -> list[Any]:
        out: list[Any] = []
        if final:
            self._scan(data, out, True, 0)
            return out
        rx = self._rx
        buf = rx + data if rx else data
        used, quiet = self._scan(buf, out, False, self._quiet)
        self._rx = buf[used:] if used < len(buf) else b""
        self._quiet = quiet - used if quiet > used else 0
        return out

    def _decoder(self, msgid: int) -> Decoder | None:
        d = self._lookup(msgid)
        if d is not None:
            self._decoders[msgid] = d
        return d

    def _good_frame_after(self, buf: bytes, i: int) -> int:
        """Where the next complete frame with a known id and a good CRC starts after i, or
        len(buf) if none does."""
        n = len(buf)
        j = i
        while True:
            a = buf.find(b"\xfd", j + 1)
            b = buf.find(b"\xfe", j + 1)
            j = b if a < 0 else a if b < 0 or a < b else b
            if j < 0:
                return n
            if buf[j] == STX_V2:
                if n - j < 12:
                    continue
                hlen, mlen = HEADER_V2, buf[j + 1]
                total = 12 + mlen + (SIG_LEN if buf[j + 2] & IFLAG_SIGNED else 0)
                msgid = buf[j + 7] | (buf[j + 8] << 8) | (buf[j + 9] << 16)
            else:
                if n - j < 8:
                    continue
                hlen, mlen, total, msgid = HEADER_V1, buf[j + 1], 8 + buf[j + 1], buf[j + 5]
            if n - j < total:
                continue
            d = self._decoders.get(msgid) or self._decoder(msgid)
            end = j + hlen + mlen
            if d is not None and crc16(buf[j + 1 : end] + d[0]) == buf[end] | (buf[end + 1] << 8):
                return j

    def _scan(self, buf: bytes, out: list[Any], final: bool, quiet: int) -> tuple[int, int]:
        """Append what buf's valid frames decode to; return (bytes consumed, quiet).

        Hot (every tick of every program): one header unpack per MAVLink 2 frame, one CRC call
        over header, payload and CRC_EXTRA, the counters added once at the end."""
        n = len(buf)
        i = 0
        decoders = self._decoders
        signing = self.signing
        last_seq = self._last_seq
        unpack_v2 = HDR_V2.unpack_from
        n_ok = n_ok_bytes = garbage = 0
        while i < n:
            b0 = buf[i]
            if b0 == STX_V2 and n - i >= HEADER_V2:
                hd = unpack_v2(buf, i)
                _, mlen, iflags, _, seq, sysid, compid, id_lo, id_hi = hd
                if iflags & ~IFLAG_SIGNED:  # a flag this protocol version does not know
                    if i >= quiet:
                        self.garbage_runs += 1
                        quiet = i + 12 + mlen
                    garbage += 1
                    i += 1
                    continue
                hlen = HEADER_V2
                total = 12 + mlen + (SIG_LEN if iflags else 0)
                msgid = id_lo | (id_hi << 16)
            elif b0 == STX_V1 and n - i >= HEADER_V1:
                mlen = buf[i + 1]
                seq = buf[i + 2]
                sysid = buf[i + 3]
                compid = buf[i + 4]
                msgid = buf[i + 5]
                iflags = 0
                hd = (STX_V1, mlen, 0, 0, seq, sysid, compid, msgid, 0)
                hlen = HEADER_V1
                total = 8 + mlen
            elif b0 != STX_V2 and b0 != STX_V1:
                a = buf.find(b"\xfd", i)
                b = buf.find(b"\xfe", i)
                j = b if a < 0 else a if b < 0 or a < b else b
                if j < 0:
                    j = n
                if i >= quiet:
                    self.garbage_runs += 1
                garbage += j - i
                i = j
                continue
            else:
                total = n + 1  # a marker with an incomplete header
            if n - i < total:
                j = self._good_frame_after(buf, i)
                if j == n and not final:
                    break  # the rest of the frame is still on its way
                if i >= quiet:
                    self.garbage_runs += 1
                if j > quiet:
                    quiet = j
                garbage += j - i
                i = j
                continue
            d = decoders.get(msgid) or self._decoder(msgid)
            if d is None:
                if i >= quiet:
                    self.unknown_msgid += 1
                    quiet = i + total
                garbage += 1
                i += 1
                continue
            crc_pos = i + hlen + mlen
            crc = crc16(buf[i + 1 : crc_pos] + d[0])
            if crc != buf[crc_pos] | (buf[crc_pos + 1] << 8):
                if i >= quiet:
                    self.bad_crc += 1
                    quiet = i + total
                garbage += 1
                i += 1
                continue
            # A frame with a good CRC: from here on it is consumed whole.
            signed_ok = False
            link_id = None
            if signing is not None:
                if iflags:
                    signed_ok = signing.verify(buf, i, total, sysid, compid)
                    if signed_ok:
                        link_id = buf[crc_pos + 2]
                if not signed_ok and not signing.allow_unsigned(msgid):
                    if iflags:
                        self.bad_signature += 1
                    else:
                        self.unsigned_rejected += 1
                    garbage += total
                    i += total
                    quiet = i
                    continue
            try:
                m = d[1](buf, i, hlen, mlen, total, hd, crc, signed_ok, link_id)
            except Exception:  # a payload the decoder refuses: count, never raise
                self.bad_payload += 1
                garbage += total
                i += total
                quiet = i
                continue
            out.append(m)
            n_ok += 1
            n_ok_bytes += total
            src = (sysid << 8) | compid
            prev = last_seq.get(src)
            if prev is not None and seq != (prev + 1) & 0xFF:
                self.seq_gaps += (seq - prev - 1) & 0xFF
            last_seq[src] = seq
            i += total
            quiet = i  # a delivered frame: in sync again, the next failure counts
        self.frames += n_ok
        self.garbage_bytes += garbage
        return i, quiet
