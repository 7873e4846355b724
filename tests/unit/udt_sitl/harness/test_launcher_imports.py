"""The launcher checks a pose (the model, the mission plan) and writes the summary before and
after the three programs run; it must not pay the companion's own imports for that.

filterpy imports its whole package, scipy.stats included (about 1 s on a 2-core machine): the
companion needs it for its Kalman observer, the launcher does not. Importing it in the launcher
added that second to every `udt-sitl run` before any program started (4.6 s -> 3.4 s for case 3,
docs/PERFORMANCE.md). A fact about module dependencies, checked in a fresh interpreter.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_pose_checks_and_summary_do_not_import_filterpy() -> None:
    code = textwrap.dedent(
        """
        import sys
        from firmware_interface.scenario import load_case
        from udt_sitl.harness.launcher import apply_overrides, desired_pose
        from udt_sitl.companion.mission import plan_mission
        from udt_sitl.harness.summary import summarize

        s = apply_overrides(load_case(3), beta_deg=45.0, roll_deg=10.0)
        desired_pose(s)
        plan_mission(s)
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("filterpy", "pybullet", "rerun"))
        assert not heavy, heavy
        assert "scipy.stats" not in sys.modules
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_the_companion_still_imports_filterpy() -> None:
    # Not vacuous: the observer is where filterpy comes in, so the check above can fail.
    code = "import sys, udt_sitl.companion.observer; assert 'filterpy.kalman' in sys.modules"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
