"""The plant's truth records (sim.bridge.TruthRecorder, docs/INTERFACES.md "Records") and the
fast ``Tap.log_many`` path they use, which must write exactly what ``Tap.log`` writes."""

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


def _truth_lines(tmp_path: Path, name: str, plant: Plant, fast: bool) -> str:
    tap = Tap(tmp_path / name)
    rec = TruthRecorder(tap, 50.0)
    if not fast:
        rec._n_count = -1  # never matches: every call takes the log_many path
    rec(plant)
    n = tap.count
    tap.close()
    assert n == len(PATHS)
    return (tmp_path / name).read_text()


def test_truth_fast_format_writes_what_log_many_writes(tmp_path: Path) -> None:
    # The one-template format of the 13 truth lines must be byte-identical to log_many's
    # lines (the recorder and the summary read them), also when a value is not finite.
    sc = load_case(3)
    plant = Plant(sc, np.random.default_rng(1))
    try:
        for _ in range(30):
            plant.step([0.6] * 4, 0.3)
        plant.truth.contact = 2
        a = _truth_lines(tmp_path, "fast.jsonl", plant, True)
        b = _truth_lines(tmp_path, "slow.jsonl", plant, False)
        assert a == b and a.count("\n") == len(PATHS)
        plant.truth.force_w = (float("nan"), 1.0, 2.0)  # NaN: JSON "NaN" through log's path
        plant.truth.thrust_n = np.float64(3.5)  # type: ignore[assignment]  # a numpy scalar
        a = _truth_lines(tmp_path, "fast_nan.jsonl", plant, True)
        b = _truth_lines(tmp_path, "slow_nan.jsonl", plant, False)
        assert a == b and '"v":[NaN,1.0,2.0]' in a and '"v":3.5}' in a
    finally:
        plant.close()


def test_truth_contact_block_reuse_writes_what_log_many_writes(tmp_path: Path) -> None:
    # The contact lines' text is reused while the plant holds the same tuple objects (no
    # contact: the zero forces, the last contact point held). Over a run whose contact block
    # repeats, changes (a new contact point, a contact) and repeats again, every record must
    # be byte-identical to log_many's.
    sc = load_case(3)
    plant = Plant(sc, np.random.default_rng(1))
    fast_tap, slow_tap = Tap(tmp_path / "fast.jsonl"), Tap(tmp_path / "slow.jsonl")
    fast, slow = TruthRecorder(fast_tap, 250.0), TruthRecorder(slow_tap, 250.0)
    slow._n_count = -1  # never matches: every call takes the log_many path
    try:
        for k in range(40):
            plant.step([0.6] * 4, 0.3)
            if k == 10:
                plant.truth.contact_point_w = (0.1, 0.7, 1.75)  # held from here on
            if k == 20:
                plant.truth.contact = 1
                plant.truth.force_w = (0.5, -1.25, 3.0)  # this tick only: the plant resets it
            fast(plant)
            slow(plant)
        reused = fast._contact_key is not None
    finally:
        fast_tap.close()
        slow_tap.close()
        plant.close()
    a, b = (tmp_path / "fast.jsonl").read_text(), (tmp_path / "slow.jsonl").read_text()
    assert reused and a == b and a.count("\n") == 40 * len(PATHS)
    assert a.count('"v":[0.1,0.7,1.75]') == 30  # the held point, written every record since
