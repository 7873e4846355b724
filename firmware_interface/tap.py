"""Record tap: how every program hands its truth, estimates and setpoints to the recorder.

No program imports Rerun (the recorder is a sink, ARCHITECTURE.md "What a run produces").
Each program writes records to a file given on its command line (``--record-to FILE``), one
JSON object a line, stamped with sim time in microseconds:

    {"t": 1234000, "p": "plant/truth/force_w", "v": [0.0, 1.2, 2.0]}
    {"t": 1234000, "p": "companion/phase", "s": "INTERACT", "why": "force 0.31 N > 0.3 N"}

``v`` is a number or a list of numbers (a time series or a vector); ``s`` a text (mode, phase);
any other key is carried as is. The file is flushed once per sim second and at close, so a killed
process leaves every record up to its last second readable. The recorder
(``udt_sitl.harness.recorder``) turns the files of all three programs into one Rerun recording
on the ``sim_time`` timeline and computes the run summary from them; files (not datagrams) keep
that summary exact and the run deterministic.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

_FLUSH_US = 1_000_000
_NUMBER = frozenset((int, float))  # exact types: a numpy scalar's repr is not JSON
_isfinite = math.isfinite


class Tap:
    """Writes records; a Tap with no path drops everything at the cost of one branch."""

    def __init__(self, path: str | Path | None, *, source: str = "") -> None:
        self.source = source
        self._f: IO[str] | None = None
        self._last_flush_us = 0
        self.count = 0
        if path is not None:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._f = p.open("w", buffering=1 << 16)

    @property
    def enabled(self) -> bool:
        return self._f is not None

    def log(self, t_us: int, path: str, value: float | Sequence[float] | Any, **extra: Any) -> None:
        """A numeric record: a scalar or a vector."""
        f = self._f
        if f is None:
            return
        if hasattr(value, "tolist"):
            value = value.tolist()
        rec: dict[str, Any] = {"t": int(t_us), "p": path, "v": value}
        if extra:
            rec.update(extra)
        f.write(json.dumps(rec, separators=(",", ":")))
        f.write("\n")
        self.count += 1
        if t_us - self._last_flush_us >= _FLUSH_US:
            self._last_flush_us = t_us
            f.flush()

    def log_many(self, t_us: int, items: Iterable[tuple[str, float | Sequence[float]]]) -> None:
        """Several numeric records at one time, the same lines as ``log`` (hot loops).

        Finite floats and ints, alone or in a list or tuple (exact number types), are formatted
        with ``repr`` (what ``json.dumps`` writes for them) instead of building a dict per
        record; anything else (NaN, inf, a bool, a numpy scalar) goes through ``log``.
        """
        f = self._f
        if f is None:
            return
        t = int(t_us)
        head = f'{{"t":{t},"p":"'
        lines: list[str] = []
        for path, value in items:
            tv = type(value)
            if isinstance(value, float):
                if tv is float and _isfinite(value):
                    lines.append(f'{head}{path}","v":{value!r}}}\n')
                    continue
            elif tv is int:
                lines.append(f'{head}{path}","v":{value!r}}}\n')
                continue
            elif isinstance(value, (tuple, list)) and _NUMBER.issuperset(map(type, value)):
                try:  # a finite sum: every term finite (a huge int overflows: the slow path)
                    finite = _isfinite(sum(value))
                except OverflowError:
                    finite = False
                if finite:
                    lines.append(f'{head}{path}","v":[{",".join(map(repr, value))}]}}\n')
                    continue
            if lines:
                f.write("".join(lines))
                self.count += len(lines)
                lines = []
            self.log(t, path, value)
        if lines:
            f.write("".join(lines))
            self.count += len(lines)
        if t - self._last_flush_us >= _FLUSH_US:
            self._last_flush_us = t
            f.flush()

    def text(self, t_us: int, path: str, text: str, **extra: Any) -> None:
        """A text record (a mode, a mission phase and why it changed)."""
        f = self._f
        if f is None:
            return
        rec: dict[str, Any] = {"t": int(t_us), "p": path, "s": text}
        if extra:
            rec.update(extra)
        f.write(json.dumps(rec, separators=(",", ":")))
        f.write("\n")
        self.count += 1
        f.flush()  # events are rare and matter after a crash

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Every complete record of a tap file; a truncated last line (a killed writer) is skipped."""
    with Path(path).open() as f:
        for line in f:
            if not line.endswith("\n"):
                return
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue


def series(records: Iterable[dict[str, Any]], path: str) -> tuple[list[int], list[Any]]:
    """(times_us, values) of one record path."""
    ts: list[int] = []
    vs: list[Any] = []
    for r in records:
        if r.get("p") == path:
            ts.append(r["t"])
            vs.append(r.get("v", r.get("s")))
    return ts, vs
