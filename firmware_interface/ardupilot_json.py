"""ArduPilot SITL JSON backend codec (PROTOCOLS.md section 3; ArduPilot SIM_JSON.cpp).

ArduPilot sends binary servo packets over UDP; the physics side answers each new packet with
one JSON object framed as "\\n{...}\\n". ArduPilot's parser finds ``"key":`` and reads the value
right after the colon, so the reply is written compactly (no spaces), which
``build_reply`` does without ``json.dumps`` (it is on the per-frame path).

Frames: NED world, FRD body, quaternion (w, x, y, z) NED -> FRD.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import NamedTuple

__all__ = [
    "MAGIC_16",
    "MAGIC_32",
    "MalformedPacketError",
    "ServoPacket",
    "build_reply",
    "build_servo_packet",
    "parse_servo_packet",
    "pwm_to_motor",
    "pwm_to_servo",
]

MAGIC_16 = 18458
MAGIC_32 = 29569
_S16 = struct.Struct("<HHI16H")
_S32 = struct.Struct("<HHI32H")


#: ArduPilot's slowest main loop (SCHED_LOOP_RATE's range starts at 50 Hz)
MIN_FRAME_RATE_HZ = 50


class MalformedPacketError(ValueError):
    """Bytes that are not an ArduPilot JSON-backend servo packet."""


class ServoPacket(NamedTuple):
    frame_rate: int  # Hz, the loop rate the physics should step at
    frame_count: int
    pwm: tuple[int, ...]  # 16 or 32 values, us


def parse_servo_packet(data: bytes) -> ServoPacket:
    """A 16-channel (40 bytes, magic 18458) or 32-channel (72 bytes, magic 29569) packet."""
    if len(data) < 2:
        raise MalformedPacketError(f"servo packet too short ({len(data)} bytes)")
    magic = data[0] | (data[1] << 8)
    if magic == MAGIC_16:
        st = _S16
    elif magic == MAGIC_32:
        st = _S32
    else:
        raise MalformedPacketError(f"unknown servo packet magic {magic} ({len(data)} bytes)")
    if len(data) != st.size:
        raise MalformedPacketError(
            f"servo packet with magic {magic} must be {st.size} bytes, got {len(data)}"
        )
    v = st.unpack(data)
    if v[1] < MIN_FRAME_RATE_HZ:
        # a frame advances the world 1 / frame_rate s: a slower rate is a jump in sim time
        raise MalformedPacketError(
            f"servo packet with frame_rate {v[1]} (at least {MIN_FRAME_RATE_HZ} Hz)"
        )
    return ServoPacket(v[1], v[2], v[3:])


def build_servo_packet(frame_rate: int, frame_count: int, pwm: Sequence[int]) -> bytes:
    """What ArduPilot sends (tests and ArduPilot-side tools): 16 or 32 channels."""
    if len(pwm) == 16:
        return _S16.pack(MAGIC_16, frame_rate, frame_count, *pwm)
    if len(pwm) == 32:
        return _S32.pack(MAGIC_32, frame_rate, frame_count, *pwm)
    raise ValueError(f"a servo packet has 16 or 32 channels, got {len(pwm)}")


def pwm_to_motor(pwm: int) -> float:
    """1000..2000 us -> motor command 0..1 (clamped; 0 or garbage stops the rotor)."""
    c = (pwm - 1000) * 0.001
    return 0.0 if c < 0.0 else (1.0 if c > 1.0 else c)


def pwm_to_servo(pwm: int) -> float:
    """1000..2000 us -> servo command -1..1 (clamped; 0 = no output -> centre)."""
    if pwm <= 0:
        return 0.0
    c = (pwm - 1500) * 0.002
    return -1.0 if c < -1.0 else (1.0 if c > 1.0 else c)


def _num(x: float) -> str:
    if math.isfinite(x):
        return repr(float(x))
    raise ValueError(f"non-finite value {x!r} in a JSON reply")


def build_reply(
    timestamp_s: float,
    gyro_frd: Sequence[float],
    accel_frd: Sequence[float],
    pos_ned: Sequence[float],
    vel_ned: Sequence[float],
    quat_ned_frd: Sequence[float],
) -> bytes:
    """The state reply, compact JSON framed by newlines (PROTOCOLS.md section 3)."""
    g, a, p, v, q = gyro_frd, accel_frd, pos_ned, vel_ned, quat_ned_frd
    n = _num
    return (
        f'\n{{"timestamp":{n(timestamp_s)},"imu":{{"gyro":[{n(g[0])},{n(g[1])},{n(g[2])}],'
        f'"accel_body":[{n(a[0])},{n(a[1])},{n(a[2])}]}},'
        f'"position":[{n(p[0])},{n(p[1])},{n(p[2])}],'
        f'"velocity":[{n(v[0])},{n(v[1])},{n(v[2])}],'
        f'"quaternion":[{n(q[0])},{n(q[1])},{n(q[2])},{n(q[3])}]}}\n'
    ).encode()
