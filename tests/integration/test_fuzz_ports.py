"""The fuzz campaign (tools/fuzz_ports.py, issue 13), shortened: 2000 mutated frames per port
instead of the tool's 10^5. Real processes and loopback sockets; the pass criteria are the
tool's own (its docstring): the mission within 2 % of f_E^d, every program exits 0, no kernel
drops, and each program's count of dropped datagrams equal to what pymavlink's parser says of
the same bytes; the plant's truth byte-identical with and without the mutated frames."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.tools import load_tool

pytestmark = pytest.mark.integration

FRAMES = 2000  # per port: every mutation kind a few hundred times, every parsed type dozens


fz = load_tool("fuzz_ports")


def test_the_oracle_tells_dropped_from_accepted() -> None:
    """pymavlink's view, as the campaign uses it: with a key, a frame signed with it and an
    unsigned HEARTBEAT pass; an unsigned command, a wrong key, a flipped bit and a cut do not."""
    from pymavlink.dialects.v20 import common as mav

    key = bytes(range(32))
    signed = mav.MAVLink(None, 1, 1)
    signed.signing.secret_key = key
    signed.signing.sign_outgoing = True
    signed.signing.timestamp = 10**12
    other = mav.MAVLink(None, 1, 1)
    other.signing.secret_key = bytes(32)
    other.signing.sign_outgoing = True
    other.signing.timestamp = 10**12
    plain = mav.MAVLink(None, 1, 1)
    cmd = mav.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)
    hb = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    flipped = bytearray(cmd.pack(plain))
    flipped[12] ^= 0x10
    keep = [cmd.pack(signed), hb.pack(plain)]
    drop = [cmd.pack(plain), cmd.pack(other), bytes(flipped), cmd.pack(plain)[:20]]
    assert fz.expected_dropped(keep, key) == 0
    assert fz.expected_dropped(drop, key) == len(drop)
    assert fz.expected_dropped([cmd.pack(plain)], None) == 0  # unsigned link: a valid frame


def test_the_mutator_is_seeded_and_covers_every_kind_and_type() -> None:
    types = fz.parsed_types()
    assert "SET_ATTITUDE_TARGET" in types["autopilot"] and "HIGHRES_IMU" in types["companion"]
    a = fz.Mutator(types["autopilot"], 5)
    b = fz.Mutator(types["autopilot"], 5)
    fa = [a.frame() for _ in range(500)]
    assert fa == [b.frame() for _ in range(500)]
    assert {k for _, _, k in fa} == set(fz.MUTATIONS)
    assert {n for _, n, _ in fa} == set(types["autopilot"])


def test_every_port_of_the_stack_survives_and_counts_the_fuzz(tmp_path: Path) -> None:
    rep = fz.fuzz_stack(FRAMES, 1, 3, tmp_path / "stack")
    assert rep["ok"], rep["failures"]
    assert set(rep["ports"]) == {"companion", "autopilot_offboard", "autopilot_gcs", "plant_clock"}
    for info in rep["ports"].values():
        assert info["delivered"] == FRAMES and info["counted"] == info["expected_dropped"]


def test_the_plant_links_survive_and_count_the_fuzz(tmp_path: Path) -> None:
    rep = fz.fuzz_plant(FRAMES, 1, tmp_path / "plant")
    assert rep["ok"], rep["failures"]
    assert rep["px4"]["counted"] >= FRAMES and rep["ardupilot"]["counted"] == FRAMES - 1
