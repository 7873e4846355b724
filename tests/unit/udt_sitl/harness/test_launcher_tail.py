"""The launcher's record-file tail: complete lines only, bad lines dropped, nothing else lost."""

from __future__ import annotations

from pathlib import Path

from udt_sitl.harness.launcher import Tail


def test_complete_lines_in_order_and_the_partial_one_kept(tmp_path: Path) -> None:
    f = tmp_path / "r.jsonl"
    f.write_text('{"t":1,"p":"a","v":1}\n{"t":2,"p":"b","v":[1,2]}\n{"t":3,"p":')
    tail = Tail(f)
    assert [r["t"] for r in tail.read()] == [1, 2]
    assert tail.read() == []  # the torn line waits for its end
    with f.open("a") as fh:
        fh.write('"c","v":3}\n')
    assert tail.read() == [{"t": 3, "p": "c", "v": 3}]


def test_a_bad_line_is_dropped_and_its_neighbours_kept(tmp_path: Path) -> None:
    f = tmp_path / "r.jsonl"
    f.write_text('{"t":1,"p":"a","v":1}\nnot json\n\n{"t":2,"p":"b","v":2}\n')
    assert [r["t"] for r in Tail(f).read()] == [1, 2]


def test_a_missing_file_reads_as_nothing(tmp_path: Path) -> None:
    assert Tail(tmp_path / "none.jsonl").read() == []
