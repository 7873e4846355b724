"""The `udt-sitl model` and `profiles` command-line contracts (issue 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from udt_sitl.harness.cli import main

TABLE_I = {
    1: (1.5370, 8.8177),
    2: (3.7840, 10.8956),
    3: (1.6895, 8.4258),
    4: (2.7280, 9.1281),
    5: (1.9970, 7.7160),
    6: (2.7127, 7.9314),
}


def test_table_json_keys_and_values(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--table", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["case"] for r in rows] == [1, 2, 3, 4, 5, 6]
    for r in rows:
        assert set(r) == {"case", "beta_deg", "roll_deg", "alpha_deg", "force_n", "thrust_n"}
        f, t = TABLE_I[r["case"]]
        assert (
            abs(r["force_n"] - f) <= 0.5e-4 and abs(r["thrust_n"] - t) <= 0.5e-4
        )  # 4 printed decimals


def test_table_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--table"]) == 0
    out = capsys.readouterr().out
    assert "1.6895" in out and "10.8956" in out


def test_inverse_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--beta-deg", "-60", "--force-n", "1.6895", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert {"roll_deg", "alpha_deg", "thrust_n", "force_z_n"} <= set(d)
    assert d["beta_deg"] == -60.0 and d["force_n"] == 1.6895  # the inputs, exactly as given
    # Table I's force is rounded to 1e-4 N; dF/dphi = 0.19 N/deg, so roll is recovered to ~1e-3 deg.
    assert d["roll_deg"] == pytest.approx(-10.0, abs=2e-3)
    assert d["alpha_deg"] == pytest.approx(-50.0, abs=2e-3)
    assert d["thrust_n"] == pytest.approx(8.4258, abs=1e-3)


def test_forward_with_roll(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "--beta-deg", "-90", "--roll-deg", "-15", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["force_n"] == pytest.approx(1.9970, abs=0.5e-4)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--beta-deg", "-60", "--roll-deg", "-60"], "below |beta|"),
        (["--beta-deg", "-60", "--roll-deg", "10"], "one sign"),
        (["--beta-deg", "0", "--force-n", "1"], "beta = 0"),
        (["--beta-deg", "-10", "--force-n", "30"], "thrust"),
    ],
)
def test_infeasible_exits_2_with_one_line(args: list[str], words: str) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "udt_sitl.harness.cli", "model", *args],
        capture_output=True,
        text=True,
        check=False,
    )
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0]
    assert p.stdout == ""


def test_profiles_png(tmp_path: Path) -> None:
    out = tmp_path / "profiles.png"
    assert main(["profiles", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
