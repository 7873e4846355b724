"""The companion runs on the base install (pymavlink, numpy, scipy, filterpy): it must never
import PyBullet or Rerun (pyproject.toml extras ``sim`` / ``viz``; ARCHITECTURE.md "Packages").

Each check runs in a fresh interpreter with a ``sys.meta_path`` finder that makes those
imports fail, as on a companion computer without the extras.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        BLOCKED = ("pybullet", "pybullet_data", "rerun", "rerun_sdk", "sim")

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.BLOCKED:
                raise ImportError(f"{name} is not part of the base install")
            return None

    sys.meta_path.insert(0, Block())
    """
)

COMPANION_MODULES = (
    "udt_sitl.companion.offboard",
    "udt_sitl.companion.observer",
    "udt_sitl.companion.controller",
    "udt_sitl.companion.mission",
    "udt_sitl.companion.thrust",
    "udt_sitl.companion.model",
)


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", BLOCKER + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_blocker_really_blocks() -> None:
    # Not vacuous: with the finder in place, importing pybullet fails.
    r = _run("import pybullet\n")
    assert r.returncode != 0 and "not part of the base install" in r.stderr


@pytest.mark.parametrize("module", COMPANION_MODULES)
def test_companion_module_imports_without_extras(module: str) -> None:
    r = _run(
        f"""
        import importlib, sys
        importlib.import_module({module!r})
        bad = [m for m in sys.modules if m.split('.')[0] in ('pybullet', 'rerun', 'sim')]
        assert not bad, bad
        """
    )
    assert r.returncode == 0, r.stderr


def test_udt_offboard_help_without_extras() -> None:
    r = _run(
        """
        import sys
        from udt_sitl.companion.offboard import main
        try:
            main(["--help"])
        except SystemExit as exc:
            sys.exit(exc.code)
        """
    )
    assert r.returncode == 0, r.stderr
    assert "--connect" in r.stdout and "--autopilot" in r.stdout


def test_udt_offboard_refusal_without_extras(tmp_path) -> None:
    # The whole planning path (scenario, model, mission) runs too: a singular pose is refused
    # with exit status 2 and one line saying why, before any link is opened.
    scen = tmp_path / "singular.toml"
    scen.write_text('base = "case3"\n[mission]\nroll_deg = -59.9\n')
    r = _run(
        f"""
        import sys
        from udt_sitl.companion.offboard import main
        sys.exit(main(["--connect", "udpin:127.0.0.1:0", "--scenario", {str(scen)!r}]))
        """
    )
    assert r.returncode == 2, r.stderr
    assert "singularity" in r.stderr and len(r.stderr.strip().splitlines()) == 1
