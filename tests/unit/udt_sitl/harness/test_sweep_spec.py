"""The sweep spec (issue 15): lists, ranges, random draws, the errors that name a key, the
plan of runs, the Parquet row, the row files and their merge, and the executor's timeout (with
stand-in runners: no real run here, tests/integration/test_sweep.py runs real ones)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from udt_sitl.harness import sweep as sw
from udt_sitl.harness.cli import main as cli_main


def spec(axes: str, head: str = 'base = "case3"\n') -> sw.Spec:
    return sw.parse_spec(head + "[axes]\n" + axes)


def test_lists_are_checked_and_kept_in_the_scenarios_type() -> None:
    s = spec('"surface.beta_deg" = [-30, -60.5]\n"run.seed" = [1, 2, 3]\n')
    assert s.axes == {"surface.beta_deg": [-30.0, -60.5], "run.seed": [1, 2, 3]}
    assert isinstance(s.axes["surface.beta_deg"][0], float)  # an int given for a float key
    assert s.runs() == 6 and s.repeats == 1


def test_nested_tables_are_dotted_keys_too() -> None:
    s = sw.parse_spec('base = "case3"\n[axes.surface]\nbeta_deg = [-45.0]\n')
    assert s.axes == {"surface.beta_deg": [-45.0]}


def test_range_by_num_includes_both_ends() -> None:
    s = spec('"mission.force_n" = { start = 1.0, stop = 3.0, num = 5 }\n')
    assert s.axes["mission.force_n"] == [1.0, 1.5, 2.0, 2.5, 3.0]


def test_range_by_step_includes_stop_without_float_dust() -> None:
    s = spec('"surface.friction" = { start = 0.1, stop = 0.5, step = 0.1 }\n')
    assert s.axes["surface.friction"] == [0.1, 0.2, 0.3, 0.4, 0.5]
    down = spec('"surface.beta_deg" = { start = -30.0, stop = -90.0, step = -30.0 }\n')
    assert down.axes["surface.beta_deg"] == [-30.0, -60.0, -90.0]
    ints = spec('"run.seed" = { start = 1, stop = 7, step = 3 }\n')
    assert ints.axes["run.seed"] == [1, 4, 7] and all(
        isinstance(v, int) for v in ints.axes["run.seed"]
    )


def test_random_draws_are_reproducible_with_their_seed() -> None:
    text = '"surface.friction" = { random = "uniform", low = 0.4, high = 1.0, n = 6, seed = %d }\n'
    a, b, c = spec(text % 7), spec(text % 7), spec(text % 8)
    va = a.axes["surface.friction"]
    assert va == b.axes["surface.friction"]  # same seed, same draws
    assert va != c.axes["surface.friction"]
    assert len(va) == 6 and all(0.4 <= v < 1.0 for v in va)
    assert a.digest() == b.digest() != c.digest()
    ints = spec('"run.seed" = { random = "integers", low = 1, high = 3, n = 50, seed = 1 }\n')
    assert set(ints.axes["run.seed"]) == {1, 2, 3}  # both ends included (50 draws of 3 values)
    ch = spec(
        '"companion.observer.kind" = { random = "choice", values = ["kalman", "hybrid"], n = 4, seed = 2 }\n'
    )
    assert set(ch.axes["companion.observer.kind"]) <= {"kalman", "hybrid"}
    normal = spec(
        '"surface.beta_deg" = { random = "normal", mean = -60.0, std = 1.0, n = 3, seed = 5 }\n'
    )
    assert all(abs(v + 60.0) < 10.0 for v in normal.axes["surface.beta_deg"])


@pytest.mark.parametrize(
    ("axes", "words"),
    [
        # a value out of the scenario's range: the key and the range, in the scenario's words
        (
            '"surface.beta_deg" = [-60.0, -120.0]',
            ['axes."surface.beta_deg"', "-120.0", "[-90.0, 90.0] deg"],
        ),
        (
            '"mission.force_n" = { start = 1.0, stop = 200.0, num = 3 }',
            ['"mission.force_n"', "[0.0, 100.0] N"],
        ),
        ('"run.seed" = [1.5]', ['"run.seed"', "integer"]),
        ('"surface.bta_deg" = [1.0]', ['"surface.bta_deg"', "not a scenario key", "beta_deg"]),
        ('"surfac.beta_deg" = [1.0]', ['"surfac.beta_deg"', "not a scenario key", "surface"]),
        ('"surface" = [1.0]', ['"surface"', "a section"]),
        ('"surface.beta_deg" = []', ['"surface.beta_deg"', "empty"]),
        (
            '"surface.beta_deg" = { start = 1.0, stop = 2.0 }',
            ['"surface.beta_deg"', "num and step"],
        ),
        ('"surface.beta_deg" = { start = 1.0, stop = 2.0, step = -1.0 }', ["step"]),
        ('"surface.beta_deg" = { start = 1.0, stop = 2.0, num = 2, by = 1 }', ["'by'"]),
        ('"surface.beta_deg" = { random = "uniform", low = 1.0, n = 2, seed = 1 }', ["needs high"]),
        ('"surface.beta_deg" = { random = "gauss", n = 2, seed = 1 }', ["'gauss'", "uniform"]),
        (
            '"surface.beta_deg" = { random = "uniform", low = 1.0, high = 2.0, n = 2 }',
            ["needs seed"],
        ),
        ('"surface.beta_deg" = 5.0', ['"surface.beta_deg"', "expected a list"]),
        ('"mission.force_n" = [1.0]\n"mission.roll_deg" = [-5.0]', ["not both"]),
    ],
)
def test_bad_axes_get_one_line_naming_the_key(axes: str, words: list[str]) -> None:
    with pytest.raises(sw.SpecError) as ei:
        spec(axes + "\n")
    msg = str(ei.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("repeats = 1\n", ["base", "missing"]),
        ('base = "case9"\n', ["case9", "case3"]),
        ('base = "case3"\nrepeats = 0\n', ["repeats"]),
        ('base = "case3"\nrepeat = 2\n', ["repeat", "unknown spec key"]),
        (
            'base = "case3"\n[set]\n"mission.hold_s" = 0.1\n',
            ['set."mission.hold_s"', "[0.5, 600.0] s"],
        ),
        ('base = "case3"\n[set]\n"run.seed" = 1\n[axes]\n"run.seed" = [1]\n', ["also in [set]"]),
        ("base = [", ["not valid TOML"]),
    ],
)
def test_bad_spec_heads(text: str, words: list[str]) -> None:
    with pytest.raises(sw.SpecError) as ei:
        sw.parse_spec(text)
    for w in words:
        assert w in str(ei.value), str(ei.value)


def test_base_file_relative_to_the_spec(tmp_path: Path) -> None:
    (tmp_path / "mine.toml").write_text('base = "case4"\n[mission]\nhold_s = 3.0\n')
    (tmp_path / "s.toml").write_text('base = "mine.toml"\n[axes]\n"run.seed" = [1]\n')
    s = sw.load_spec(tmp_path / "s.toml")
    assert s.base.case == 4 and s.base.mission.hold_s == 3.0


def test_plan_is_the_cross_product_with_the_flags_semantics() -> None:
    s = spec(
        '"surface.beta_deg" = [-30.0, -90.0]\n"mission.force_n" = [1.5, 2.5]\n',
        'base = "case3"\nrepeats = 2\n',
    )
    jobs = sw.plan(s)
    assert [j.index for j in jobs] == list(range(8))
    assert [
        (j.point["surface.beta_deg"], j.point["mission.force_n"], j.repeat) for j in jobs[:3]
    ] == [
        (-30.0, 1.5, 0),
        (-30.0, 1.5, 1),
        (-30.0, 2.5, 0),
    ]
    for j in jobs:
        assert j.error == "" and j.scenario is not None
        # as --force-n: the base's roll is replaced
        assert j.scenario.mission.roll_deg is None
        assert j.scenario.mission.force_n == j.point["mission.force_n"]
        assert j.scenario.run.seed == j.seed
    # repeat 0 keeps the base's seed, repeat 1 gets another one
    assert jobs[0].seed == 1 and jobs[1].seed != 1
    assert len({j.inputs_hash for j in jobs}) == 8
    # as --beta-deg alone: the case's roll magnitude in beta's sign
    b = sw.plan(spec('"surface.beta_deg" = [30.0]\n'))[0]
    assert b.scenario is not None and b.scenario.mission.roll_deg == 10.0


def test_an_infeasible_point_is_a_job_with_its_error_not_a_crash() -> None:
    # beta0 = 10 deg and 30 N: far more thrust than the rotors have
    jobs = sw.plan(spec('"surface.beta_deg" = [-10.0]\n"mission.force_n" = [30.0, 1.0]\n'))
    assert jobs[0].scenario is not None and "thrust" in jobs[0].error
    assert jobs[1].error == ""
    row = sw.build_row(jobs[0], None)
    assert row["status"] == "error" and "thrust" in row["error"]


def fake_summary(**kw: Any) -> dict[str, Any]:
    return {
        "beta_deg": -60.0,
        "force_true_ss_n": 1.7,
        "settle_time_s": float("nan"),
        "mission_ok": True,
        "why_not_ok": [],
        "returncodes": {"plant": 0, "autopilot": 0, "companion": 0},
        "phases": [{"t_s": 0.0, "phase": "STREAM"}],
        "wall_time_s": 10.0,
        **kw,
    }


def test_build_row_columns_and_statuses() -> None:
    job = sw.plan(spec('"surface.beta_deg" = [-60.0]\n"run.seed" = [4]\n'))[0]
    ok = sw.build_row(job, {"summary": fake_summary(), "error": "", "wall_s": 11.0})
    assert ok["surface.beta_deg"] == -60.0 and ok["run.seed"] == 4 and ok["seed"] == 4
    assert (ok["status"], ok["error"], ok["repeat"], ok["run_index"]) == ("ok", "", 0, 0)
    assert ok["settle_time_s"] is None  # NaN: the quantity was not reached
    assert json.loads(ok["returncodes"]) == {"plant": 0, "autopilot": 0, "companion": 0}
    assert json.loads(ok["phases"])[0]["phase"] == "STREAM"
    assert ok["wall_s"] == 11.0 and ok["inputs_hash"] == job.inputs_hash
    failed = sw.build_row(
        job,
        {
            "summary": fake_summary(mission_ok=False, why_not_ok=["contact lost"]),
            "error": "",
            "wall_s": 1.0,
        },
    )
    assert failed["status"] == "failed" and failed["error"] == "contact lost"
    err = sw.build_row(job, {"summary": None, "error": "LaunchError: no start", "wall_s": 1.0})
    assert err["status"] == "error" and err["error"] == "LaunchError: no start"


def test_rows_merge_by_index_with_promoted_types(tmp_path: Path) -> None:
    s = spec('"surface.beta_deg" = [-60.0, -90.0]\n')
    j0, j1 = sw.plan(s)
    sw.write_row(
        tmp_path / "rows",
        j1,
        sw.build_row(j1, {"summary": fake_summary(case=3), "error": "", "wall_s": 1.0}),
    )
    sw.write_row(tmp_path / "rows", j0, sw.build_row(j0, None))  # an error row: no summary keys
    assert sw.finished(tmp_path / "rows", [j0, j1]) == {0, 1}
    assert sw.finished(tmp_path / "rows", [j0, j1], retry_errors=True) == {1}
    path = sw.merge(tmp_path, [j0, j1], s.axes)
    assert path is not None
    t = pq.read_table(path)
    assert t.column_names[:6] == [
        "surface.beta_deg",
        "repeat",
        "run_index",
        "seed",
        "status",
        "error",
    ]
    rows = t.to_pylist()
    assert [r["run_index"] for r in rows] == [0, 1]
    assert rows[0]["force_true_ss_n"] is None and rows[1]["force_true_ss_n"] == 1.7
    assert rows[0]["case"] is None and rows[1]["case"] == 3


def test_a_dir_of_another_spec_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(
        'base = "case3"\n[axes]\n"surface.beta_deg" = [-10.0]\n"mission.force_n" = [30.0]\n'
    )
    b.write_text(
        'base = "case3"\n[axes]\n"surface.beta_deg" = [-10.0]\n"mission.force_n" = [31.0]\n'
    )
    out = tmp_path / "out"
    # every run of a is infeasible (an error row each): the sweep runs nothing
    assert cli_main(["sweep", str(a), "--out", str(out)]) == 0
    assert pq.read_table(out / "results.parquet").column("status").to_pylist() == ["error"]
    capsys.readouterr()
    assert cli_main(["sweep", str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "different spec" in err[0]


def test_bad_spec_exits_2_with_one_line_before_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "case3"\n[axes]\n"surface.beta_deg" = [-60.0, 95.0]\n')
    assert cli_main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "surface.beta_deg" in err[0] and "[-90.0, 90.0]" in err[0]
    assert not (tmp_path / "o").exists()


# -- the executor with stand-in runners (module-level: the spawned workers import them) --------


def quick_runner(
    scenario: Any, timeout_s: float, keep_dir: str | None, record: bool, *firmware: Any
) -> dict[str, Any]:
    if scenario.run.seed == 2:
        time.sleep(3600)  # a hung run
    if scenario.run.seed == 3:
        raise RuntimeError("boom")
    return {
        "summary": fake_summary(beta_deg=scenario.surface.beta_deg),
        "error": "",
        "wall_s": 0.01,
    }


def fine_runner(
    scenario: Any, timeout_s: float, keep_dir: str | None, record: bool, *firmware: Any
) -> dict[str, Any]:
    return {"summary": fake_summary(), "error": "", "wall_s": 0.01}


def test_a_hung_or_raising_run_is_an_error_row_and_the_sweep_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The hung run is abandoned 12 s after it was handed to a worker: far longer than a spawned
    # worker takes to import this module and answer the quick runs, even on a loaded machine
    # (the clock starts at the hand-over, the worker's imports included).
    monkeypatch.setattr(sw, "EXECUTOR_GRACE_S", 10.0)
    s = spec('"run.seed" = [1, 2, 3, 4]\n')
    opts = sw.SweepOptions(workers=2, run_timeout_s=2.0, runner=quick_runner)
    res = sw.sweep(s, tmp_path / "out", opts)
    assert res.path is not None
    rows = pq.read_table(res.path).to_pylist()
    assert [r["status"] for r in rows] == ["ok", "error", "error", "ok"]
    assert "timeout" in rows[1]["error"] and "boom" in rows[2]["error"]
    assert res.counts == {"ok": 2, "failed": 0, "error": 2}
    # nothing left to run on the same command; with --retry-errors the two errors run again
    assert sw.sweep(s, tmp_path / "out", opts).ran == 0
    assert (
        sw.sweep(
            s,
            tmp_path / "out",
            sw.SweepOptions(workers=2, runner=fine_runner, retry_errors=True),
        ).ran
        == 2
    )


def test_default_timeout_grows_with_the_duration() -> None:
    s = sw.plan(spec('"run.duration_s" = [25.0, 100.0]\n'))
    assert s[0].scenario is not None and s[1].scenario is not None
    a, b = (sw.default_timeout_s(j.scenario) for j in s if j.scenario is not None)
    assert math.isclose(b - a, 150.0)


def test_report_from_rows(tmp_path: Path) -> None:
    # the report of a folder with an ok, a failed and a refused run: the three PNGs and the
    # Markdown statistics (real runs: tests/integration/test_sweep.py)
    from udt_sitl.harness.sweep_report import region_grid, report

    s = spec('"surface.beta_deg" = [-60.0, -10.0]\n"mission.force_n" = [1.5, 30.0]\n')
    out = tmp_path / "out"
    opts = sw.SweepOptions(workers=1, runner=quick_runner)
    sw.sweep(s, out, opts)
    paths = report(out)
    assert [p.name for p in paths] == [
        "feasibility_map.png",
        "settle_times.png",
        "observer_error.png",
        "report.md",
    ]
    assert all(p.stat().st_size > 1000 for p in paths)
    md = paths[-1].read_text()
    assert "| force error (%) |" in md and "Success by `surface.beta_deg`" in md
    assert "ThrustLimitError" in md
    # the model's map: phi0 >= beta0 infeasible, far from it feasible, near it beyond thrust
    import numpy as np

    codes = region_grid(s.base, np.array([-60.0]), np.array([-70.0, -10.0, -59.0]))
    assert codes[:, 0].tolist() == [1, 0, 3]
