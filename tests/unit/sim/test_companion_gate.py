"""The plant's lockstep with a companion outside the firmware's loop, and the run's end a fixed
sim time after the companion's (sim/companion_gate.py): real loopback datagrams, a stand-in for
the plant's clock."""

from __future__ import annotations

import socket
import threading

import pytest

from firmware_interface.companion_clock import END, END_TAIL_US, TIME, ClockReport
from sim.companion_gate import DONE_US, CompanionEnded, CompanionGate


class _Clock:
    def __init__(self) -> None:
        self.time_us = 0


@pytest.fixture
def gate():
    g = CompanionGate(40_000, timeout_s=5.0)  # 5 s: a bound on a loopback datagram, not a delay
    yield g
    g.close()


def _tick(gate: CompanionGate, clock: _Clock, t_us: int) -> None:
    clock.time_us = t_us
    gate(clock)  # type: ignore[arg-type]


def test_no_gate_before_the_companion_reports(gate: CompanionGate) -> None:
    clock = _Clock()
    for t in range(0, 1_000_000, 4000):
        _tick(gate, clock, t)
    assert gate.waits == 0 and gate.t_companion_us is None


def test_the_plant_waits_while_more_than_the_lag_ahead(gate: CompanionGate) -> None:
    report = ClockReport(("127.0.0.1", gate.port))
    clock = _Clock()
    report.report(100_000)
    _tick(gate, clock, 140_000)  # 40 ms ahead: within the bound, no wait
    assert gate.waits == 0 and gate.t_companion_us == 100_000
    # 44 ms ahead: the tick waits until the companion reports 104 ms (from another thread,
    # after the gate has started waiting: it cannot have read it before)
    timer = threading.Timer(0.05, report.report, args=(104_000,))
    timer.start()
    _tick(gate, clock, 144_000)
    timer.join()
    assert gate.waits == 1 and gate.timeouts == 0 and gate.t_companion_us == 104_000
    report.done(140_000)
    _tick(gate, clock, 148_000)  # 8 ms ahead of the end: no wait any more
    assert not gate.enabled and gate.end_us == 140_000 and gate.waits == 1
    _tick(gate, clock, 140_000 + END_TAIL_US - 4000)  # the plant runs on for the tail
    with pytest.raises(CompanionEnded) as ended:
        _tick(gate, clock, 140_000 + END_TAIL_US)  # and ends there, whatever the load
    assert (ended.value.end_us, ended.value.t_us) == (140_000, 140_000 + END_TAIL_US)


def test_without_a_lag_only_the_end_is_listened_for() -> None:
    g = CompanionGate(None, timeout_s=5.0)
    try:
        report = ClockReport(("127.0.0.1", g.port))
        clock = _Clock()
        report.report(4000)
        _tick(g, clock, 1_000_000)  # far ahead of the companion: no gating
        report.done(8000)
        _tick(g, clock, 1_004_000)  # the end is 8 ms + 1 s: one tick to go
        with pytest.raises(CompanionEnded):
            _tick(g, clock, 1_008_000)
        assert g.waits == 0 and g.end_us == 8000
    finally:
        g.close()


def test_a_silent_companion_stops_the_gate_after_the_timeout() -> None:
    g = CompanionGate(40_000, timeout_s=0.2)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(TIME.pack(0), ("127.0.0.1", g.port))
        tx.sendto(b"\x00" * 3, ("127.0.0.1", g.port))  # not a time: counted, dropped
        tx.close()
        clock = _Clock()
        for t in range(0, 40_001, 4000):
            _tick(g, clock, t)
        assert g.waits == 0
        _tick(g, clock, 44_000)  # the companion died: one wait of 0.2 s, then no more gating
        _tick(g, clock, 48_000)
        assert (g.waits, g.timeouts, g.enabled, g.malformed) == (1, 1, False, 1)
    finally:
        g.close()


def test_reports_from_a_stranger_or_with_an_impossible_time_are_dropped(
    gate: CompanionGate,
) -> None:
    report = ClockReport(("127.0.0.1", gate.port))
    clock = _Clock()
    report.report(100_000)
    _tick(gate, clock, 120_000)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # a stranger's "done" would end the gating for good, its far-future time would let the
        # plant run ahead: both dropped
        stranger.sendto(END.pack(DONE_US, 100_000), ("127.0.0.1", gate.port))
        stranger.sendto(TIME.pack(110_000), ("127.0.0.1", gate.port))
        stranger.sendto(END.pack(7, 100_000), ("127.0.0.1", gate.port))  # not an end: malformed
        report.report(2**40)  # the companion's own address, but ahead of the plant (120 ms)
        report.report(50_000)  # older than the last report
        report.report(120_000)
        _tick(gate, clock, 124_000)
        assert gate.enabled and gate.t_companion_us == 120_000 and gate.end_us is None
        assert (gate.foreign, gate.bad_time, gate.malformed, gate.waits) == (2, 2, 1, 0)
    finally:
        stranger.close()
