"""Sharing a CPU in lockstep (docs/PERFORMANCE.md): on 2 CPUs the plant and the autopilot have one
each and the companion none; its ~0.3 ms control step (one per 20 ms of sim time) would hold up
the next tick of whichever program it shares a CPU with, and the plant needs the autopilot's
answer within one tick. With ``--share-cpu`` the companion yields
between the stages of the step. These tests check the wiring and that the yields change no
output; the end-to-end determinism test (pinned, so yielding, against unpinned, so not) checks
that a whole run stays the same.
"""

from __future__ import annotations

import io
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

import udt_sitl.harness.launcher as launcher
from firmware_interface.dialects import get_dialect
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case
from firmware_interface.tap import Tap
from udt_sitl.companion.mission import plan_mission
from udt_sitl.companion.offboard import OffboardNode, build_parser

SC = load_case(3)


def _node(tmp_path: Path, name: str) -> tuple[OffboardNode, list[bytes]]:
    link = Link("udpin:127.0.0.1:0", source_system=1, source_component=191)
    tap = Tap(tmp_path / f"{name}.jsonl", source="companion")
    node = OffboardNode(
        SC, plan_mission(SC), link, get_dialect("px4"), "px4", tap, log=io.StringIO()
    )
    sent: list[bytes] = []
    node.link.send_bytes = sent.append  # type: ignore[method-assign,assignment]
    return node, sent


def test_a_step_yields_between_its_stages_and_sends_the_same(tmp_path: Path) -> None:
    plain, sent_plain = _node(tmp_path, "plain")
    shared, sent_shared = _node(tmp_path, "shared")
    calls = [0]

    def count() -> None:
        calls[0] += 1

    shared.yield_cpu = count
    rng = np.random.default_rng(3)
    steps = 200
    for k in range(steps):
        acc = (0.05 * rng.standard_normal(), 0.05 * rng.standard_normal(), -9.81)
        gyr = tuple(1e-3 * rng.standard_normal(3))
        for n in (plain, shared):
            n.step(20_000 * (k + 1), acc, gyr)
    # five stage ends a step: observer input, Kalman update, hybrid update + telemetry, mission,
    # frames sent (the record follows); the receive loop yields once more before the dispatch
    assert calls[0] == 5 * steps
    assert sent_shared == sent_plain and len(sent_plain) == steps
    plain.tap.close()
    shared.tap.close()
    a = (tmp_path / "plain.jsonl").read_text()
    assert a and a == (tmp_path / "shared.jsonl").read_text()


def test_share_cpu_is_a_flag_of_udt_offboard() -> None:
    p = build_parser()
    assert p.parse_args(["--connect", "udpin:127.0.0.1:0", "--share-cpu"]).share_cpu
    assert not p.parse_args(["--connect", "udpin:127.0.0.1:0"]).share_cpu


@pytest.mark.parametrize(
    ("plan", "realtime", "expect"),
    [
        ({"plant": 0, "autopilot": 1}, False, True),  # 2 CPUs: the companion has none
        ({"plant": 0, "autopilot": 1, "companion": 2}, False, False),  # a CPU of its own
        ({}, False, False),  # unpinned (--no-pin, or 1 CPU)
        ({"plant": 0, "autopilot": 1}, True, False),  # realtime: no plan
    ],
)
def test_the_launcher_asks_for_it_only_when_the_cpu_is_shared(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    plan: dict[str, int],
    realtime: bool,
    expect: bool,
) -> None:
    monkeypatch.setattr(launcher, "cpu_plan", lambda: dict(plan))
    st = launcher.Stack(SC, tmp_path, realtime=realtime)
    argvs: dict[str, list[str]] = {}
    monkeypatch.setattr(st, "_spawn", lambda name, argv, cwd=None: argvs.setdefault(name, argv))
    st._start_companion()
    assert ("--share-cpu" in argvs["companion"]) is expect


def test_cpu_plan() -> None:
    assert launcher.cpu_plan({0}) == {}
    assert launcher.cpu_plan({2, 5}) == {"plant": 2, "autopilot": 5}
    assert launcher.cpu_plan({0, 1, 2, 3}) == {"plant": 0, "autopilot": 1, "companion": 2}


def test_programs_share_the_launchers_session_in_their_own_process_group(tmp_path: Path) -> None:
    # The yields only reach the autopilot when both are in one scheduling group: with
    # CONFIG_SCHED_AUTOGROUP that is one session. stop() still signals each program's group.
    st = launcher.Stack(SC, tmp_path)
    prog = st._spawn("plant", [sys.executable, "-c", "import signal; signal.pause()"])
    try:
        pid = prog.pid
        assert os.getsid(pid) == os.getsid(0)
        assert os.getpgid(pid) == pid != os.getpgid(0)
    finally:
        st.stop(grace_s=5.0)
    assert prog.returncode == -signal.SIGTERM
