"""Path errors of `udt-sitl run` (issue 13 item 4): one line on stderr and exit 2, never a
traceback, and nothing started; a second run on a folder in use is refused the same way."""

from __future__ import annotations

import fcntl
from pathlib import Path

import pytest

from udt_sitl.harness.cli import main
from udt_sitl.harness.launcher import RUN_LOCK


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    # at most the run's banner line ("udt-sitl: case3: beta ..., run folder ...") before it
    assert len(lines) <= 2 and not any("Traceback" in ln for ln in lines), lines
    return lines[-1]


def test_a_scenario_that_is_not_utf8(tmp_path: Path, capsys) -> None:
    f = tmp_path / "latin1.toml"
    f.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    err = _refused(capsys, ["run", "--scenario", str(f), "--out", str(tmp_path / "r")])
    assert "not UTF-8" in err and str(f) in err


def test_a_directory_as_scenario(tmp_path: Path, capsys) -> None:
    err = _refused(capsys, ["run", "--scenario", str(tmp_path), "--out", str(tmp_path / "r")])
    assert "is a directory" in err


def test_out_naming_a_file(tmp_path: Path, capsys) -> None:
    f = tmp_path / "a_file"
    f.write_text("x")
    err = _refused(capsys, ["run", "--case", "3", "--out", str(f)])
    assert "a file is in the way" in err and f.read_text() == "x"
    err = _refused(capsys, ["run", "--case", "3", "--out", str(f / "below")])
    assert "a file is in the way" in err


def test_out_not_writable(tmp_path: Path, capsys) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if _can_write(ro):
            pytest.skip("running as a user that writes anywhere (root): no read-only folder")
        err = _refused(capsys, ["run", "--case", "3", "--out", str(ro / "run")])
        assert "permission denied" in err or "not writable" in err
    finally:
        ro.chmod(0o755)


def _can_write(d: Path) -> bool:
    try:
        (d / ".w").write_text("")
    except OSError:
        return False
    (d / ".w").unlink()
    return True


def test_a_folder_in_use_by_another_run(tmp_path: Path, capsys) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # the other run's
    with open(out / RUN_LOCK, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the other run holds it
        err = _refused(capsys, ["run", "--case", "3", "--out", str(out), "--no-record"])
    assert "another run is using it" in err
    assert (out / "summary.json").read_text() == "{}"  # nothing of it was touched
