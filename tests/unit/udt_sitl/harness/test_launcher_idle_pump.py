"""The launcher's pump in an idle-priority thread (docs/PERFORMANCE.md): the record tails, the Rerun
logging and the progress line of a pinned lockstep run work in the programs' idle moments.
The main thread must keep its policy (the programs of a later run are its children and would
inherit SCHED_IDLE, which an unprivileged process cannot leave), and whatever goes wrong in the
worker must reach the caller."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any

import pytest

from udt_sitl.harness.launcher import LaunchError, _wait_at_idle_priority

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux-only")


class FakeStack:
    """What _wait_at_idle_priority uses of a Stack: wait() calling on_tick, and stop()."""

    def __init__(self, fail: BaseException | None = None) -> None:
        self.fail = fail
        self.seen: list[tuple[str, int]] = []
        self.stopped = False

    def wait(
        self, timeout_s: float, on_tick: Callable[[], None] | None = None, until: str = ""
    ) -> None:
        for _ in range(3):
            assert on_tick is not None
            on_tick()
        if self.fail is not None:
            raise self.fail

    def stop(self) -> None:
        self.stopped = True


def _policy() -> tuple[str, int]:
    return threading.current_thread().name, os.sched_getscheduler(0)


def test_the_pump_runs_at_idle_priority_and_the_main_thread_keeps_its_own() -> None:
    before = os.sched_getscheduler(0)
    st = FakeStack()
    firsts: list[tuple[str, int]] = []
    _wait_at_idle_priority(
        st,
        10.0,
        lambda: st.seen.append(_policy()),
        "mission",
        first=lambda: firsts.append(_policy()),
    )  # type: ignore[arg-type]
    assert firsts == [("udt-sitl-pump", os.SCHED_IDLE)]  # the recorder opens in the worker
    assert st.seen == [("udt-sitl-pump", os.SCHED_IDLE)] * 3
    assert os.sched_getscheduler(0) == before != os.SCHED_IDLE


def test_an_error_in_the_worker_reaches_the_caller() -> None:
    st = FakeStack(fail=LaunchError("the run did not end within 1 s of wall time"))
    with pytest.raises(LaunchError, match="did not end"):
        _wait_at_idle_priority(st, 1.0, lambda: None, "mission")  # type: ignore[arg-type]
    assert not st.stopped  # an error of the wait itself: the caller's finally stops the stack


def test_a_programs_child_of_the_caller_is_not_idle(tmp_path: Any) -> None:
    # The programs are spawned by the main thread, never by the idle worker.
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    _wait_at_idle_priority(FakeStack(), 1.0, lambda: None, "mission")  # type: ignore[arg-type]
    again = subprocess.run(
        [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert int(out.stdout) == int(again.stdout) != os.SCHED_IDLE
