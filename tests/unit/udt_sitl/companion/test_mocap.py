"""The indoor lab setup (issue 12 item 4): the plant's mocap stream, the companion's forwarding
and the firmware settings, checked on the wire.

PX4 (mavlink_receiver.cpp handle_message_odometry): frame_id MAV_FRAME_LOCAL_NED or LOCAL_FRD,
child MAV_FRAME_BODY_FRD; estimator VISION / VIO / UNKNOWN reach vehicle_visual_odometry, what
EKF2 fuses, MOCAP reaches vehicle_mocap_odometry, which EKF2 never reads. ArduPilot
(GCS_Common.cpp handle_odometry): only frame_id MAV_FRAME_LOCAL_FRD with child BODY_FRD."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from firmware_interface.dialects import ArduPilotDialect, Px4Dialect
from firmware_interface.mavlink import Link, mavlink2
from firmware_interface.scenario import ScenarioError, load_case
from udt_sitl.companion.mission import plan_mission
from udt_sitl.companion.offboard import OffboardNode
from udt_sitl.harness import sitl

MOCAP = {"sensors.mocap_rate_hz": 50.0, "sensors.position_source": "mocap"}


@pytest.fixture
def wire() -> Iterator[Link]:
    link = Link("udpout:127.0.0.1:9", source_system=250, source_component=197)
    yield link
    link.close()


def _odometry(estimator_type: int = 6, x: float = 1.5, t_us: int = 123_456_789) -> Any:
    return mavlink2.MAVLink_odometry_message(
        t_us, 1, 12, x, -0.25, -1.2, [0.9, 0.1, -0.2, 0.3],
        0.1, 0.2, 0.3, 0.01, 0.02, 0.03,
        [1e-6] + [0.0] * 20, [math.nan] + [0.0] * 20, 0, estimator_type, 100,
    )  # fmt: skip


@pytest.mark.parametrize(("dialect", "frame"), [(Px4Dialect(), 1), (ArduPilotDialect(), 20)])
def test_the_forwarded_pose_is_what_each_estimator_fuses(wire: Link, dialect, frame: int) -> None:
    (got,) = wire.feed(wire.encode(dialect.external_pose(_odometry())))
    assert got.get_type() == "ODOMETRY"
    assert got.frame_id == frame  # PX4: LOCAL_NED (north-aligned); ArduPilot: LOCAL_FRD or dropped
    assert got.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
    assert got.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_VISION  # not MOCAP (6): never fused
    # float32 on the wire: the pose as the mocap gave it
    assert (got.x, got.y, got.z) == pytest.approx((1.5, -0.25, -1.2), rel=1e-7)
    assert list(got.q) == pytest.approx([0.9, 0.1, -0.2, 0.3], rel=1e-7)
    assert got.time_usec == 123_456_789
    assert got.pose_covariance[0] == pytest.approx(1e-6, rel=1e-6)
    assert math.isnan(got.velocity_covariance[0])
    assert got.quality == 100


def test_arducopter_gets_the_lab_origin(wire: Link) -> None:
    d = ArduPilotDialect(target=(1, 1))
    assert d.external_pose_needs_origin and not Px4Dialect.external_pose_needs_origin
    (got,) = wire.feed(wire.encode(d.set_global_origin(47.397742, 8.545594, 488.0, 5_000_000)))
    assert got.get_type() == "SET_GPS_GLOBAL_ORIGIN"
    assert (got.target_system, got.latitude, got.longitude, got.altitude) == (
        1,
        473977420,
        85455940,
        488000,  # mm
    )


def test_the_sitl_is_set_up_for_mocap_only_when_the_scenario_asks() -> None:
    s = load_case(3)
    assert not set(sitl.PX4_MOCAP_PARAMS) & set(sitl.px4_sitl_params(s.vehicle))
    px4 = sitl.px4_sitl_params(s.vehicle, "mocap")
    assert {k: px4[k] for k in ("EKF2_EV_CTRL", "EKF2_HGT_REF", "EKF2_GPS_CTRL")} == {
        "EKF2_EV_CTRL": 15,  # horizontal + vertical position, velocity, yaw
        "EKF2_HGT_REF": 3,  # vision
        "EKF2_GPS_CTRL": 0,
    }
    ap = sitl.ardupilot_sitl_params(5, "mocap")
    assert ap["VISO_TYPE"] == 1 and ap["GPS1_TYPE"] == 0
    assert all(ap[f"EK3_SRC1_{k}"] == 6 for k in ("POSXY", "VELXY", "POSZ", "VELZ", "YAW"))
    assert "VISO_TYPE" not in sitl.ardupilot_sitl_params(5)


def test_a_mocap_position_source_without_a_stream_is_refused() -> None:
    with pytest.raises(ScenarioError, match=r"sensors\.mocap_rate_hz.*at least 20"):
        load_case(3).override({"sensors.position_source": "mocap"})
    with pytest.raises(ScenarioError, match=r"sensors\.position_source.*gps, mocap"):
        load_case(3).override({"sensors.position_source": "vicon"})


class _Recorder:
    def __init__(self) -> None:
        self.sent: list[Any] = []

    def send_many(self, msgs: list[Any]) -> None:
        self.sent.extend(msgs)


def test_the_companion_forwards_poses_and_drops_what_is_not_one() -> None:
    s = load_case(3).override(MOCAP)
    link = _Recorder()
    node = OffboardNode(s, plan_mission(s), link, Px4Dialect(), "px4")  # type: ignore[arg-type]
    node.forward_mocap([_odometry(t_us=123_456_789 - 20_000)])
    assert link.sent == [] and node.mocap_forwarded == 0  # no autopilot heard yet
    node.heartbeats = 1
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    t0 = 123_456_789
    node.forward_mocap(
        [
            _odometry(t_us=t0),
            _odometry(x=math.nan, t_us=t0 + 20_000),
            hb,
            _odometry(x=2.0, t_us=t0 + 20_000),
            _odometry(x=9.0, t_us=t0 + 20_000),  # the same time again
            _odometry(x=9.0, t_us=t0 + 10_000),  # backwards
            _odometry(x=9.0, t_us=2**62),  # a forged far-future sample
            _odometry(x=2.5, t_us=t0 + 40_000),  # the stream goes on
        ]
    )
    assert [m.x for m in link.sent] == [1.5, 2.0, 2.5]
    assert node.mocap_forwarded == 3 and node.mocap_dropped == 5


def test_the_plant_streams_odometry_to_the_mocap_port() -> None:
    from sim.mocap import MocapStream
    from sim.plant import Plant

    s = load_case(3).override(MOCAP)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)  # wall-clock bound on a loopback datagram that is sent before the wait
    plant = Plant(s, np.random.default_rng(1))
    stream = MocapStream(plant, rx.getsockname())
    try:
        for _ in range(250):  # 1 s of 4 ms ticks at 50 Hz: 50 samples
            plant.step([0.0] * 4, 0.0)
            stream(plant)
        link = Link("udpout:127.0.0.1:9")
        got = []
        while len(got) < stream.sent:
            got += link.feed(rx.recv(512))
        link.close()
    finally:
        stream.close()
        plant.close()
        rx.close()
    assert stream.sent == 50 and len(got) == 50
    m = got[-1]
    assert m.get_type() == "ODOMETRY" and m.get_srcSystem() == 250
    assert m.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_MOCAP  # the mocap system's own label
    # the vehicle at rest on the ground: NED z = -(CoG height 0.03 m), within 5 sigma of the
    # 1 mm mocap noise
    assert (m.x, m.y, m.z) == pytest.approx((0.0, 0.0, -0.03), abs=5e-3)
    assert m.pose_covariance[0] == pytest.approx(s.sensors.mocap_noise_m**2, rel=1e-6)
    assert [t.time_usec for t in got] == sorted(t.time_usec for t in got)


def _stepping_node(monkeypatch: pytest.MonkeyPatch) -> tuple[OffboardNode, list[int]]:
    """A companion node whose control step only notes the IMU time it was called with."""
    s = load_case(3)
    node = OffboardNode(s, plan_mission(s), _Recorder(), Px4Dialect(), "px4")  # type: ignore[arg-type]
    stepped: list[int] = []
    monkeypatch.setattr(node, "step", lambda t, a, g: stepped.append(t))
    return node, stepped


def test_the_companion_drops_a_forward_jump_of_the_imu_clock_unless_it_persists(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # (here beside the other stream checks of the node: its time-stamp guard on HIGHRES_IMU)
    from udt_sitl.companion import offboard

    node, stepped = _stepping_node(monkeypatch)

    def imu(t_us: int) -> Any:
        return mavlink2.MAVLink_highres_imu_message(t_us, 0, 0, -9.8, *([0.0] * 10), 0x1FFF, 0)

    for t in (1_000_000, 1_004_000, 2**62, 1_008_000):  # one forged sample among real ones
        node._on_imu(imu(t))
    assert stepped == [1_000_000, 1_004_000, 1_008_000] and node.imu_jumps == 1
    # a real clock move (the autopilot rebooted, a long outage): followed after
    # IMU_RESYNC_SAMPLES consistent samples
    later = [60_000_000 + 4000 * k for k in range(offboard.IMU_RESYNC_SAMPLES + 2)]
    for t in later:
        node._on_imu(imu(t))
    assert stepped[3:] == later[offboard.IMU_RESYNC_SAMPLES - 1 :]


def test_the_companion_drops_and_counts_stale_and_non_finite_imu_samples(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    node, stepped = _stepping_node(monkeypatch)

    def imu(t_us: int, gx: float = 0.0) -> Any:
        return mavlink2.MAVLink_highres_imu_message(t_us, 0, 0, -9.8, gx, *([0.0] * 9), 0x1FFF, 0)

    for m in (imu(1_000_000), imu(996_000), imu(1_004_000, math.nan), imu(1_004_000)):
        node._on_imu(m)
    # the one back in time and the NaN gyro are dropped, counted, and move no clock
    assert stepped == [1_000_000, 1_004_000]
    assert (node.imu_stale, node.imu_nonfinite, node.t_us) == (1, 1, 1_004_000)
