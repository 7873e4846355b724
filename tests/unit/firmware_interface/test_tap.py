"""``Tap.log_many``'s formatted lines are the lines ``Tap.log`` (json.dumps) writes for the same
values: the recorder and the summary read every program's records as JSON."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from firmware_interface.tap import Tap, read_records


def _lines(tmp_path: Path, name: str, t: int, items: list[tuple[str, object]], many: bool) -> str:
    f = tmp_path / name
    tap = Tap(f)
    if many:
        tap.log_many(t, items)  # type: ignore[arg-type]
    else:
        for path, v in items:
            tap.log(t, path, list(v) if isinstance(v, tuple) else v)
    assert tap.count == len(items)
    tap.close()
    return f.read_text()


@pytest.mark.parametrize(
    "values",
    [
        (0.1, 2.5e-17),
        (-0.0, 0.0),  # signed zeros keep their sign
        (1e300, -1e-300),
        (np.float64(0.7), np.float64(-2.0)),  # numpy scalars: json.dumps writes the float
        (math.nan, 1.0),  # NaN / inf: json.dumps' NaN / Infinity, through log's path
        (1.0, -math.inf),
        (True, 3),  # a bool is JSON true
    ],
)
def test_scalars_equal_log(tmp_path: Path, values: tuple[object, ...]) -> None:
    items = [(f"autopilot/est/x{k}", v) for k, v in enumerate(values)]
    a = _lines(tmp_path, "a.jsonl", 24_004_000, items, many=True)
    assert a == _lines(tmp_path, "b.jsonl", 24_004_000, items, many=False)


@pytest.mark.parametrize(
    "vector",
    [
        (1.5, -0.0, 2.25),
        [0.99, 0.01, -0.02, 0.0],
        (1e308, 1e308),  # finite terms whose sum overflows: log's path, the same bytes
        (10**400, 1.0),  # an int too large for a float sum
        (1, np.float64(0.5)),  # a numpy scalar in a vector
        (),
        (math.nan, 0.0, 0.0),
    ],
)
def test_vectors_equal_log(tmp_path: Path, vector: tuple[object, ...]) -> None:
    items = [("autopilot/motors", vector), ("autopilot/thrust_u", 0.42)]
    a = _lines(tmp_path, "a.jsonl", 1_020_000, items, many=True)
    assert a == _lines(tmp_path, "b.jsonl", 1_020_000, items, many=False)
    assert [r["p"] for r in read_records(tmp_path / "a.jsonl")] == [p for p, _ in items]
