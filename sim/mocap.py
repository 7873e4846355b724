"""The plant's motion-capture system: the pose stream a lab's mocap server sends (issue 12).

Each ``sensors.mocap_rate_hz`` sample of the plant's sensor suite (sim/sensors.py: position
and attitude with white noise) leaves as one MAVLink 2 ODOMETRY datagram to the companion's
mocap port (UDP, ``udt-sim --mocap-to HOST:PORT``), the way a lab bridges its mocap server
(VRPN, NatNet) to the companion computer. The companion forwards it to the autopilot
(udt_sitl/companion/offboard.py); nothing of it goes over the simulator link.

The datagram: time_usec the sample's sim time; frame_id MAV_FRAME_LOCAL_NED with the world's
origin and north (the plant's W, as a surveyed lab frame); child_frame_id MAV_FRAME_BODY_FRD;
estimator_type MAV_ESTIMATOR_TYPE_MOCAP; the pose covariance's diagonal the scenario's noise
(sensors.mocap_noise_m, mocap_noise_rad), the velocity covariance unknown (NaN).
"""

from __future__ import annotations

import math
import socket
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_interface.px4_sim import MavlinkPacker
from sim.plant import Plant

#: The mocap server's MAVLink identity: a system of its own, component 197
#: (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, the closest standard one).
MOCAP_SYSID = 250
MOCAP_COMPID = 197
MAV_FRAME_LOCAL_NED = mav.MAV_FRAME_LOCAL_NED
MAV_FRAME_BODY_FRD = mav.MAV_FRAME_BODY_FRD
MAV_ESTIMATOR_TYPE_MOCAP = mav.MAV_ESTIMATOR_TYPE_MOCAP
#: indices of the diagonal in a 21-element upper-triangular 6x6 covariance (row-major)
_DIAG = (0, 6, 11, 15, 18, 20)


class MocapStream:
    """A bridge hook: after each tick with a new mocap sample, one ODOMETRY datagram out."""

    def __init__(self, plant: Plant, address: tuple[str, int], sock: Any = None) -> None:
        """``sock``: a connected datagram socket to send on (an in-process
        ``firmware_interface.mavlink.memory.MemorySocket``) instead of one to ``address``."""
        cfg = plant.scenario.sensors
        self.address = address
        self.packer = MavlinkPacker(MOCAP_SYSID, MOCAP_COMPID)
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # send-only: connected, so the kernel delivers nothing from anyone to this socket
            sock.connect(address)
        self.sock = sock
        var_p = cfg.mocap_noise_m**2 if cfg.noise else 0.0
        var_r = cfg.mocap_noise_rad**2 if cfg.noise else 0.0
        cov = [0.0] * 21
        for k, i in enumerate(_DIAG):
            cov[i] = var_p if k < 3 else var_r
        self._pose_cov = cov
        self._vel_cov = [math.nan] + [0.0] * 20
        self.sent = 0
        self.send_errors = 0

    def __call__(self, plant: Plant) -> None:
        s = plant.sensors
        if not s.mocap_updated or s.mocap is None:
            return
        m = s.mocap
        frame = self.packer.pack(
            "ODOMETRY",
            time_usec=m.time_us,
            frame_id=MAV_FRAME_LOCAL_NED,
            child_frame_id=MAV_FRAME_BODY_FRD,
            x=m.pos_ned[0],
            y=m.pos_ned[1],
            z=m.pos_ned[2],
            q=m.q_ned_frd,
            vx=m.vel_frd[0],
            vy=m.vel_frd[1],
            vz=m.vel_frd[2],
            rollspeed=m.omega_frd[0],
            pitchspeed=m.omega_frd[1],
            yawspeed=m.omega_frd[2],
            pose_covariance=self._pose_cov,
            velocity_covariance=self._vel_cov,
            estimator_type=MAV_ESTIMATOR_TYPE_MOCAP,
            quality=100,
        )
        try:
            self.sock.send(frame)
            self.sent += 1
        except OSError:
            # nobody listening yet (ICMP port unreachable on loopback): a mocap server streams on
            self.send_errors += 1

    def close(self) -> None:
        self.sock.close()
