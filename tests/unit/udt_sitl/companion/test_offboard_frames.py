"""The companion node's hot-path output (issue 6): frames packed without pymavlink message
objects and the records formatted in one write must be the bytes and lines of the reference
paths (``Link.encode`` of the dialect's messages, ``Tap.log_many``)."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_interface.dialects import get_dialect
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case
from firmware_interface.signing import SigningConfig
from firmware_interface.tap import Tap
from udt_sitl.companion.mission import Setpoint, plan_mission
from udt_sitl.companion.observer import WrenchEstimate
from udt_sitl.companion.offboard import OffboardNode

SC = load_case(3)


def _node(tmp_path: Path, autopilot: str, signing: SigningConfig | None = None) -> OffboardNode:
    link = Link("udpin:127.0.0.1:0", source_system=1, source_component=191, signing=signing)
    tap = Tap(tmp_path / "fast.jsonl", source="companion")
    return OffboardNode(
        SC, plan_mission(SC), link, get_dialect(autopilot), autopilot, tap, log=io.StringIO()
    )


def _unsigned(buf: bytes) -> list[bytes]:
    """Each signed MAVLink 2 frame of buf without its 13-byte signature block."""
    out, pos = [], 0
    while pos < len(buf):
        n = 10 + buf[pos + 1] + 2
        out.append(buf[pos : pos + n])
        pos += n + 13
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("signed", [False, True])
def test_step_frames_are_link_encode_bytes(tmp_path: Path, autopilot: str, signed: bool) -> None:
    key = SigningConfig(bytes(range(32))) if signed else None
    node = _node(tmp_path, autopilot, key)
    ref_link = Link("udpin:127.0.0.1:0", source_system=1, source_component=191, signing=key)
    sent: list[bytes] = []
    node.link.send_bytes = sent.append  # type: ignore[method-assign]
    d = node.d
    for k in range(300):  # past a sequence-number wrap (255)
        t_us = 20_000 * (k + 1)
        f = [0.1 * math.sin(k), -2.0 + 1e-3 * k, 3.0]
        m = [0.0, -0.0, 1e-9 * k]
        q = [math.cos(0.01 * k), math.sin(0.01 * k), 0.0, 0.0]
        thrust = 0.3 + 0.001 * k
        fields = d.attitude_target_fields(t_us // 1000, q, thrust)
        node._send_step(
            [
                d.mav.heartbeat_encode(18, 8, 0, 0, 4),
                (250, bytes([49]), d.debug_vect_payload(b"F_EXT", t_us, *f)),
                (250, bytes([49]), d.debug_vect_payload(b"M_EXT", t_us, *m)),
                (82, bytes([49]), d.pack_attitude_target(fields)),
            ]
        )
        ref = b"".join(
            ref_link.encode(msg)
            for msg in (
                d.mav.heartbeat_encode(18, 8, 0, 0, 4),
                d.debug_vect("F_EXT", t_us, f),
                d.debug_vect("M_EXT", t_us, m),
                d.attitude_target(t_us // 1000, q, thrust),
            )
        )
        if signed:
            # the signature block carries each link's clock: compare the frames without it
            assert _unsigned(sent[-1]) == _unsigned(ref)
            assert len(sent[-1]) == len(ref)
        else:
            assert sent[-1] == ref
    assert node.link.counters.sent == 4 * 300


def test_records_are_log_many_lines(tmp_path: Path) -> None:
    node = _node(tmp_path, "px4")
    ref_tap = Tap(tmp_path / "ref.jsonl", source="companion")
    rng = np.random.default_rng(2)
    for k in range(200):
        t_us = 20_000 * (k + 1)
        fe = rng.normal(size=3).tolist()
        if k == 50:
            fe[1] = math.nan  # a non-finite value takes the log_many path
        node.est = WrenchEstimate(t_us, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), tuple(fe), (0, 0, 0))
        node.est_h = None if k % 7 == 0 else node.est
        node.pos_ned = tuple(rng.normal(size=3).tolist())  # type: ignore[assignment]
        node.vel_ned = tuple(rng.normal(size=3).tolist())  # type: ignore[assignment]
        if k == 100:
            node.mission.offset_w = np.array([0.1, -0.2, 0.3])  # mapped at arming from here on
        off = node.mission.offset_w if node.mission.offset_w is not None else np.zeros(3)
        p, v = node.pos_ned, node.vel_ned
        sp = Setpoint(np.array([1.0, 0, 0, 0]), *rng.normal(size=3).tolist(), 0.1, -0.8, 1.5)
        node._record(t_us, sp)
        fh = node.est_h.f_e_n if node.est_h is not None else math.nan
        ref_tap.log_many(
            t_us,
            [
                ("companion/force_des_n", float(sp.force_des_n)),
                ("companion/force_est_n", node.est.f_e_n),
                ("companion/force_est_hybrid_n", fh),
                ("companion/force_est_e", list(fe)),
                ("companion/thrust_sp_n", float(sp.thrust_n)),
                ("companion/thrust_sp_norm", float(sp.thrust_norm)),
                ("companion/roll_sp_rad", float(sp.roll_rad)),
                ("companion/alpha_sp_rad", float(sp.alpha_rad)),
                (
                    "companion/ap/pos_w",
                    [p[0] + float(off[0]), -p[1] + float(off[1]), -p[2] + float(off[2])],
                ),
                ("companion/ap/vel_w", [v[0], -v[1], -v[2]]),
            ],
        )
    node.tap.close()
    ref_tap.close()
    got = (tmp_path / "fast.jsonl").read_text()
    assert got == (tmp_path / "ref.jsonl").read_text()
    assert got.count("\n") == 10 * 200
