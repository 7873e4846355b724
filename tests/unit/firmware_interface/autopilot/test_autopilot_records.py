"""The autopilot's 50 Hz record lines, formatted in one go, are the lines ``Tap.log_many``
writes for the same values (firmware_interface/tap.py record format), also for signed zeros,
numpy scalars and the non-finite values that take Tap's general path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from firmware_interface.autopilot import app
from firmware_interface.tap import Tap

_PATHS = ("autopilot/est/att_err_deg", "autopilot/est/pos_err_m")


def _via_log_many(tmp_path: Path, t: int, values: tuple[float, ...]) -> str:
    f = tmp_path / "ref.jsonl"
    tap = Tap(f)
    tap.log_many(t, list(zip(_PATHS, values, strict=True)))
    tap.close()
    return f.read_text()


def _via_lines(tmp_path: Path, t: int, values: tuple[float, ...]) -> str:
    f = tmp_path / "new.jsonl"
    tap = Tap(f)
    lines = app._tap_lines(app._TRUTH_LINES, t, values)
    if lines is None:
        tap.log_many(t, list(zip(_PATHS, values, strict=True)))
    else:
        tap.write_lines(t, lines, 2)
    tap.close()
    return f.read_text()


@pytest.mark.parametrize(
    "values",
    [
        (0.1, 2.5e-17),
        (-0.0, 0.0),
        (1e300, -1e-300),
        (float(np.float64(0.3)), 1.0 / 3.0),
        (np.float64(0.7), np.float64(-2.0)),  # numpy scalars: json.dumps writes float repr
        (math.nan, 1.0),  # NaN / inf: json.dumps' NaN / Infinity, through the general path
        (1.0, -math.inf),
        (1e308, 1e308),  # finite, but the finiteness sum overflows: the general path
    ],
)
def test_truth_lines_equal_log_many(tmp_path: Path, values: tuple[float, ...]) -> None:
    t = 24_004_000
    assert _via_lines(tmp_path, t, values) == _via_log_many(tmp_path, t, values)


def test_record_lines_equal_log_many(tmp_path: Path) -> None:
    """The five state records of Autopilot._record (armed, position, quaternion, motors, u)."""
    t = 1_020_000
    pos, quat, motors, u = (1.5, -0.0, 2.25), (0.99, 0.01, -0.02, 0.0), (0.001,) * 4, 0.42
    ref = tmp_path / "ref.jsonl"
    tap = Tap(ref)
    tap.log_many(
        t,
        [
            ("autopilot/armed", 1),
            ("autopilot/est/pos_w", pos),
            ("autopilot/est/quat_w_b", quat),
            ("autopilot/motors", motors),
            ("autopilot/thrust_u", u),
        ],
    )
    tap.close()
    lines = app._tap_lines(app._RECORD_LINES, t, (*pos, *quat, *motors, u), 1)
    assert lines is not None and lines.count("\n") == 5
    assert lines == ref.read_text()
