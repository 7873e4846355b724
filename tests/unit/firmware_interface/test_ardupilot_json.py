"""ArduPilot JSON backend codec (firmware_interface.ardupilot_json; PROTOCOLS.md section 3)."""

from __future__ import annotations

import json
import struct

import pytest

from firmware_interface.ardupilot_json import (
    MAGIC_16,
    MAGIC_32,
    MalformedPacketError,
    build_reply,
    build_servo_packet,
    parse_servo_packet,
    pwm_to_motor,
    pwm_to_servo,
)


def test_parse_16_and_32_channel_packets() -> None:
    pwm16 = list(range(1000, 1016))
    raw = struct.pack("<HHI16H", 18458, 400, 7, *pwm16)  # the layout of SIM_JSON.cpp
    assert len(raw) == 40 and build_servo_packet(400, 7, pwm16) == raw
    p = parse_servo_packet(raw)
    assert (p.frame_rate, p.frame_count, p.pwm) == (400, 7, tuple(pwm16))
    pwm32 = list(range(1100, 1132))
    raw32 = struct.pack("<HHI32H", 29569, 1200, 2**32 - 1, *pwm32)
    assert len(raw32) == 72 and MAGIC_16 == 18458 and MAGIC_32 == 29569
    p = parse_servo_packet(raw32)
    assert (p.frame_rate, p.frame_count, len(p.pwm), p.pwm[31]) == (1200, 2**32 - 1, 32, 1131)


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"\x1a",
        b"\x00" * 40,  # wrong magic
        build_servo_packet(400, 1, [1500] * 16)[:-1],  # truncated
        build_servo_packet(400, 1, [1500] * 16) + b"\x00",  # too long
        build_servo_packet(400, 1, [1500] * 32)[:40],  # 32-channel magic, 16-channel size
        build_servo_packet(0, 1, [1500] * 16),  # frame_rate 0: no timestep
    ],
)
def test_malformed_packets_raise_the_typed_error(raw: bytes) -> None:
    with pytest.raises(MalformedPacketError):
        parse_servo_packet(raw)


def test_pwm_mapping() -> None:
    assert pwm_to_motor(1000) == 0.0 and pwm_to_motor(2000) == 1.0 and pwm_to_motor(1500) == 0.5
    assert pwm_to_motor(0) == 0.0 and pwm_to_motor(2200) == 1.0 and pwm_to_motor(900) == 0.0
    assert pwm_to_servo(1000) == -1.0 and pwm_to_servo(2000) == 1.0 and pwm_to_servo(1500) == 0.0
    assert pwm_to_servo(1750) == pytest.approx(0.5) and pwm_to_servo(0) == 0.0


def test_reply_is_compact_framed_json_with_the_required_fields() -> None:
    raw = build_reply(
        1.25,
        (0.1, -0.2, 0.3),
        (0.0, 0.0, -9.80665),
        (1.0, 2.0, -3.0),
        (0.1, 0.2, -0.3),
        (1.0, 0.0, 0.0, 0.0),
    )
    text = raw.decode()
    # "\n{...}\n" framing and no space after ':' or ',' (ArduPilot's key finder reads right
    # after the colon)
    assert text.startswith("\n{") and text.endswith("}\n") and " " not in text
    d = json.loads(text)
    assert d == json.loads(json.dumps(d, separators=(",", ":")))
    assert d["timestamp"] == 1.25
    assert d["imu"] == {"gyro": [0.1, -0.2, 0.3], "accel_body": [0.0, 0.0, -9.80665]}
    assert d["position"] == [1.0, 2.0, -3.0] and d["velocity"] == [0.1, 0.2, -0.3]
    assert d["quaternion"] == [1.0, 0.0, 0.0, 0.0]
    for key in ("timestamp", "gyro", "accel_body", "position", "velocity", "quaternion"):
        assert f'"{key}":' in text


def test_reply_refuses_non_finite_values() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        build_reply(0.1, (float("nan"), 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (1, 0, 0, 0))
