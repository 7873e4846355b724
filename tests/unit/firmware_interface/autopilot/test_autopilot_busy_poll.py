"""The autopilot's busy-poll for the next HIL_SENSOR (``autopilot.sim_busy_polls``, issue 6).

In pipelined companion lockstep the autopilot reads the simulator link up to ``sim_busy_polls``
times, each read after a ``sched_yield``, before it sleeps in ``select()``. What is checked
here, with a scripted simulator link: a sample that arrives within the budget is read without a
sleep; the budget bounds the spin (a silent plant costs that many reads, then a sleep, every
wake-up); 0 sleeps at once; and outside the pipelined companion lockstep nothing spins. That
the poll changes no output is checked end to end by ``test_which_tick_a_companion_answer_
applies_from`` (with and without polls) and ``test_same_seed_same_run``.
"""

from __future__ import annotations

import io
import select
import socket
from typing import Any

import pytest

from firmware_interface.autopilot import loop as loop_module
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.sim_side import SimClosedError
from firmware_interface.scenario import ScenarioError, load_case


class ScriptedSim:
    """A simulator link whose reads return nothing ``empty`` times, then end the run."""

    def __init__(self, empty: int) -> None:
        self.a, self.b = socket.socketpair()  # a real fd for select(); never readable
        self.empty = empty
        self.reads = 0

    def fileno(self) -> int:
        return self.a.fileno()

    def read(self) -> list[Any]:
        self.reads += 1
        if self.reads > self.empty:
            raise SimClosedError("scripted end")  # the sample "arrived": the test's run ends
        return []

    def close(self) -> None:
        self.a.close()
        self.b.close()


def run_scripted(
    monkeypatch: pytest.MonkeyPatch, polls: int, empty: int, pipelined: bool = True
) -> tuple[ScriptedSim, int, int]:
    sc = load_case(3).override({"autopilot.sim_busy_polls": polls})
    ap = Autopilot(sc, lockstep_companion=True, out=io.StringIO())
    ap.companion_active = pipelined  # as after the rendezvous with the companion
    sim = ScriptedSim(empty)
    sleeps = [0]
    yields = [0]
    real_select = select.select

    def counting_select(r: Any, w: Any, x: Any, timeout: float) -> Any:
        sleeps[0] += 1
        return real_select(r, w, x, 0.0)  # never actually wait: the script drives the reads

    def counting_yield() -> None:
        yields[0] += 1

    monkeypatch.setattr(loop_module.select, "select", counting_select)
    monkeypatch.setattr(loop_module.os, "sched_yield", counting_yield, raising=False)
    assert loop_module.serve(ap, sim) == 0  # type: ignore[arg-type]
    return sim, sleeps[0], yields[0]


def test_a_sample_within_the_budget_is_read_without_a_sleep(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the first read and 9 polls find nothing, the 11th read gets the sample
    sim, sleeps, yields = run_scripted(monkeypatch, polls=100, empty=10)
    assert sim.reads == 11
    assert sleeps == 0
    assert yields == 10  # one sched_yield before each poll: the companion gets the CPU


def test_the_budget_bounds_the_spin(monkeypatch: pytest.MonkeyPatch) -> None:
    # a silent plant: 1 read + 5 polls, then a sleep in select(), then again
    sim, sleeps, yields = run_scripted(monkeypatch, polls=5, empty=13)
    # each pass: a read, 5 polls, a sleep (nothing readable). Passes 1 and 2 make reads 1-12;
    # pass 3 reads the 13th (empty) and its first poll the 14th, which ends the run
    assert sim.reads == 14
    assert sleeps == 2
    assert yields == 5 + 5 + 1


def test_zero_polls_sleeps_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    sim, sleeps, yields = run_scripted(monkeypatch, polls=0, empty=3)
    assert (sim.reads, sleeps, yields) == (4, 3, 0)


def test_no_spin_outside_the_pipelined_companion_lockstep(monkeypatch: pytest.MonkeyPatch) -> None:
    # not pipelined (no companion yet, a realtime run, --lockstep exact): select() first, and
    # the simulator link is read only when select() reports it readable (here: every time)
    sc = load_case(3)
    ap = Autopilot(sc, lockstep_companion=True, out=io.StringIO())
    sim = ScriptedSim(empty=2)
    sleeps = [0]
    yields = [0]

    def readable_select(r: Any, w: Any, x: Any, timeout: float) -> Any:
        sleeps[0] += 1
        return ([sim.fileno()], [], [])

    def counting_yield() -> None:
        yields[0] += 1

    monkeypatch.setattr(loop_module.select, "select", readable_select)
    monkeypatch.setattr(loop_module.os, "sched_yield", counting_yield, raising=False)
    assert ap.companion_active is False
    assert loop_module.serve(ap, sim) == 0  # type: ignore[arg-type]
    assert (sim.reads, sleeps[0], yields[0]) == (3, 3, 0)


def test_the_budget_is_a_scenario_value_with_a_range() -> None:
    sc = load_case(3)
    assert sc.autopilot.sim_busy_polls == 100
    with pytest.raises(ScenarioError, match=r"autopilot\.sim_busy_polls = -1 .*\[0, 100000\]"):
        sc.override({"autopilot.sim_busy_polls": -1})
    with pytest.raises(ScenarioError, match=r"autopilot\.sim_busy_polls .*integer"):
        sc.override({"autopilot.sim_busy_polls": 2.5})
