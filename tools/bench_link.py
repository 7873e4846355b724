#!/usr/bin/env python3
"""Link codec micro-benchmark: pack / parse microseconds per message, ours vs pymavlink (issue 6).

    .venv/bin/python tools/bench_link.py [--number N] [--repeat R] [--json]

Rows (CPU time, `time.process_time`, best of --repeat runs of --number calls each; ours and
pymavlink's runs alternate, so that both see the host in the same state):

* ``encode NAME``: ``Link.encode(msg)`` against pymavlink's ``msg.pack(mav)``;
* ``parse NAME``: ``Link.feed(frame)`` of one frame against pymavlink's ``parse_buffer``;
* ``parse companion datagram``: the five telemetry messages the companion receives per control
  step (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ACTUATOR_OUTPUT_STATUS, NAMED_VALUE_FLOAT,
  HIGHRES_IMU) in one datagram, as in ``tools/bench_companion.py``;
* ``px4_sim ...``: the plant / autopilot codec calls of every 4 ms tick (MavlinkPacker,
  FrameParser.feed, decode_hil_sensor, decode_hil_actuator_controls); the packers and
  FrameParser.feed against pymavlink's ``pack`` / ``parse_buffer`` of the same messages, the
  payload decoders ours only;
* ``autopilot ...``: the simulated autopilot's hot paths, its HIGHRES_IMU stream frame
  (``offboard_api.frame_flat``) and its simulator-link read (``SimConnection._split``), against
  pymavlink.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import timeit
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from firmware_interface import px4_sim
from firmware_interface.autopilot import offboard_api
from firmware_interface.autopilot.sim_side import SimConnection
from firmware_interface.mavlink import Link, mavlink2


def _best_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    t = timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)
    return 1e6 * min(t) / number


def _pair(
    ours: Callable[[], object], ref: Callable[[], object], number: int, repeat: int
) -> dict[str, float]:
    """Ours against pymavlink, their runs alternated: a shared host's speed changes over
    seconds (here up to 2x), and two series taken one after the other would see two hosts."""
    t_ours, t_ref = [], []
    for _ in range(repeat):
        t_ours.append(_best_us(ours, number, 1))
        t_ref.append(_best_us(ref, number, 1))
    return {"ours_us": min(t_ours), "pymavlink_us": min(t_ref)}


def _messages() -> list[Any]:
    m = mavlink2
    return [
        m.MAVLink_attitude_quaternion_message(1234, 0.99, 0.01, -0.02, 0.1, 0.001, 0.002, 0.003),
        m.MAVLink_local_position_ned_message(1234, 0.1, -0.2, -1.0, 0.01, 0.02, -0.03),
        m.MAVLink_actuator_output_status_message(1234567, 4, [0.55] * 4 + [0.0] * 28),
        m.MAVLink_named_value_float_message(1234, b"ARM_JOINT", 0.25),
        m.MAVLink_highres_imu_message(
            1234567, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013.0, 0, 0, 20.0, 0x3F
        ),
        m.MAVLink_hil_sensor_message(
            1234567,
            0.1,
            0.2,
            -9.8,
            0.01,
            0.02,
            0.03,
            0.2,
            0.0,
            0.4,
            1013.0,
            0.0,
            10.0,
            20.0,
            0x1FFF,
            0,
        ),
        m.MAVLink_heartbeat_message(2, 12, 129, 393216, 4, 3),
        m.MAVLink_set_attitude_target_message(
            1234, 1, 1, 0x07, [0.99, 0.01, -0.02, 0.1], 0.0, 0.0, 0.0, 0.55
        ),
        m.MAVLink_hil_actuator_controls_message(1234567, [0.5] * 4 + [0.0] * 12, 129, 1),
    ]


def run(number: int, repeat: int) -> dict[str, dict[str, float]]:
    rows: dict[str, dict[str, float]] = {}
    link = Link("udpout:127.0.0.1:9", source_system=1, source_component=1)
    ref = mavlink2.MAVLink(None, 1, 1)
    ref.robust_parsing = True
    try:
        frames = []
        for msg in _messages():
            name = msg.get_type()
            frame = link.encode(msg)
            frames.append(frame)
            rows[f"encode {name}"] = _pair(
                partial(link.encode, msg), partial(msg.pack, ref), number, repeat
            )
            rows[f"parse {name}"] = _pair(
                partial(link.feed, frame), partial(ref.parse_buffer, frame), number, repeat
            )
        dgram = b"".join(frames[:5])
        rows["parse companion datagram"] = _pair(
            lambda: link.feed(dgram), lambda: ref.parse_buffer(dgram), number, repeat
        )
    finally:
        link.close()

    packer = px4_sim.MavlinkPacker(1, 200)
    acc, gyro, mag = (0.1, 0.2, -9.8), (0.01, 0.02, 0.03), (0.2, 0.0, 0.4)

    def sensor() -> bytes:
        return packer.hil_sensor(1234567, acc, gyro, mag, 1013.0, 0.0, 10.0, 20.0, 0x1FFF)

    def gps() -> bytes:
        return packer.hil_gps(1234567, 473977418, 85455939, 488000, (10, -20, 5), 30, 40, 22, 9000)

    def state_q() -> bytes:
        return packer.hil_state_quaternion(
            1234567,
            (0.99, 0.01, -0.02, 0.1),
            (0.01, 0.02, 0.03),
            473977418,
            85455939,
            488000,
            (10, -20, 5),
            (1, 2, -1000),
        )

    controls = [0.5, 0.5, 0.5, 0.5] + [0.0] * 12

    def act() -> bytes:
        return packer.hil_actuator_controls(1234567, controls, 129, 1)

    def nvf() -> bytes:
        return packer.named_value_float(1234, b"ARM_JOINT", 0.25)

    pm = mavlink2.MAVLink(None, 1, 200)
    pm.robust_parsing = True
    pm_sensor = pm.hil_sensor_encode(1234567, *acc, *gyro, *mag, 1013.0, 0.0, 10.0, 20.0, 0x1FFF, 0)
    pm_act = pm.hil_actuator_controls_encode(1234567, controls, 129, 1)
    tick_in = sensor() + state_q()  # what the autopilot reads per plant tick (GPS less often)
    act_frame = act()
    parser = px4_sim.FrameParser()
    sensor_payload = parser.feed(sensor())[0].payload
    act_payload = parser.feed(act_frame)[0].payload
    split = SimConnection("tcp:127.0.0.1:1")._split  # the autopilot's frame path, no socket
    imu = (
        1234567,
        0.1,
        0.2,
        -9.8,
        0.01,
        0.02,
        0.03,
        0.0,
        0.0,
        0.0,
        1013.0,
        0.0,
        0.0,
        20.0,
        0x3F,
        0,
    )
    pm_imu = pm.highres_imu_encode(*imu)
    w_imu = offboard_api._W_HIGHRES_IMU
    imu_link = Link("udpout:127.0.0.1:9", source_system=1, source_component=1)
    ref_only: dict[str, Callable[[], object] | None] = {
        "px4_sim hil_sensor": partial(pm_sensor.pack, pm),
        "px4_sim hil_actuator_controls": partial(pm_act.pack, pm),
        "px4_sim FrameParser.feed sensor+state_q": partial(pm.parse_buffer, tick_in),
        "px4_sim FrameParser.feed actuator_controls": partial(pm.parse_buffer, act_frame),
        "autopilot SimConnection._split sensor+state_q": partial(pm.parse_buffer, tick_in),
        "autopilot frame_flat HIGHRES_IMU": partial(pm_imu.pack, pm),
    }
    try:
        for name, fn in (
            ("px4_sim hil_sensor", sensor),
            ("px4_sim hil_gps", gps),
            ("px4_sim hil_state_quaternion", state_q),
            ("px4_sim hil_actuator_controls", act),
            ("px4_sim named_value_float", nvf),
            ("px4_sim FrameParser.feed sensor+state_q", lambda: parser.feed(tick_in)),
            ("px4_sim FrameParser.feed actuator_controls", lambda: parser.feed(act_frame)),
            ("px4_sim decode_hil_sensor", lambda: px4_sim.decode_hil_sensor(sensor_payload)),
            (
                "px4_sim decode_hil_actuator_controls",
                lambda: px4_sim.decode_hil_actuator_controls(act_payload),
            ),
            ("autopilot SimConnection._split sensor+state_q", lambda: split(tick_in)),
            (
                "autopilot frame_flat HIGHRES_IMU",
                lambda: offboard_api.frame_flat(imu_link, w_imu, imu),
            ),
        ):
            ref_fn = ref_only.get(name)
            if ref_fn is None:
                rows[name] = {"ours_us": _best_us(fn, number, repeat)}
            else:
                rows[name] = _pair(fn, ref_fn, number, repeat)
    finally:
        imu_link.close()
    return rows


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--number", type=int, default=20000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    rows = run(a.number, a.repeat)
    if a.json:
        print(json.dumps(rows, indent=2))
        return 0
    for name, r in rows.items():
        ref = r.get("pymavlink_us")
        extra = f"   pymavlink {ref:6.2f} us  ({ref / r['ours_us']:.1f}x)" if ref else ""
        print(f"{name:45s} {r['ours_us']:6.2f} us{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
