"""PX4 simulator-protocol codec: MAVLink 2 framing and the HIL messages (PROTOCOLS.md section 1).

Both sides of the PX4 simulator interface use this module: the plant (``sim.bridge``) encodes
HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION and decodes HIL_ACTUATOR_CONTROLS; the simulated
autopilot decodes the sensors and encodes the actuator controls.

Why hand-written packers: these messages go out 250 times a sim second and pymavlink's
generic ``pack`` path costs tens of microseconds each. The packers here take their wire layout
(struct format, field order, CRC_EXTRA) from pymavlink's generated ``common`` dialect at import
time, so they produce the same bytes as pymavlink (``tests/unit/test_px4_sim_codec.py``
checks it byte for byte) without repeating any number by hand.

API summary
-----------
- ``SensorFields``: the HIL_SENSOR ``fields_updated`` bits and groups (ACCEL, GYRO, MAG, BARO,
  DIFF_PRESS, ALL).
- ``HIL_ACTUATOR_CONTROLS_LOCKSTEP`` (``flags`` bit 0), ``MODE_FLAG_SAFETY_ARMED`` (``mode``
  bit 7).
- ``MavlinkPacker(sysid, compid)``: ``hil_sensor``, ``hil_gps``, ``hil_state_quaternion``,
  ``hil_actuator_controls``, ``named_value_float``, ``command_ack``, ``command_long``,
  ``heartbeat``, ``odometry`` and the generic ``pack(name, **fields)``; each returns one
  MAVLink 2 frame (bytes) and advances the sequence number.
- ``FrameParser``: ``feed(data) -> list[Frame]``; checks CRC for every message of the common
  dialect, resynchronises on garbage, counts what it dropped (``bad_crc``, ``garbage_bytes``,
  ``unknown_msgid``), never raises on bad input. Accepts MAVLink 1 and 2, signed or not.
- ``decode(frame)`` -> a ``Message`` (message name plus a dict of fields, arrays as tuples);
  fast paths ``decode_hil_actuator_controls`` and ``decode_hil_sensor`` return named tuples.

Frames: every vector here is on the wire, so NED / FRD (PROTOCOLS.md).
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntFlag
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as _mav

__all__ = [
    "HIL_ACTUATOR_CONTROLS_LOCKSTEP",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "MODE_FLAG_SAFETY_ARMED",
    "MSG_ID",
    "ActuatorControls",
    "Frame",
    "FrameParser",
    "HilSensor",
    "MavlinkPacker",
    "Message",
    "SensorFields",
    "crc16_mcrf4xx",
    "decode",
    "decode_hil_actuator_controls",
    "decode_hil_sensor",
]


class SensorFields(IntFlag):
    """HIL_SENSOR ``fields_updated`` bits (MAVLink HIL_SENSOR_UPDATED_FLAGS); groups all-or-nothing."""

    XACC = _mav.HIL_SENSOR_UPDATED_XACC
    YACC = _mav.HIL_SENSOR_UPDATED_YACC
    ZACC = _mav.HIL_SENSOR_UPDATED_ZACC
    XGYRO = _mav.HIL_SENSOR_UPDATED_XGYRO
    YGYRO = _mav.HIL_SENSOR_UPDATED_YGYRO
    ZGYRO = _mav.HIL_SENSOR_UPDATED_ZGYRO
    XMAG = _mav.HIL_SENSOR_UPDATED_XMAG
    YMAG = _mav.HIL_SENSOR_UPDATED_YMAG
    ZMAG = _mav.HIL_SENSOR_UPDATED_ZMAG
    ABS_PRESSURE = _mav.HIL_SENSOR_UPDATED_ABS_PRESSURE
    DIFF_PRESSURE = _mav.HIL_SENSOR_UPDATED_DIFF_PRESSURE
    PRESSURE_ALT = _mav.HIL_SENSOR_UPDATED_PRESSURE_ALT
    TEMPERATURE = _mav.HIL_SENSOR_UPDATED_TEMPERATURE
    RESET = _mav.HIL_SENSOR_UPDATED_RESET
    ACCEL = XACC | YACC | ZACC  # 0b111
    GYRO = XGYRO | YGYRO | ZGYRO  # 0b111000
    MAG = XMAG | YMAG | ZMAG  # 0b111000000
    BARO = ABS_PRESSURE | PRESSURE_ALT | TEMPERATURE  # 0x1A00
    DIFF_PRESS = DIFF_PRESSURE  # 0x400
    ALL = ACCEL | GYRO | MAG | BARO | DIFF_PRESS  # 0x1FFF


#: HIL_ACTUATOR_CONTROLS.flags bit 0: the autopilot runs in lockstep with the simulator.
HIL_ACTUATOR_CONTROLS_LOCKSTEP = _mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
#: HIL_ACTUATOR_CONTROLS.mode / HEARTBEAT.base_mode bit: armed.
MODE_FLAG_SAFETY_ARMED = _mav.MAV_MODE_FLAG_SAFETY_ARMED
MAV_CMD_SET_MESSAGE_INTERVAL = _mav.MAV_CMD_SET_MESSAGE_INTERVAL

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_SIGNED = 0x01
_SIGNATURE_LEN = 13


# ---- CRC-16/MCRF4XX (MAVLink "X.25") ---------------------------------------------------------

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _crc_binascii(data: bytes, crc: int = 0xFFFF) -> int:
    """MCRF4XX (reflected CCITT) through binascii's non-reflected CCITT on bit-reversed bytes.

    A reflected CRC over input bytes equals the bit reversal of the non-reflected CRC over the
    bit-reversed bytes with the bit-reversed initial value; both steps run in C.
    """
    r = binascii.crc_hqx(data.translate(_REV8), (_REV8[crc & 0xFF] << 8) | _REV8[crc >> 8])
    return (_REV8[r & 0xFF] << 8) | _REV8[r >> 8]


try:  # the same C implementation pymavlink uses when present
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
        """CRC-16/MCRF4XX of data, continuing from crc."""
        return int(_mcrf4xx(data, crc))

except ImportError:  # pragma: no cover - fastcrc ships with pymavlink's usual installs
    crc16_mcrf4xx = _crc_binascii
    _mcrf4xx = _crc_binascii  # type: ignore[assignment]

#: The CRC for the packer's hot path: the C function itself when fastcrc is there (no wrapper
#: call per frame; it returns an int already).
_crc = _mcrf4xx
#: CRC-extra byte per message id, filled on first use.
_CRC_EXTRA_BYTES: dict[int, bytes] = {}


# ---- message layouts from pymavlink's generated dialect -------------------------------------


@dataclass(frozen=True)
class _Layout:
    name: str
    msgid: int
    crc_extra: int
    struct: struct.Struct
    wire_names: tuple[str, ...]  # wire order (sorted by type size), extensions last
    array_lengths: tuple[int, ...]  # per wire field; 0 = scalar
    declared_names: tuple[str, ...]

    @property
    def length(self) -> int:
        return self.struct.size


def _layout(cls: Any) -> _Layout:
    fmt = cls.unpacker.format if hasattr(cls, "unpacker") else cls.format
    return _Layout(
        name=cls.msgname,
        msgid=cls.id,
        crc_extra=cls.crc_extra,
        struct=struct.Struct(fmt),
        wire_names=tuple(cls.ordered_fieldnames),
        array_lengths=tuple(cls.array_lengths),
        declared_names=tuple(cls.fieldnames),
    )


_LAYOUTS: dict[int, _Layout] = {}
for _cls in _mav.mavlink_map.values():
    _l = _layout(_cls)
    _LAYOUTS[_l.msgid] = _l
_BY_NAME: dict[str, _Layout] = {lay.name: lay for lay in _LAYOUTS.values()}
#: message ids by name, for handler tables.
MSG_ID: dict[str, int] = {name: lay.msgid for name, lay in _BY_NAME.items()}

#: FrameParser's fast path per message id: (msgid, CRC-extra byte, full payload length).
_FAST_IN: dict[int, tuple[int, bytes, int]] = {
    lay.msgid: (lay.msgid, bytes((lay.crc_extra,)), lay.length) for lay in _LAYOUTS.values()
}

_L_SENSOR = _BY_NAME["HIL_SENSOR"]
_L_GPS = _BY_NAME["HIL_GPS"]
_L_STATE_Q = _BY_NAME["HIL_STATE_QUATERNION"]
_L_ACT = _BY_NAME["HIL_ACTUATOR_CONTROLS"]
_L_NVF = _BY_NAME["NAMED_VALUE_FLOAT"]

_HDR_V2 = struct.Struct("<BBBBBBBHB")
_HDR_V2_NO_MAGIC = struct.Struct("<BBBBBBHB")  # the same header after the magic byte


_Framer = Callable[["MavlinkPacker", bytes], bytes]
#: One framer per message id, made on first use.
_FRAMERS: dict[int, _Framer] = {}


def _framer(layout: _Layout) -> _Framer:
    """`frame(packer, payload)` for one message: hot (every plant tick, both ends), so the
    message id bytes, the CRC-extra byte and the functions are bound once here; rstrip (in C)
    only when the last byte is zero; the header packed without the magic byte."""
    msgid = layout.msgid
    id_lo, id_hi = msgid & 0xFFFF, msgid >> 16
    extra = bytes((layout.crc_extra,))
    head = _HDR_V2_NO_MAGIC.pack
    crc = _crc

    def frame(pk: MavlinkPacker, payload: bytes) -> bytes:
        if not payload[-1]:  # else nothing to truncate (HIL_ACTUATOR_CONTROLS: mode is last)
            payload = payload.rstrip(b"\x00") or b"\x00"  # at least one byte stays
        seq = pk.seq
        pk.seq = (seq + 1) & 0xFF
        body = head(len(payload), 0, 0, seq, pk.sysid, pk.compid, id_lo, id_hi) + payload
        return b"\xfd" + body + crc(extra, crc(body, 0xFFFF)).to_bytes(2, "little")

    return frame


class MavlinkPacker:
    """MAVLink 2 frames from one (sysid, compid), with one running sequence number."""

    def __init__(self, sysid: int = 1, compid: int = 200) -> None:
        self.sysid = sysid
        self.compid = compid
        self.seq = 0

    # -- the generic path (any common-dialect message) --
    def frame(self, layout: _Layout, payload: bytes) -> bytes:
        """Frame one payload (full length): MAVLink 2 trailing-zero truncation, header, CRC."""
        framer = _FRAMERS.get(layout.msgid)
        if framer is None:
            framer = _FRAMERS[layout.msgid] = _framer(layout)
        return framer(self, payload)

    def pack(self, name: str, **fields: Any) -> bytes:
        """Any message by its MAVLink name; missing fields are zero, arrays given as sequences."""
        lay = _BY_NAME[name]
        values: list[Any] = []
        for fname, n in zip(lay.wire_names, lay.array_lengths, strict=True):
            v = fields.pop(fname, None)
            fmt_char = _field_char(lay, fname)
            if n and fmt_char != "s":
                seq = list(v) if v is not None else [0] * n
                if len(seq) != n:
                    raise ValueError(f"{name}.{fname} needs {n} values, got {len(seq)}")
                values.extend(seq)
            elif fmt_char == "s":
                values.append(v.encode() if isinstance(v, str) else (v or b""))
            else:
                values.append(0 if v is None else v)
        if fields:
            raise ValueError(f"{name} has no field(s) {', '.join(fields)}")
        return self.frame(lay, lay.struct.pack(*values))

    # -- hot messages: positional, no dicts --
    def hil_sensor(
        self,
        time_usec: int,
        acc_frd: tuple[float, float, float],
        gyro_frd: tuple[float, float, float],
        mag_frd_gauss: tuple[float, float, float],
        abs_pressure_hpa: float,
        diff_pressure_hpa: float,
        pressure_alt_m: float,
        temperature_c: float,
        fields_updated: int,
        sensor_id: int = 0,
    ) -> bytes:
        payload = _L_SENSOR.struct.pack(
            time_usec,
            acc_frd[0],
            acc_frd[1],
            acc_frd[2],
            gyro_frd[0],
            gyro_frd[1],
            gyro_frd[2],
            mag_frd_gauss[0],
            mag_frd_gauss[1],
            mag_frd_gauss[2],
            abs_pressure_hpa,
            diff_pressure_hpa,
            pressure_alt_m,
            temperature_c,
            fields_updated,
            sensor_id,
        )
        return _FRAME_SENSOR(self, payload)

    def hil_gps(
        self,
        time_usec: int,
        lat_e7: int,
        lon_e7: int,
        alt_mm: int,
        vel_ned_cm_s: tuple[int, int, int],
        eph_cm: int,
        epv_cm: int,
        vel_cm_s: int,
        cog_cdeg: int,
        fix_type: int = 3,
        satellites: int = 10,
        gps_id: int = 0,
        yaw_cdeg: int = 0,
    ) -> bytes:
        payload = _L_GPS.struct.pack(
            time_usec,
            lat_e7,
            lon_e7,
            alt_mm,
            eph_cm,
            epv_cm,
            vel_cm_s,
            vel_ned_cm_s[0],
            vel_ned_cm_s[1],
            vel_ned_cm_s[2],
            cog_cdeg,
            fix_type,
            satellites,
            gps_id,
            yaw_cdeg,
        )
        return _FRAME_GPS(self, payload)

    def hil_state_quaternion(
        self,
        time_usec: int,
        q_ned_frd: tuple[float, float, float, float],
        omega_frd: tuple[float, float, float],
        lat_e7: int,
        lon_e7: int,
        alt_mm: int,
        vel_ned_cm_s: tuple[int, int, int],
        acc_frd_mg: tuple[int, int, int],
        ind_airspeed_cm_s: int = 0,
        true_airspeed_cm_s: int = 0,
    ) -> bytes:
        payload = _L_STATE_Q.struct.pack(
            time_usec,
            q_ned_frd[0],
            q_ned_frd[1],
            q_ned_frd[2],
            q_ned_frd[3],
            omega_frd[0],
            omega_frd[1],
            omega_frd[2],
            lat_e7,
            lon_e7,
            alt_mm,
            vel_ned_cm_s[0],
            vel_ned_cm_s[1],
            vel_ned_cm_s[2],
            ind_airspeed_cm_s,
            true_airspeed_cm_s,
            acc_frd_mg[0],
            acc_frd_mg[1],
            acc_frd_mg[2],
        )
        return _FRAME_STATE_Q(self, payload)

    def hil_actuator_controls(
        self, time_usec: int, controls: tuple[float, ...] | list[float], mode: int, flags: int
    ) -> bytes:
        if len(controls) != 16:
            raise ValueError(f"HIL_ACTUATOR_CONTROLS needs 16 controls, got {len(controls)}")
        payload = _L_ACT.struct.pack(time_usec, flags, *controls, mode)
        return _FRAME_ACT(self, payload)

    def named_value_float(self, time_boot_ms: int, name: bytes, value: float) -> bytes:
        return _FRAME_NVF(self, _NVF_PACK(time_boot_ms, value, name))

    def command_ack(
        self, command: int, result: int, target_system: int = 0, target_component: int = 0
    ) -> bytes:
        return self.pack(
            "COMMAND_ACK",
            command=command,
            result=result,
            target_system=target_system,
            target_component=target_component,
        )

    def command_long(
        self,
        target_system: int,
        target_component: int,
        command: int,
        params: tuple[float, ...] | list[float],
        confirmation: int = 0,
    ) -> bytes:
        p = [*list(params), *([0.0] * (7 - len(params)))]
        return self.pack(
            "COMMAND_LONG",
            target_system=target_system,
            target_component=target_component,
            command=command,
            confirmation=confirmation,
            **{f"param{i + 1}": float(p[i]) for i in range(7)},
        )

    def heartbeat(
        self, mav_type: int, autopilot: int, base_mode: int, custom_mode: int, system_status: int
    ) -> bytes:
        return self.pack(
            "HEARTBEAT",
            type=mav_type,
            autopilot=autopilot,
            base_mode=base_mode,
            custom_mode=custom_mode,
            system_status=system_status,
            mavlink_version=3,
        )


_FRAME_SENSOR = _FRAMERS[_L_SENSOR.msgid] = _framer(_L_SENSOR)
_FRAME_GPS = _FRAMERS[_L_GPS.msgid] = _framer(_L_GPS)
_FRAME_STATE_Q = _FRAMERS[_L_STATE_Q.msgid] = _framer(_L_STATE_Q)
_FRAME_ACT = _FRAMERS[_L_ACT.msgid] = _framer(_L_ACT)
_FRAME_NVF = _FRAMERS[_L_NVF.msgid] = _framer(_L_NVF)
_NVF_PACK = _L_NVF.struct.pack

_FIELD_CHARS: dict[int, dict[str, str]] = {}


def _field_char(lay: _Layout, fname: str) -> str:
    """The struct format character of one wire field (arrays: the element's), cached."""
    chars = _FIELD_CHARS.get(lay.msgid)
    if chars is None:
        fmt = lay.struct.format
        seq: list[str] = []
        i = 1  # skip '<'
        while i < len(fmt):
            j = i
            while fmt[j].isdigit():
                j += 1
            seq.append(fmt[j])
            i = j + 1
        chars = _FIELD_CHARS[lay.msgid] = dict(zip(lay.wire_names, seq, strict=True))
    return chars[fname]


# ---- parsing ----------------------------------------------------------------------------


class Frame(NamedTuple):
    msgid: int
    sysid: int
    compid: int
    payload: bytes  # zero-padded to the message's full length


class FrameParser:
    """Splits a byte stream into MAVLink frames; drops and counts what is not a valid frame."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.bad_crc = 0
        self.garbage_bytes = 0
        self.garbage_runs = 0  # stretches of bytes skipped between frames (one per resync)
        self.unknown_msgid = 0

    def feed(self, data: bytes) -> list[Frame]:
        # With nothing left over (the lockstep case: one whole answer per read) the frames are
        # read from data itself, without copying it into the buffer and out again.
        buf: bytes | bytearray
        if self._buf:
            buf = self._buf
            buf += data
        else:
            buf = data
        copy = type(buf) is not bytes  # slices of the bytearray buffer: make them bytes
        out: list[Frame] = []
        i = 0
        n = len(buf)
        fast = _FAST_IN
        crc16 = _crc
        new = tuple.__new__
        n_fast = 0
        while i < n:
            # Fast path, every frame of a healthy link: a whole unsigned MAVLink 2 frame of a
            # common-dialect message with a good CRC. Anything else goes to the general path
            # below, which decides about it exactly as if there were no fast path.
            if buf[i] == _MAGIC_V2 and n - i >= 12 and not buf[i + 2] & _SIGNED:
                plen = buf[i + 1]
                end = i + 10 + plen
                if end + 2 <= n:
                    info = fast.get(buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16))
                    if info is not None and crc16(info[1], crc16(buf[i + 1 : end], 0xFFFF)) == (
                        buf[end] | (buf[end + 1] << 8)
                    ):
                        msgid, _, full = info
                        payload = buf[i + 10 : end]
                        if copy:
                            payload = bytes(payload)
                        if plen < full:  # MAVLink 2 trailing-zero truncation
                            payload = payload.ljust(full, b"\x00")
                        elif plen > full:
                            payload = payload[:full]
                        out.append(new(Frame, (msgid, buf[i + 5], buf[i + 6], payload)))
                        n_fast += 1
                        i = end + 2
                        continue
            status, frame, total = _try_frame(buf, i)
            if status == _OK:
                assert frame is not None
                out.append(frame)
                self.frames += 1
                i += total
            elif status == _NOT_MAGIC:
                j = _next_magic(buf, i + 1)
                self.garbage_bytes += j - i
                self.garbage_runs += 1
                i = j
            elif status == _INCOMPLETE:
                # A stray magic byte announcing a long frame must not stall a lockstep link
                # (no more bytes come until we answer): skip it if a complete valid frame
                # starts later in the buffer.
                j = _later_valid_frame(buf, i + 1)
                if j < 0:
                    break
                self.garbage_bytes += j - i
                self.garbage_runs += 1
                i = j
            else:
                if status == _BAD_CRC:
                    self.bad_crc += 1
                else:
                    self.unknown_msgid += 1
                # no trustworthy length: resynchronise on the next byte
                self.garbage_bytes += 1
                i += 1
        self.frames += n_fast
        if buf is self._buf:
            del buf[:i]
        elif i < n:
            self._buf = bytearray(buf[i:])
        return out


_OK, _NOT_MAGIC, _INCOMPLETE, _BAD_CRC, _UNKNOWN = range(5)


def _try_frame(buf: bytes | bytearray, i: int) -> tuple[int, Frame | None, int]:
    n = len(buf)
    magic = buf[i]
    if magic == _MAGIC_V2:
        if n - i < 10:
            return _INCOMPLETE, None, 0
        plen = buf[i + 1]
        total = 12 + plen + (_SIGNATURE_LEN if buf[i + 2] & _SIGNED else 0)
        if n - i < total:
            return _INCOMPLETE, None, 0
        msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        sysid, compid = buf[i + 5], buf[i + 6]
        pl_start = i + 10
    elif magic == _MAGIC_V1:
        if n - i < 6:
            return _INCOMPLETE, None, 0
        plen = buf[i + 1]
        total = 8 + plen
        if n - i < total:
            return _INCOMPLETE, None, 0
        msgid = buf[i + 5]
        sysid, compid = buf[i + 3], buf[i + 4]
        pl_start = i + 6
    else:
        return _NOT_MAGIC, None, 0
    body_end = pl_start + plen
    lay = _LAYOUTS.get(msgid)
    if lay is None:
        # no CRC_EXTRA to check it with: a frame cannot be told from noise
        return _UNKNOWN, None, 0
    extra = _CRC_EXTRA_BYTES.get(msgid)
    if extra is None:
        extra = _CRC_EXTRA_BYTES[msgid] = bytes((lay.crc_extra,))
    crc = _crc(extra, _crc(buf[i + 1 : body_end], 0xFFFF))
    if crc != (buf[body_end] | (buf[body_end + 1] << 8)):
        return _BAD_CRC, None, 0
    payload = bytes(buf[pl_start:body_end])
    full = lay.length
    if plen < full:
        payload += bytes(full - plen)
    elif plen > full:
        payload = payload[:full]
    return _OK, Frame(msgid, sysid, compid, payload), total


def _later_valid_frame(buf: bytes | bytearray, start: int) -> int:
    j = _next_magic(buf, start)
    while j < len(buf):
        if _try_frame(buf, j)[0] == _OK:
            return j
        j = _next_magic(buf, j + 1)
    return -1


def _next_magic(buf: bytes | bytearray, start: int) -> int:
    a = buf.find(b"\xfd", start)
    b = buf.find(b"\xfe", start)
    cands = [x for x in (a, b) if x >= 0]
    return min(cands) if cands else len(buf)


# ---- decoding ---------------------------------------------------------------------------


class Message(NamedTuple):
    name: str
    fields: dict[str, Any]
    sysid: int
    compid: int


def decode(frame: Frame) -> Message:
    """Any common-dialect frame to (name, fields); arrays as tuples, char arrays as str."""
    lay = _LAYOUTS[frame.msgid]
    vals = lay.struct.unpack(frame.payload)
    out: dict[str, Any] = {}
    k = 0
    for fname, n in zip(lay.wire_names, lay.array_lengths, strict=True):
        v = vals[k]
        if n and not isinstance(v, bytes):
            out[fname] = tuple(vals[k : k + n])
            k += n
        else:
            if isinstance(v, bytes):
                v = v.split(b"\x00", 1)[0].decode("ascii", "replace")
            out[fname] = v
            k += 1
    return Message(lay.name, out, frame.sysid, frame.compid)


class ActuatorControls(NamedTuple):
    time_usec: int
    controls: tuple[float, ...]  # 16; motors [0, 1], other outputs [-1, 1]
    mode: int
    flags: int

    @property
    def armed(self) -> bool:
        return bool(self.mode & MODE_FLAG_SAFETY_ARMED)

    @property
    def lockstep(self) -> bool:
        return bool(self.flags & HIL_ACTUATOR_CONTROLS_LOCKSTEP)


_ACT_UNPACK = _L_ACT.struct.unpack
_new_tuple = tuple.__new__


def decode_hil_actuator_controls(payload: bytes) -> ActuatorControls:
    v = _ACT_UNPACK(payload)
    # tuple.__new__ directly: the named tuple's generated __new__ is a Python-level call.
    return _new_tuple(ActuatorControls, (v[0], v[2:18], v[18], v[1]))


class HilSensor(NamedTuple):
    time_usec: int
    acc_frd: tuple[float, float, float]
    gyro_frd: tuple[float, float, float]
    mag_frd_gauss: tuple[float, float, float]
    abs_pressure_hpa: float
    diff_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float
    fields_updated: int
    sensor_id: int


_SENSOR_UNPACK = _L_SENSOR.struct.unpack


def decode_hil_sensor(payload: bytes) -> HilSensor:
    v = _SENSOR_UNPACK(payload)
    return _new_tuple(
        HilSensor, (v[0], v[1:4], v[4:7], v[7:10], v[10], v[11], v[12], v[13], v[14], v[15])
    )
