"""Per-tick cost of the simulated autopilot (issue 4: target < 60 us per 4 ms tick on average).

Feeds synthetic HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION bytes (recorded in advance from
``firmware_interface.autopilot.synthetic.SyntheticPlant`` flying a hover, so the plant's cost is
not measured) through the autopilot in-process: frame parsing, estimator, commander,
controllers, mixer, HIL_ACTUATOR_CONTROLS packing and the offboard telemetry streams sent over
real loopback UDP links, as the full-lockstep stack runs them (``Autopilot._process`` of each
plant packet: HIL_SENSOR first, the ARM_JOINT relay): the truth at the rate the
autopilot asks the plant for (``sim_side.HIL_STATE_INTERVAL_US``), the onboard link with the
streams the companion asks for (``udt_sitl.companion.offboard``: ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
ACTUATOR_OUTPUT_STATUS, HIGHRES_IMU at its control rate, ATTITUDE, GLOBAL_POSITION_INT,
ATTITUDE_TARGET, ODOMETRY off) and a GCS link at PX4's lighter rates, as the launcher attaches
one, and the autopilot's record file written (unless --no-record). Reports CPU microseconds
(process time, less disturbed by other load) per tick.

    .venv/bin/python tools/bench_autopilot.py [--seconds 20] [--profile] [--no-record]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

from pymavlink.dialects.v20 import common as mav

from firmware_interface import frames
from firmware_interface.autopilot import commander as cmdr
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.autopilot.offboard_api import (
    M_ACTUATOR_OUTPUT_STATUS,
    M_ATTITUDE_QUATERNION,
    M_HIGHRES_IMU,
    M_LOCAL_POSITION_NED,
)
from firmware_interface.autopilot.sim_side import (
    HIL_STATE_INTERVAL_US,
    MSG_HIL_STATE_QUATERNION,
    SimConnection,
    pack_actuator_controls,
)
from firmware_interface.autopilot.synthetic import SyntheticPlant
from firmware_interface.mavlink import Link
from firmware_interface.px4_sim import FrameParser, MavlinkPacker
from firmware_interface.scenario import load_case

_UNUSED_STREAMS = (30, 33, 83, 331)  # udt_sitl.companion.offboard.UNUSED_STREAMS: switched off
_COMPANION_STREAMS = (
    M_ATTITUDE_QUATERNION,
    M_LOCAL_POSITION_NED,
    M_ACTUATOR_OUTPUT_STATUS,
    M_HIGHRES_IMU,
)


class _NullSim:
    """Stands in for the TCP connection: packs HIL_ACTUATOR_CONTROLS, writes nowhere."""

    def __init__(self) -> None:
        self.packer = MavlinkPacker(1, 1)
        self.last = b""

    def send_actuators(self, time_usec: int, controls: list[float], armed: bool) -> None:
        self.last = pack_actuator_controls(self.packer, time_usec, controls, armed)


def record_flight(seconds: float) -> tuple[list[list[bytes]], Autopilot]:
    """Fly a hover with the autopilot in the loop and keep each tick's plant bytes."""
    sc = load_case(3)
    ap = Autopilot(sc)
    pl = SyntheticPlant(sc, seed=2)
    fp = FrameParser()
    joint = MavlinkPacker(1, 200)
    joint_us = round(1e6 / sc.sensors.joint_rate_hz)
    ticks: list[list[bytes]] = []
    hover = ap.pos_ctl.hover_u
    q = frames.rot_to_quat(frames.euler_to_rot(math.radians(3.0), 0.0, 0.0))
    sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(q), 0, 0, 0, hover)
    for k in range(round(seconds * 250)):
        data = pl.frames()
        if pl.t_us % HIL_STATE_INTERVAL_US:  # the plant sends truth at the rate asked for
            data = [d for d in data if d[7] != MSG_HIL_STATE_QUATERNION]
        # The plant's packet order (sim/bridge.py): HIL_SENSOR first, then the rest of the
        # tick, with the arm joint angle at sensors.joint_rate_hz (relayed to the companion).
        data = [data[-1], *data[:-1]]
        if pl.t_us % joint_us == 0:
            data.append(joint.named_value_float(pl.t_us // 1000, b"ARM_JOINT", 0.1))
        ticks.append(data)
        for f in fp.feed(b"".join(data)):
            ap.handle_frame(f)
        if k == 750:
            ap.cmd_arm(False)
        if k >= 750 and k % 5 == 0:
            sp.thrust = hover * (1.1 if k < 1000 else 1.0)
            ap.on_attitude_target(sp)
        if k == 900:
            ap.cmd_set_mode(cmdr.OFFBOARD)
        pl.step(ap.controls)
    return ticks, ap


def bench(ticks: list[list[bytes]], profile: bool, record_to: str | None = None) -> None:
    sc = load_case(3)
    sink = Link("udpin:127.0.0.1:0")
    ap = Autopilot(sc, record_to=record_to)
    srv = ap.attach(Link(f"udpout:127.0.0.1:{sink.local_address[1]}", name="offboard"), "offboard")
    gcs_sink = Link("udpin:127.0.0.1:0")
    gcs = ap.attach(
        Link(f"udpout:127.0.0.1:{gcs_sink.local_address[1]}", name="gcs"), "gcs", gcs=True
    )
    # The companion's stream requests (udt_sitl.companion.offboard._request_streams) at sim time 0.
    iv = round(1e6 / sc.companion.control_rate_hz)
    for m in _UNUSED_STREAMS:
        srv.streams.set_interval(m, -1, 0)
    for m in _COMPANION_STREAMS:
        srv.streams.set_interval(m, iv, 0)
    ap.sim = _NullSim()  # type: ignore[assignment]
    split = SimConnection("tcp:127.0.0.1:1")._split  # the sim side's frame path, no socket
    hover = ap.pos_ctl.hover_u
    sp = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, hover)
    blobs = [b"".join(t) for t in ticks]
    prof = None
    if profile:
        from pyinstrument import Profiler

        prof = Profiler(interval=0.0002)
        prof.start()
    t_sink = 0.0
    t0 = time.process_time()
    for k, blob in enumerate(blobs):
        ap._process(split(blob))  # the main loop's per-read path
        if k == 750:
            ap.cmd_arm(False)
        if k >= 750 and k % 5 == 0:
            ap.on_attitude_target(sp)  # the companion's 50 Hz setpoint (decode not included)
        if k == 900:
            ap.cmd_set_mode(cmdr.OFFBOARD)
        if k % 50 == 0:
            srv.service()
            gcs.service()
            t1 = time.process_time()
            sink.poll(0.0)  # the receivers' cost is not the autopilot's
            gcs_sink.poll(0.0)
            t_sink += time.process_time() - t1
    dt = time.process_time() - t0 - t_sink
    ap.tap.close()
    if prof is not None:
        prof.stop()
        print(prof.output_text(unicode=False, color=False, show_all=False))
    n = len(blobs)
    print(
        f"autopilot: {n} ticks in {dt:.3f} s CPU = {dt / n * 1e6:.1f} us/tick "
        f"({n * 0.004 / dt:.0f}x real time for the autopilot alone); "
        f"{srv.link.counters.sent} + {gcs.link.counters.sent} telemetry messages sent "
        f"(onboard + gcs), armed={ap.commander.armed}, "
        f"mode={ap.commander.mode.name}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sim seconds to feed")
    ap.add_argument("--profile", action="store_true", help="pyinstrument profile of the loop")
    ap.add_argument(
        "--no-record", action="store_true", help="without the autopilot's record file (tap)"
    )
    args = ap.parse_args()
    ticks, _ = record_flight(args.seconds)
    if args.no_record:
        bench(ticks, args.profile)
        return
    with tempfile.TemporaryDirectory() as d:  # the records, as the launcher has them written
        bench(ticks, args.profile, os.path.join(d, "autopilot.jsonl"))


if __name__ == "__main__":
    main()
