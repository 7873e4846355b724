"""The plant's truth records (sim.bridge.TruthRecorder, docs/INTERFACES.md "Records"), written
through ``Tap.log_many``, which must write exactly what ``Tap.log`` writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_interface.scenario import load_case
from firmware_interface.tap import Tap, read_records, series
from sim.bridge import TruthRecorder
from sim.plant import Plant

PATHS = (
    "pos_w",
    "vel_w",
    "acc_w",
    "quat_w_b",
    "omega_b",
    "roll_rad",
    "joint_rad",
    "rotor_omega",
    "thrust_n",
    "force_w",
    "force_e",
    "contact",
    "contact_point_w",
)


def test_log_many_writes_the_same_lines_as_log(tmp_path: Path) -> None:
    items = [
        ("a", (1.0, 2, -3e-9)),
        ("b", 0.5),
        ("c", 3),
        ("d", [float("nan"), 1.0]),  # non-finite: falls back to log (json.dumps writes NaN)
        ("e", float("inf")),
        ("f", (0.1, 0.2)),
        ("g", True),  # a bool: JSON true, not repr's True
        ("h", np.float64(0.25)),  # a numpy scalar: its repr is not JSON
        ("i", (1e308, 1e308)),  # finite terms whose sum overflows
        ("j", (10**400, 1.0)),  # an int too large for a float sum
        ("k", []),
        ("l", (1, np.float64(0.5))),
    ]
    one, many = Tap(tmp_path / "one.jsonl"), Tap(tmp_path / "many.jsonl")
    for path, v in items:
        one.log(7, path, list(v) if isinstance(v, tuple) else v)
    many.log_many(7, items)
    assert one.count == many.count == len(items)
    one.close()
    many.close()
    assert (tmp_path / "one.jsonl").read_text() == (tmp_path / "many.jsonl").read_text()


def test_truth_records_at_the_record_rate(tmp_path: Path) -> None:
    sc = load_case(3)
    plant = Plant(sc, np.random.default_rng(1))
    tap = Tap(tmp_path / "plant.jsonl")
    rec = TruthRecorder(tap, sc.run.record_rate_hz)
    try:
        for _ in range(250):  # one sim second
            plant.step([0.0] * 4, 0.0)
            rec(plant)
    finally:
        tap.close()
        plant.close()
    records = list(read_records(tmp_path / "plant.jsonl"))
    assert {r["p"] for r in records} == {f"plant/truth/{p}" for p in PATHS}
    ts, pos = series(records, "plant/truth/pos_w")
    # run.record_rate_hz = 50: the first tick (t = 4 ms, due since t = 0) then every 20 ms of
    # sim time up to 1 s
    assert ts[0] == 4000 and ts[1:] == list(range(20_000, 1_000_001, 20_000))
    assert abs(pos[-1][2] - 0.03) < 1e-3 and len(pos[-1]) == 3
    _, q = series(records, "plant/truth/quat_w_b")
    assert len(q[-1]) == 4 and abs(q[-1][0] - 1.0) < 1e-6


def _truth_lines(tmp_path: Path, name: str, plant: Plant) -> str:
    tap = Tap(tmp_path / name)
    TruthRecorder(tap, 50.0)(plant)
    n = tap.count
    tap.close()
    assert n == len(PATHS)
    return (tmp_path / name).read_text()


def _logged_lines(tmp_path: Path, name: str, plant: Plant) -> str:
    """The truth records written one by one through Tap.log (json.dumps)."""
    tap = Tap(tmp_path / name)
    for p in PATHS:
        v = getattr(plant.truth, p)
        tap.log(plant.time_us, f"plant/truth/{p}", list(v) if isinstance(v, tuple) else v)
    tap.close()
    return (tmp_path / name).read_text()


def test_truth_lines_are_what_log_writes(tmp_path: Path) -> None:
    # The recorder and the summary read the truth lines as JSON: log_many's formatted lines
    # must be byte-identical to json.dumps', also when a value is not finite or not a float.
    sc = load_case(3)
    plant = Plant(sc, np.random.default_rng(1))
    try:
        for _ in range(30):
            plant.step([0.6] * 4, 0.3)
        plant.truth.contact = 2
        a, b = _truth_lines(tmp_path, "a.jsonl", plant), _logged_lines(tmp_path, "b.jsonl", plant)
        assert a == b and a.count("\n") == len(PATHS)
        plant.truth.force_w = (float("nan"), 1.0, 2.0)  # NaN: JSON "NaN" through log's path
        plant.truth.thrust_n = np.float64(3.5)  # type: ignore[assignment]  # a numpy scalar
        a, b = _truth_lines(tmp_path, "c.jsonl", plant), _logged_lines(tmp_path, "d.jsonl", plant)
        assert a == b and '"v":[NaN,1.0,2.0]' in a and '"v":3.5}' in a
    finally:
        plant.close()
