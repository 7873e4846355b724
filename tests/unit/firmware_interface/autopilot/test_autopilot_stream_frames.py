"""The offboard streams framed from flat wire tuples are the bytes ``Link.encode`` gives for the
pymavlink messages PX4's streams are (PROTOCOLS.md section 2; MAVLink 2 serialization).

Each tick's datagram of ``OffboardServer.tick`` is compared byte for byte with the frames a
second link with the same identity encodes from the messages built the pymavlink way, on an
unsigned and a signed link, across the 8-bit sequence wrap, with queued messages (STATUSTEXT,
the relayed ARM_JOINT) first.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.autopilot import offboard_api as oa
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.synthetic import SyntheticPlant
from firmware_interface.frames import ned_to_geodetic
from firmware_interface.mavlink import Link
from firmware_interface.px4_sim import FrameParser, MavlinkPacker, decode, decode_hil_sensor
from firmware_interface.scenario import load_case
from firmware_interface.signing import SigningConfig

_STREAMS = (
    oa.M_HEARTBEAT,
    oa.M_ATTITUDE,
    oa.M_ATTITUDE_QUATERNION,
    oa.M_LOCAL_POSITION_NED,
    oa.M_GLOBAL_POSITION_INT,
    oa.M_ATTITUDE_TARGET,
    oa.M_ACTUATOR_OUTPUT_STATUS,
    oa.M_HIGHRES_IMU,
)
_TICK_US = 4000


@pytest.fixture
def flying() -> Iterator[Autopilot]:
    """An autopilot fed 2 s of synthetic sensors (non-trivial estimates, GPS, truth)."""
    sc = load_case(3)
    ap = Autopilot(sc)
    pl = SyntheticPlant(sc, seed=3)
    pl.f_ext_ned[:] = (0.3, -0.2, 0.0)  # a push: non-zero velocities and tilt
    fp = FrameParser()
    for _ in range(500):
        for f in fp.feed(b"".join(pl.frames())):
            ap.handle_frame(f)
        pl.step([0.3, 0.31, 0.29, 0.3])
    yield ap
    ap.close()


def _reference(srv: oa.OffboardServer, k: int) -> Any:
    """The stream message as the pymavlink builders made it before the flat-tuple path."""
    ap = srv.ap
    q, w = ap.att.q, ap.att.omega_frd
    p, v = ap.pos.pos, ap.pos.vel
    if k == oa.M_ATTITUDE:
        r, pi, y = ap.euler()
        return mav.MAVLink_attitude_message(ap.t_ms, r, pi, y, w[0], w[1], w[2])
    if k == oa.M_ATTITUDE_QUATERNION:
        return mav.MAVLink_attitude_quaternion_message(
            ap.t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
        )
    if k == oa.M_LOCAL_POSITION_NED:
        return mav.MAVLink_local_position_ned_message(ap.t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
    if k == oa.M_GLOBAL_POSITION_INT:
        lat, lon, alt = ned_to_geodetic(p, *ap.pos.home)
        hdg = round(math.degrees(ap.euler()[2]) % 360.0 * 100) % 36000
        return mav.MAVLink_global_position_int_message(
            ap.t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
            int((ap.home_ned[2] - p[2]) * 1000),
            oa._i16(v[0] * 100), oa._i16(v[1] * 100), oa._i16(v[2] * 100), hdg,
        )  # fmt: skip
    if k == oa.M_ACTUATOR_OUTPUT_STATUS:
        return mav.MAVLink_actuator_output_status_message(
            ap.t_us, (1 << 16) - 1, [*ap.controls, *([0.0] * 16)]
        )
    if k == oa.M_HIGHRES_IMU:
        s, a = ap.last_sensor, ap.acc_frd
        assert s is not None
        m = s.mag_frd_gauss
        return mav.MAVLink_highres_imu_message(
            ap.t_us, a[0], a[1], a[2], w[0], w[1], w[2], m[0], m[1], m[2],
            s.abs_pressure_hpa, s.diff_pressure_hpa, s.pressure_alt_m, s.temperature_c,
            0x1FFF, 0,
        )  # fmt: skip
    return srv._builders[k]()  # HEARTBEAT, ATTITUDE_TARGET: still pymavlink-built


def _fixed_signing_clock(link: Link) -> None:
    # The signature's timestamp is wall-clock based; both links must stamp alike to compare:
    # a clock stopped ahead of both links' start, so each signs T, T + 1, ...
    class _Stopped:
        def now(self) -> int:
            return 10**14

    link._sign_clock = _Stopped()


@pytest.mark.parametrize("signed", [False, True])
def test_tick_datagram_is_link_encode_of_the_pymavlink_messages(
    flying: Autopilot, signed: bool
) -> None:
    ap = flying
    sink = Link("udpin:127.0.0.1:0")
    url = f"udpout:127.0.0.1:{sink.local_address[1]}"
    sig = SigningConfig(bytes(range(32)), link_id=3) if signed else None
    link = Link(url, source_system=1, source_component=1, signing=sig)
    ref = Link(url, source_system=1, source_component=1, signing=sig)
    if signed:
        _fixed_signing_clock(link)
        _fixed_signing_clock(ref)
    srv = oa.OffboardServer(ap, link, {k: 250.0 for k in _STREAMS}, "t")
    sent: list[bytes] = []
    link.send_bytes = sent.append  # type: ignore[method-assign, assignment]
    # 250 - 8 frames a tick: the sequence wraps in the second tick
    link.mav.seq = ref.mav.seq = 250
    t0 = ap.t_us
    for n in range(3):
        t = t0 + n * _TICK_US
        ap.t_us, ap.t_ms = t, t // 1000
        relay = mav.MAVLink_named_value_float_message(ap.t_ms, b"ARM_JOINT", -0.25 * n)
        queued: list[Any] = [mav.MAVLink_statustext_message(6, b"tick %d" % n, 0, 0)]
        srv.status_text(f"tick {n}")
        srv.pending.append((oa.W_NAMED_VALUE_FLOAT, (ap.t_ms, -0.25 * n, b"ARM_JOINT")))
        queued.append(relay)
        assert srv.tick(t)  # HIGHRES_IMU went out
        expected = [ref.encode(m) for m in queued]
        expected += [ref.encode(_reference(srv, k)) for k in sorted(_STREAMS, key=_imu_last)]
        assert sent[-1] == b"".join(expected), f"tick {n}"
        assert len(expected) == 10
    assert link.mav.seq == ref.mav.seq == (250 + 30) & 0xFF
    assert link.counters.sent == 30
    for lk in (sink, link, ref):
        lk.close()


def _imu_last(k: int) -> tuple[bool, int]:
    return (k == oa.M_HIGHRES_IMU, k)


def test_request_message_builds_the_same_pymavlink_message(flying: Autopilot) -> None:
    """MAV_CMD_REQUEST_MESSAGE and signed links get pymavlink messages from the flat tuples."""
    sink = Link("udpin:127.0.0.1:0")
    link = Link(f"udpout:127.0.0.1:{sink.local_address[1]}")
    srv = oa.OffboardServer(flying, link, oa.ONBOARD_RATES_HZ, "t")
    for k in (oa.M_ATTITUDE, oa.M_LOCAL_POSITION_NED, oa.M_HIGHRES_IMU, oa.M_GLOBAL_POSITION_INT):
        got, want = srv._builders[k](), _reference(srv, k)
        assert type(got) is type(want)
        assert got.to_dict() == want.to_dict()
    sink.close()
    link.close()


def test_plant_frames_unpack_as_px4_sim_decodes_them() -> None:
    """HIL_SENSOR, HIL_GPS and ARM_JOINT read with the autopilot's own struct unpackers give
    what px4_sim's decoders give (the values the estimator and the relay used before)."""
    sc = load_case(3)
    ap = Autopilot(sc)
    pl = SyntheticPlant(sc, seed=4)
    fp = FrameParser()
    pk = MavlinkPacker(1, 200)
    gps = sensors = 0
    for k in range(60):
        blob = b"".join(pl.frames()) + pk.named_value_float(k, b"ARM_JOINT", 0.01 * k - 0.2)
        for f in fp.feed(blob):
            ap.handle_frame(f)
            if f.msgid == mav.MAVLINK_MSG_ID_HIL_SENSOR:
                assert ap.last_sensor == decode_hil_sensor(f.payload)
                sensors += 1
            elif f.msgid == mav.MAVLINK_MSG_ID_HIL_GPS:
                assert ap.last_gps == decode(f).fields
                gps += 1
            elif f.msgid == mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
                w, flat = ap.relay[-1]
                assert ap.arm_joint_rad == decode(f).fields["value"]
                assert w.message(flat).pack(
                    mav.MAVLink(None)
                ) == mav.MAVLink_named_value_float_message(
                    ap.t_ms, b"ARM_JOINT", decode(f).fields["value"]
                ).pack(mav.MAVLink(None))
        pl.step([0.0] * 4)
    assert sensors == 60 and gps >= 2 and len(ap.relay) == 60
    ap.close()
