"""Recorder and summary on synthetic records with known answers (issue 6, "The timeline").

The recording is read back with the Rerun SDK's own reader (``rerun.chunk.RrdReader``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_interface.scenario import load_case
from firmware_interface.tap import Tap, read_records
from udt_sitl.harness.summary import desired_pose, summarize

rr_chunk = pytest.importorskip("rerun.chunk")


def synthetic_run(tmp_path: Path) -> tuple[Path, list[dict[str, Any]]]:
    """Case 3: contact at 8 s, force ramps to the model value by 9 s, HOLD 10..16 s, DONE at 20 s."""
    s = load_case(3)
    f_des = float(desired_pose(s).force_n)
    plant = Tap(tmp_path / "plant.jsonl")
    comp = Tap(tmp_path / "companion.jsonl")
    for t_us, phase in [
        (0, "WAIT_HEARTBEAT"),
        (1_000_000, "TAKEOFF"),
        (7_000_000, "APPROACH"),
        (8_000_000, "INTERACT"),
        (10_000_000, "HOLD"),
        (16_000_000, "RETREAT"),
        (20_000_000, "DONE"),
    ]:
        comp.text(t_us, "companion/phase", phase, why="test")
    for k in range(0, 1000):  # 50 Hz for 20 s
        t = k * 20_000
        ts = t * 1e-6
        touching = 8.0 <= ts < 16.5
        f = 0.0 if not touching else f_des * min(1.0, ts - 8.0)
        plant.log(t, "plant/truth/force_e", [0.0, 0.0, f])
        plant.log(t, "plant/truth/force_w", [0.0, 0.87 * f, 0.5 * f])
        plant.log(t, "plant/truth/thrust_n", 8.4258 if touching else 7.45)
        plant.log(t, "plant/truth/roll_rad", math.radians(-10.0))
        plant.log(t, "plant/truth/joint_rad", math.radians(-50.0))
        plant.log(t, "plant/truth/contact", 1 if touching else 0)
        plant.log(
            t,
            "plant/truth/contact_point_w",
            [0.0, 0.78 + (0.001 * (ts - 10.0) if ts > 10 else 0.0), 1.65],
        )
        plant.log(t, "plant/truth/pos_w", [0.0, 0.2, 1.0])
        plant.log(t, "plant/truth/quat_w_b", [math.cos(-0.0873), math.sin(-0.0873), 0.0, 0.0])
        comp.log(t, "companion/force_est_n", f + 0.01)
        comp.log(t, "companion/force_des_n", f_des)
    plant.close()
    comp.close()
    recs = list(read_records(tmp_path / "plant.jsonl")) + list(
        read_records(tmp_path / "companion.jsonl")
    )
    return tmp_path, recs


def test_summary_values(tmp_path: Path) -> None:
    _, recs = synthetic_run(tmp_path)
    s = load_case(3)
    out = summarize(recs, s, wall_time_s=2.0, recording="x.rrd", mission_exit_ok=True)
    assert out["force_desired_n"] == pytest.approx(1.6895, abs=0.5e-4)
    assert out["force_true_ss_n"] == pytest.approx(out["force_desired_n"], rel=1e-12)
    assert out["force_est_ss_n"] == pytest.approx(out["force_desired_n"] + 0.01, rel=1e-12)
    assert out["thrust_ss_n"] == pytest.approx(8.4258)
    assert out["roll_ss_deg"] == pytest.approx(-10.0)
    # The ramp reaches 95 % of the target at 8.95 s: the last sample outside the band is 8.94 s.
    assert out["settle_time_s"] == pytest.approx(0.94, abs=0.02 + 1e-9)
    assert out["contact_lost"] is False
    assert out["slide_m"] == pytest.approx(0.006, abs=2e-4)  # 1 mm/s over the 6 s hold
    assert out["observer_rms_n"] == pytest.approx(0.01, abs=1e-9)
    assert out["mission_ok"] is True
    assert out["sim_time_s"] == pytest.approx(20.0)  # the DONE record is the last one
    assert out["rtf"] == pytest.approx(20.0 / 2.0)


def test_summary_flags_lost_contact_and_failure(tmp_path: Path) -> None:
    _, recs = synthetic_run(tmp_path)
    recs = [
        r
        for r in recs
        if not (r["p"] == "plant/truth/contact" and 12_000_000 <= r["t"] <= 12_100_000)
    ] + [{"t": 12_040_000, "p": "plant/truth/contact", "v": 0}]
    recs.sort(key=lambda r: r["t"])
    out = summarize(recs, load_case(3), wall_time_s=1.0, recording="", mission_exit_ok=False)
    assert out["contact_lost"] is True
    assert out["mission_ok"] is False  # the companion's exit code counts


def test_recording_read_back(tmp_path: Path) -> None:
    from udt_sitl.harness.recorder import Recorder

    _, recs = synthetic_run(tmp_path)
    rrd = tmp_path / "recording.rrd"
    r = Recorder(rrd, load_case(3))
    r.add(recs[: len(recs) // 2])
    r.flush()  # the launcher flushes while the run goes on
    r.add(recs[len(recs) // 2 :])
    r.close()
    store = rr_chunk.RrdReader(str(rrd)).store()
    entities: dict[str, int] = {}
    values: dict[str, list[float]] = {}
    columns: dict[str, dict[str, list[Any]]] = {}
    for chunk in store.stream():
        rb = chunk.to_record_batch()
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
        cols = columns.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            if ":" in name:
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
        if chunk.entity_path == "/plant/truth/force_e/z" and "Scalars:scalars" in rb.schema.names:
            values.setdefault("f", []).extend(
                float(np.ravel(x)[0]) for x in rb.column("Scalars:scalars").to_pylist()
            )
            assert "sim_time" in chunk.timeline_names
    for e in (
        "/world/surface",
        "/world/body",
        "/world/body/arm",
        "/world/body/rotors",
        "/world/contact",
        "/world/force/true",
        "/world/force/estimated",
        "/world/force/desired",
        "/companion/phase",
        "/companion/force_est_n",
        "/plant/truth/thrust_n",
        "/plant/truth/roll_deg",
        "/mission/phase",
        "/world/trail",
        "/legend",
    ):
        assert e in entities, f"{e} missing from the recording"
    assert entities["/world/body"] == 1000  # one pose per plant record
    assert entities["/companion/phase"] == 7
    # the blueprint's strip of phases: one state change per phase, in order
    assert [np.ravel(x)[0] for x in columns["/mission/phase"]["StateChange:state"]] == [
        "WAIT_HEARTBEAT", "TAKEOFF", "APPROACH", "INTERACT", "HOLD", "RETREAT", "DONE",
    ]  # fmt: skip
    # human labels and one colour per quantity on the plots (issue 16)
    names = {
        e: np.ravel(columns[e]["SeriesLines:names"][0])[0]
        for e in ("/plant/truth/force_e/z", "/companion/force_est_n", "/companion/force_des_n")
    }
    assert names == {
        "/plant/truth/force_e/z": "true (plant)",
        "/companion/force_est_n": "Kalman estimate",
        "/companion/force_des_n": "desired",
    }
    colours = {str(columns[e]["SeriesLines:colors"][0]) for e in names}
    assert len(colours) == 3
    # the contact marker only while the tip touches: 8.0 <= t < 16.5 s of the 50 Hz records
    assert sum(1 for x in columns["/world/contact"]["Points3D:positions"] if x) == 425
    # the trail: from its second point (0.1 s) on, once per sim second: 0.1, 1.1, ..., 19.1 s
    assert entities["/world/trail"] == 20
    f = np.asarray(values["f"])
    assert f.size == 1000 and f.max() == pytest.approx(
        float(desired_pose(load_case(3)).force_n), rel=1e-12
    )


def test_launcher_refuses_timeouts_in_the_wrong_order(tmp_path: Path) -> None:
    from firmware_interface.scenario import ScenarioError
    from udt_sitl.harness.launcher import run

    s = load_case(3).override({"autopilot.companion_timeout_s": 4.0, "run.lockstep_timeout_s": 3.0})
    with pytest.raises(ScenarioError, match=r"must be below run\.lockstep_timeout_s"):
        run(s, tmp_path / "x", record=False)
    assert not (tmp_path / "x" / "plant.jsonl").exists()  # refused before anything started


def test_bound_failures_name_each_missed_bound() -> None:
    from udt_sitl.harness.summary import bound_failures

    ok = {
        "mission_ok": True,
        "force_true_ss_n": 1.71,
        "force_desired_n": 1.6895,
        "thrust_ss_n": 8.50,
        "thrust_desired_n": 8.4258,
        "settle_time_s": 3.7,
        "contact_lost": False,
        "slide_m": 0.001,
    }
    # +1.2 % force and 3.7 s settle: inside the real-firmware bounds, outside the sim's settle
    assert bound_failures(ok, "px4") == []
    assert bound_failures(ok, "sim") == ["settle_time_s 3.7 over 3 s"]
    bad = {**ok, "force_true_ss_n": 1.80, "slide_m": 0.03, "contact_lost": True}
    misses = bound_failures(bad, "ardupilot")
    assert len(misses) == 3 and "force_true_ss_n" in misses[0]
