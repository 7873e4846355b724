"""PX4 simulator-protocol messages over the project's MAVLink codec (PROTOCOLS.md section 1).

Both sides of the PX4 simulator interface use this module: the plant (``sim.bridge``) encodes
HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION and decodes HIL_ACTUATOR_CONTROLS; the simulated
autopilot decodes the sensors and encodes the actuator controls.

Why hand-written packers: these messages go out 250 times a sim second and pymavlink's
generic ``pack`` path costs tens of microseconds each. The packers here take their wire layout
(struct format, field order, CRC_EXTRA) from pymavlink's generated ``common`` dialect at import
time and frame them through ``firmware_interface.mavlink.codec.frame``, so they produce the same
bytes as pymavlink (``tests/unit/firmware_interface/test_px4_sim_codec.py`` checks it byte for
byte) without repeating any number by hand.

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
- ``FrameParser``: ``feed(data) -> list[Frame]``, the codec's ``Parser`` delivering frames:
  checks CRC for every message of the common dialect, resynchronises on garbage by the codec's
  rule, counts what it dropped (``bad_crc``, ``garbage_bytes``, ``garbage_runs``,
  ``unknown_msgid``), never raises on bad input. Accepts MAVLink 1 and 2, signed or not
  (signatures are not checked on this link: PX4 does not sign it).
- ``decode(frame)`` -> a ``Message`` (message name plus a dict of fields, arrays as tuples);
  fast paths ``decode_hil_actuator_controls`` and ``decode_hil_sensor`` return named tuples.

Frames: every vector here is on the wire, so NED / FRD (PROTOCOLS.md).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntFlag
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as _mav

from firmware_interface.mavlink.codec import CRC_EXTRA, Parser
from firmware_interface.mavlink.codec import frame as _frame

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

_L_SENSOR = _BY_NAME["HIL_SENSOR"]
_L_GPS = _BY_NAME["HIL_GPS"]
_L_STATE_Q = _BY_NAME["HIL_STATE_QUATERNION"]
_L_ACT = _BY_NAME["HIL_ACTUATOR_CONTROLS"]
_L_NVF = _BY_NAME["NAMED_VALUE_FLOAT"]


class MavlinkPacker:
    """MAVLink 2 frames from one (sysid, compid), with one running sequence number."""

    def __init__(self, sysid: int = 1, compid: int = 200) -> None:
        self.sysid = sysid
        self.compid = compid
        self.seq = 0

    # -- the generic path (any common-dialect message) --
    def frame(self, layout: _Layout, payload: bytes) -> bytes:
        """Frame one payload (full length): MAVLink 2 trailing-zero truncation, header, CRC."""
        return self._frame(layout.msgid, CRC_EXTRA[layout.msgid], payload)

    def _frame(self, msgid: int, crc_extra: bytes, payload: bytes) -> bytes:
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        return _frame(msgid, crc_extra, payload, seq, self.sysid, self.compid)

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
        return self._frame(_L_SENSOR.msgid, _X_SENSOR, payload)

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
        return self._frame(_L_GPS.msgid, _X_GPS, payload)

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
        return self._frame(_L_STATE_Q.msgid, _X_STATE_Q, payload)

    def hil_actuator_controls(
        self, time_usec: int, controls: tuple[float, ...] | list[float], mode: int, flags: int
    ) -> bytes:
        if len(controls) != 16:
            raise ValueError(f"HIL_ACTUATOR_CONTROLS needs 16 controls, got {len(controls)}")
        payload = _L_ACT.struct.pack(time_usec, flags, *controls, mode)
        return self._frame(_L_ACT.msgid, _X_ACT, payload)

    def named_value_float(self, time_boot_ms: int, name: bytes, value: float) -> bytes:
        return self._frame(_L_NVF.msgid, _X_NVF, _NVF_PACK(time_boot_ms, value, name))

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


_X_SENSOR = CRC_EXTRA[_L_SENSOR.msgid]
_X_GPS = CRC_EXTRA[_L_GPS.msgid]
_X_STATE_Q = CRC_EXTRA[_L_STATE_Q.msgid]
_X_ACT = CRC_EXTRA[_L_ACT.msgid]
_X_NVF = CRC_EXTRA[_L_NVF.msgid]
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


_PAD = [bytes(k) for k in range(256)]  # zero padding by length (a payload is < 256 bytes)


def _frame_decoder(msgid: int) -> tuple[bytes, Any] | None:
    """The codec's Decoder of msgid delivering a Frame (payload zero-padded to full length)."""
    lay = _LAYOUTS.get(msgid)
    if lay is None:
        return None
    full = lay.length

    def decode(buf: bytes, i: int, hlen: int, mlen: int, _n: int, hd: Any, *_: Any) -> Frame:
        start = i + hlen
        payload = buf[start : start + mlen]
        if mlen < full:  # MAVLink 2 trailing-zero truncation undone
            payload += _PAD[full - mlen]
        elif mlen > full:  # a newer dialect's extensions: not ours
            payload = payload[:full]
        return Frame(msgid, hd[5], hd[6], payload)

    return CRC_EXTRA[msgid], decode


class FrameParser(Parser):
    """The codec's parser delivering `Frame`s of the common dialect, for a stream: counts
    frames, bad_crc, garbage_bytes, garbage_runs and unknown_msgid by the codec's resync rule
    (firmware_interface.mavlink.codec), never raises on bad input."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__(_frame_decoder)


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


def decode_hil_actuator_controls(payload: bytes) -> ActuatorControls:
    v = _ACT_UNPACK(payload)
    return ActuatorControls(v[0], v[2:18], v[18], v[1])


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
    return HilSensor(v[0], v[1:4], v[4:7], v[7:10], v[10], v[11], v[12], v[13], v[14], v[15])
