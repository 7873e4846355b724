#!/usr/bin/env python3
"""The issue's reference loop: how fast a bare two-process lockstep can go on this machine.

    .venv/bin/python tools/bench_bare_loop.py [--seconds S] [--repeat R] [--json]

Issue 6 gives the whole stack's speed goal (20x) against "a bare two-process lockstep loop
(PyBullet 4 substeps + HIL_SENSOR out, HIL_ACTUATOR_CONTROLS back, pymavlink both ends, TCP
loopback) runs about 15x; in one process the same work is about 70x" on its machine class. This
tool is that loop and nothing more, so a figure of ``tools/bench_stack.py`` can be read against
the machine it ran on:

- ``two_process``: a "plant" here (one box in PyBullet, the thrust of the last answer applied,
  one ``stepSimulation`` of 4 x 1 ms, a HIL_SENSOR packed by pymavlink and sent over TCP) and a
  peer process (parses it with pymavlink, answers with a pymavlink HIL_ACTUATOR_CONTROLS); the
  plant waits for the answer before its next tick (exact lockstep, no pipelining, nothing
  pinned);
- ``one_process``: the same work in this process with no socket (pack, parse, answer, parse).
RTF = sim seconds per wall second (one tick = 4 ms of sim time); best and median of --repeat.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time
from typing import Any

TICK_S = 0.004
SUBSTEPS = 4


def _mav() -> Any:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    return mav


def _world() -> tuple[Any, int, int]:
    import pybullet as pb

    cid = pb.connect(pb.DIRECT)
    pb.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
    pb.setPhysicsEngineParameter(fixedTimeStep=TICK_S, numSubSteps=SUBSTEPS, physicsClientId=cid)
    plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
    pb.createMultiBody(0.0, plane, physicsClientId=cid)
    box = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.2, 0.2, 0.05], physicsClientId=cid)
    body = pb.createMultiBody(1.5, box, basePosition=[0.0, 0.0, 1.0], physicsClientId=cid)
    return pb, cid, body


def _sensor(mav: Any, pb: Any, cid: int, body: int, t_us: int) -> bytes:
    pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
    _vel, ang = pb.getBaseVelocity(body, physicsClientId=cid)
    msg = mav.hil_sensor_encode(
        t_us, 0.0, 0.0, -9.81, ang[0], -ang[1], -ang[2], 0.2, 0.0, 0.4,
        1013.25, 0.0, -pos[2], 20.0, 0x1FFF,
    )  # fmt: skip
    return bytes(msg.pack(mav))


def _plant_tick(pb: Any, cid: int, body: int, thrust_n: float) -> None:
    pb.applyExternalForce(
        body, -1, [0.0, 0.0, thrust_n], [0.0, 0.0, 0.0], pb.LINK_FRAME, physicsClientId=cid
    )
    pb.stepSimulation(physicsClientId=cid)


def _answer(mav: Any, t_us: int) -> bytes:
    msg = mav.hil_actuator_controls_encode(t_us, [0.49] * 4 + [0.0] * 12, 0, 0)
    return bytes(msg.pack(mav))


def peer(port: int) -> None:
    """The "autopilot": parse each HIL_SENSOR, answer it."""
    mav = _mav()
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    while True:
        data = s.recv(4096)
        if not data:
            return
        for m in mav.parse_buffer(data) or []:
            if m.get_msgId() == 107:  # HIL_SENSOR
                s.sendall(_answer(mav, m.time_usec))


def two_process(ticks: int) -> float:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    proc = subprocess.Popen([sys.executable, __file__, "--peer", str(port)])
    try:
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pb, cid, body = _world()
        mav = _mav()
        thrust = 1.5 * 9.81
        t0 = time.perf_counter()
        for k in range(ticks):
            _plant_tick(pb, cid, body, thrust)
            conn.sendall(_sensor(mav, pb, cid, body, (k + 1) * 4000))
            got = None
            while got is None:
                data = conn.recv(4096)
                if not data:
                    raise RuntimeError("peer closed the link")
                for m in mav.parse_buffer(data) or []:
                    if m.get_msgId() == 93:  # HIL_ACTUATOR_CONTROLS
                        got = m
            thrust = 4.0 * got.controls[0] * 7.5
        wall = time.perf_counter() - t0
        conn.close()
        pb.disconnect(cid)
    finally:
        proc.wait(timeout=10)
        srv.close()
    return ticks * TICK_S / wall


def one_process(ticks: int) -> float:
    pb, cid, body = _world()
    plant_mav, ap_mav = _mav(), _mav()
    thrust = 1.5 * 9.81
    t0 = time.perf_counter()
    for k in range(ticks):
        _plant_tick(pb, cid, body, thrust)
        for m in ap_mav.parse_buffer(_sensor(plant_mav, pb, cid, body, (k + 1) * 4000)) or []:
            reply = _answer(ap_mav, m.time_usec)
        for m in plant_mav.parse_buffer(reply) or []:
            thrust = 4.0 * m.controls[0] * 7.5
    wall = time.perf_counter() - t0
    pb.disconnect(cid)
    return ticks * TICK_S / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=25.0, help="sim seconds per run")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--peer", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.peer is not None:
        peer(a.peer)
        return
    ticks = round(a.seconds / TICK_S)
    out: dict[str, Any] = {"ticks": ticks}
    for name, fn in (("two_process", two_process), ("one_process", one_process)):
        rtfs = [fn(ticks) for _ in range(a.repeat)]
        out[name] = {"rtf_best": max(rtfs), "rtf_median": statistics.median(rtfs), "rtfs": rtfs}
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        for name in ("two_process", "one_process"):
            r = out[name]
            print(f"{name:12s} {r['rtf_median']:6.1f}x median, {r['rtf_best']:6.1f}x best "
                  f"({', '.join(f'{x:.1f}' for x in r['rtfs'])})")  # fmt: skip


if __name__ == "__main__":
    main()
