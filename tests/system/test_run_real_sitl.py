"""Whole runs against real firmware: `udt-sitl run --autopilot px4|ardupilot` (issues 6, 12).

Skipped unless ``PX4_SITL_BIN`` (the ``px4`` binary of a ``px4_sitl_default`` build) or
``ARDUPILOT_SITL_BIN`` (an ``arducopter`` SITL binary) is set; CI sets both when the shared
builds are there. Each of the paper's six cases, and two other poses, must end DONE within the real-firmware bounds
(udt_sitl.harness.summary.BOUNDS: force and thrust within 3 % of the model's, settle within 5 s, no
lost contact, slide under 2 cm), with the SITL parameters the launcher set read back by the
companion before it armed, and the firmware's own log kept in the run folder.

PX4 runs in full lockstep (unpaced: its lockstep scheduler follows HIL_SENSOR's clock);
ArduPilot at 4x real time (its JSON backend is paced by the plant, ``--speedup 4``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from firmware_interface.scenario import DEFAULT_DURATION_S, Scenario, load_case, load_scenario
from udt_sitl.harness import sitl
from udt_sitl.harness.launcher import apply_overrides, run
from udt_sitl.harness.summary import bound_failures, position_failures

#: the scenario keys of a lab run: a 50 Hz mocap stream, and the estimator on it
MOCAP = {"sensors.mocap_rate_hz": 50.0, "sensors.position_source": "mocap"}

pytestmark = pytest.mark.system

PX4 = pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
ARDUPILOT = pytest.mark.skipif(
    not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set"
)
#: sim time a run may take: boot, EKF alignment, ArduPilot's GPS lock (~40 s), the mission (~40 s)
DURATION_S = 150.0
ARDUPILOT_SPEED = 4.0


def _check(res_dir: Path, sm: dict, autopilot: str, expected: dict[str, float]) -> None:
    assert bound_failures(sm, autopilot) == [], sm
    comp = json.loads((res_dir / "companion.json").read_text())
    assert comp["params_read_back"] == pytest.approx(expected, rel=1e-6), comp
    assert comp["motor_messages"] > 0  # the observer ran on the reported motor outputs
    logs = (
        list((res_dir / "px4").glob("log/*/*.ulg"))
        if autopilot == "px4"
        else list((res_dir / "ardupilot").glob("logs/*.BIN"))
    )
    assert logs and all(p.stat().st_size > 0 for p in logs)


def _fly_and_check(s: Scenario, autopilot: str, tmp_path: Path) -> Path:
    """One whole run on real firmware (PX4 in full lockstep, ArduPilot paced), held to the
    bounds, with every SITL parameter read back; the run folder."""
    paced = autopilot == "ardupilot"
    res = run(
        s,
        tmp_path / f"{autopilot}run",
        autopilot=autopilot,
        realtime=paced,
        speed=ARDUPILOT_SPEED if paced else 1.0,
        record=False,
        wall_timeout_s=600.0,
    )
    src = s.sensors.position_source
    expected = (
        sitl.px4_sitl_params(s.vehicle, src)
        if autopilot == "px4"
        else sitl.ardupilot_sitl_params(s.arm.ardupilot_servo, src)
    )
    _check(res.out_dir, res.summary, autopilot, expected)
    if s.run.duration_s is None:  # the run ran to the firmware's own limit, as the plant was told
        ran = load_scenario(res.out_dir / "scenario.toml")
        assert ran.run.duration_s == DEFAULT_DURATION_S[autopilot]
    if src == "mocap":
        # issue 12: the estimate within 2 cm of the truth (p95 |dz|, |dxy|, summary.py windows)
        comp = json.loads((res.out_dir / "companion.json").read_text())
        assert comp["mocap_forwarded"] > 0 and comp["mocap_dropped"] == 0, comp
        assert position_failures(res.summary) == [], res.summary["position_error_p95_m"]
    return res.out_dir


@PX4
@pytest.mark.parametrize("case", [1, 2, 3, 4, 5, 6])
def test_paper_case_with_real_px4(case: int, tmp_path: Path) -> None:
    # the case as a user runs it (udt-sitl run --case N --autopilot px4): PX4's own limit
    _fly_and_check(load_case(case), "px4", tmp_path)


@ARDUPILOT
@pytest.mark.parametrize("case", [1, 2, 3, 4, 5, 6])
def test_paper_case_with_real_ardupilot(case: int, tmp_path: Path) -> None:
    # the case as a user runs it, GPS lock and EKF3 start-up in ArduPilot's own limit
    _fly_and_check(load_case(case), "ardupilot", tmp_path)


#: Two of the README's other poses, one on each side of the vertical: the bounds are not fitted
#: to Table I (the surface leaning either way, a larger roll than any case).
OTHER_POSES = [(45.0, 12.0), (-75.0, -20.0)]


def _pose(beta_deg: float, roll_deg: float) -> Scenario:
    return apply_overrides(
        load_case(3), beta_deg=beta_deg, roll_deg=roll_deg, duration_s=DURATION_S
    )


@PX4
@pytest.mark.parametrize(("beta_deg", "roll_deg"), OTHER_POSES)
def test_other_pose_with_real_px4(beta_deg: float, roll_deg: float, tmp_path: Path) -> None:
    _fly_and_check(_pose(beta_deg, roll_deg), "px4", tmp_path)


@ARDUPILOT
@pytest.mark.parametrize(("beta_deg", "roll_deg"), OTHER_POSES)
def test_other_pose_with_real_ardupilot(beta_deg: float, roll_deg: float, tmp_path: Path) -> None:
    _fly_and_check(_pose(beta_deg, roll_deg), "ardupilot", tmp_path)


@pytest.mark.parametrize(
    "autopilot", [pytest.param("px4", marks=PX4), pytest.param("ardupilot", marks=ARDUPILOT)]
)
def test_the_lab_setup_flies_on_the_forwarded_mocap_pose(autopilot: str, tmp_path: Path) -> None:
    # issue 12 item 4: PX4 EKF2_EV_CTRL / ArduPilot VISO_TYPE + EK3_SRC1_* (read back), the
    # companion forwarding the plant's mocap pose, the estimate within 2 cm of the truth
    s = load_case(3).override({**MOCAP, "run.duration_s": DURATION_S})
    _fly_and_check(s, autopilot, tmp_path)


@PX4
def test_a_parameter_px4_never_confirms_stops_the_run_before_flight(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A parameter this PX4 lacks: px4-rc.params' `param set` of it fails, PX4 answers no
    # PARAM_REQUEST_READ for it, and the companion stops before arming, naming it.
    s = apply_overrides(load_case(3), duration_s=60.0)
    known = sitl.px4_sitl_params(s.vehicle)
    monkeypatch.setattr(sitl, "PX4_SITL_PARAMS", {**sitl.PX4_SITL_PARAMS, "UDT_NO_SUCH": 1.0})
    res = run(s, tmp_path / "px4run", autopilot="px4", record=False, wall_timeout_s=300.0)
    sm = res.summary
    assert not sm["mission_ok"]
    comp = json.loads((res.out_dir / "companion.json").read_text())
    assert "UDT_NO_SUCH not read back" in comp["abort_reason"], comp
    assert comp["params_read_back"] == pytest.approx(known, rel=1e-6)  # the rest did come
    assert "TAKEOFF" not in [t["phase"] for t in comp["transitions"]]


@ARDUPILOT
@pytest.mark.parametrize("signing", [True, False], ids=["signed", "unsigned"])
def test_ardupilot_signs_and_refuses_a_strangers_unsigned_disarm(
    signing: bool, tmp_path: Path
) -> None:
    # issue 13 item 3: the companion gives ArduPilot the run's key (SETUP_SIGNING), after which
    # ArduPilot signs on every link and refuses unsigned frames on all but SERIAL0 (the
    # companion's). A stranger on SERIAL1 (the GCS port) sees signed frames and its unsigned
    # force-disarm and LAND during the push change nothing: the mission ends DONE. With
    # --no-signing the same two commands are obeyed, as ArduPilot does without a key.
    import socket
    import threading

    from pymavlink.dialects.v20 import common as mav

    from udt_sitl.harness.launcher import Stack

    seen: dict[str, Any] = {"signed": 0, "frames": 0}
    stop = threading.Event()

    def stranger(port: int) -> None:
        rx = mav.MAVLink(None, 77, 1)
        rx.robust_parsing = True
        tx = mav.MAVLink(None, 77, 1)
        with socket.create_connection(("127.0.0.1", port), timeout=10.0) as s:
            s.settimeout(0.2)
            while not stop.is_set():
                try:
                    data = s.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    return
                for m in rx.parse_buffer(data) or []:
                    if m.get_type() == "BAD_DATA":
                        continue
                    seen["frames"] += 1
                    seen["signed"] += bool(m.get_header().incompat_flags & 1)
                if seen.get("phase") and "sent" not in seen:
                    # MAV_CMD_COMPONENT_ARM_DISARM 0 with 21196 (force), then LAND (mode 9)
                    for cmd in (
                        mav.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),
                        mav.MAVLink_command_long_message(1, 1, 176, 0, 1, 9, 0, 0, 0, 0, 0),
                    ):
                        s.sendall(cmd.pack(tx))
                    seen["sent"] = seen["phase"]

    threads: list[threading.Thread] = []

    def during(st: Stack) -> None:
        if not threads and st.sitl is not None and st.phase == "TAKEOFF":
            th = threading.Thread(target=stranger, args=(st.sitl.gcs_port,), daemon=True)
            th.start()
            threads.append(th)
        if st.phase == "HOLD":
            seen["phase"] = st.phase

    s = apply_overrides(load_case(3), duration_s=DURATION_S)
    try:
        res = run(s, tmp_path / "aprun", autopilot="ardupilot", realtime=True,
                  speed=ARDUPILOT_SPEED, record=False, wall_timeout_s=600.0, during=during,
                  signing=signing)  # fmt: skip
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=10)
    comp = json.loads((res.out_dir / "companion.json").read_text())
    assert seen.get("sent") == "HOLD", seen
    if not signing:
        assert not res.summary["signed"] and seen["signed"] == 0, seen
        assert not res.summary["mission_ok"], "an unsigned stranger's disarm was not obeyed"
        return
    assert res.summary["signed"] and comp["signing_setups"] >= 1, comp
    # every frame ArduPilot sent the stranger was signed (it connected in TAKEOFF, long after
    # the key): SERIAL1 sends its 1 Hz HEARTBEAT and the status texts until a GCS asks for more
    assert seen["frames"] >= 10 and seen["signed"] == seen["frames"], seen
    assert res.summary["mission_ok"], comp.get("abort_reason")
