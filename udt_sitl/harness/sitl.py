"""Real SITL firmware as a program of a run: PX4 (``px4_sitl``) and ArduCopter (``--model JSON``).

What a PX4 or ArduPilot developer does by hand to fly an external simulator, written once for
the launcher and the system tests (shared/firmware/README.md, PROTOCOLS.md sections 1-4):

* **Instances.** PX4 ``-i N`` moves its simulator port to 4560 + N and its onboard link to
  14580 + N -> 14540 + N (``px4-rc.mavlink``); ArduPilot ``-I N`` moves its JSON port to
  9002 + 10 N and its MAVLink ports to 5760 + 10 N (SERIAL0), 5762 + 10 N, 5763 + 10 N.
  ``claim_instance`` takes the lowest N whose ports are free and holds a lock file for it, so
  two runs side by side never pick the same one.
* **Working directory** in the run folder (``<out>/px4``, ``<out>/ardupilot``): parameters
  persist there (``parameters.bson``, ``eeprom.bin``), so it is made anew for every run, and the
  firmware's own log stays with the run (PX4 ``log/*/*.ulg``, ArduPilot ``logs/*.BIN``).
* **Parameters at boot.** PX4 sources the first ``px4-rc.params`` on PATH after the airframe
  and before any module starts: the one route that every PX4 from v1.14 on takes
  (``PX4_PARAM_<NAME>`` variables are read only by later start scripts; they are set too).
  ArduPilot takes a ``--defaults`` file. The companion reads every value back before arming
  (``udt-offboard --expect-param``).
* **Speed.** PX4 ``PX4_SIM_SPEED_FACTOR`` (its rcS scales the link-loss timeouts by it),
  ArduPilot ``--speedup``.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import re
import shutil
import socket
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from firmware_interface.scenario import VehicleConfig

__all__ = [
    "ARDUPILOT_MOCAP_PARAMS",
    "PX4_MOCAP_PARAMS",
    "PX4_SITL_PARAMS",
    "ArduPilotSitl",
    "Px4Sitl",
    "SitlError",
    "ardupilot_sitl_params",
    "claim_instance",
    "px4_bin_links",
    "px4_rc_params",
    "px4_sitl_params",
    "sitl_binary",
]

MAX_INSTANCES = 10  # PX4's onboard remote port stops moving past instance 9 (px4-rc.mavlink)


class SitlError(RuntimeError):
    """A SITL binary cannot be found or prepared (the message says which and why)."""


#: PX4 parameters of every SITL run against this plant. THR_MDL_FAC 1: the plant's rotors give
#: thrust k_f (c omega_max)^2 for a motor command c, and PX4's default 0 passes the normalized
#: thrust u through as c (T = u^2 T_max); at 1 PX4 outputs c = sqrt(u), so T = u T_max, the
#: companion's mapping (docs/INTERFACES.md). MC_RR_INT_LIM / MC_PR_INT_LIM 1: pinned at the
#: tool tip the vehicle needs a steady roll torque (the contact force's lever about the CoG)
#: beyond the default 0.3 of normalized torque, where the rate integrator saturated and PX4
#: held the roll 2.6 deg short of phi_d. MC_ROLLRATE_P 0.25 (none_iris 0.15): pinned at the
#: tip the vehicle turns about it, with many times its own roll inertia, and the Iris gain
#: left that roll mode lightly damped (docs/REAL_FIRMWARE.md); free air stays stable past
#: 0.6. On a real vehicle these belong to its motors and its tuning: the companion does not
#: set them.
PX4_SITL_PARAMS: dict[str, float] = {
    "THR_MDL_FAC": 1.0,
    "MC_RR_INT_LIM": 1.0,
    "MC_PR_INT_LIM": 1.0,
    "MC_ROLLRATE_P": 0.25,
}


#: EKF2 on the mocap pose the companion forwards (sensors.position_source = "mocap"), as a lab
#: sets it up: vision horizontal and vertical position, velocity and yaw (EKF2_EV_CTRL bits
#: 0-3), vision as the height reference (EKF2_HGT_REF 3), no GPS fusion (EKF2_GPS_CTRL 0).
PX4_MOCAP_PARAMS: dict[str, float] = {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0}
#: EKF3 on it: the pose from MAVLink (VISO_TYPE 1) as the source of horizontal and vertical
#: position and velocity and of yaw (EK3_SRC1_* 6, ExternalNav), and no GPS (GPS1_TYPE 0), as
#: indoors: the companion sends the EKF its origin (SET_GPS_GLOBAL_ORIGIN). With ArduPilot's
#: simulated GPS left on, the origin it set carried that GPS's height error (2 cm) into the
#: local position.
ARDUPILOT_MOCAP_PARAMS: dict[str, float] = {
    "VISO_TYPE": 1,
    "GPS1_TYPE": 0,
    "EK3_SRC1_POSXY": 6,
    "EK3_SRC1_VELXY": 6,
    "EK3_SRC1_POSZ": 6,
    "EK3_SRC1_VELZ": 6,
    "EK3_SRC1_YAW": 6,
}


def px4_sitl_params(vehicle: VehicleConfig, position_source: str = "gps") -> dict[str, float]:
    """PX4_SITL_PARAMS and the airframe's geometry as the plant's (as a Gazebo model and its
    airframe file agree): the rotor positions CA_ROTORn_PX / PY (FRD, m, PX4 quad-X order) and
    the moment coefficients CA_ROTORn_KM (drag torque over thrust, + for CCW), so that PX4's
    control allocation turns a normalized torque into the motor differential the plant
    answers to (none_iris assumes the Iris's 0.15 / 0.25 m and 0.05)."""
    out = dict(PX4_SITL_PARAMS)
    for i, (bearing, ccw) in enumerate(
        zip(vehicle.rotor_yaw_deg_frd, vehicle.rotor_ccw, strict=True)
    ):
        a = math.radians(bearing)
        out[f"CA_ROTOR{i}_PX"] = round(vehicle.rotor_arm_m * math.cos(a), 6)
        out[f"CA_ROTOR{i}_PY"] = round(vehicle.rotor_arm_m * math.sin(a), 6)
        out[f"CA_ROTOR{i}_KM"] = round(vehicle.k_m_over_k_f if ccw else -vehicle.k_m_over_k_f, 6)
    if position_source == "mocap":
        out.update(PX4_MOCAP_PARAMS)
    return out


def ardupilot_sitl_params(servo: int, position_source: str = "gps") -> dict[str, float]:
    """ArduCopter parameters of a SITL run against this plant: quad-X, thrust setpoints
    (GUID_OPTIONS 8) without angle boost (ATC_ANGLE_BOOST 0, as the companion's offboard_setup
    also sets it: the thrust sent is the collective thrust), the arm's servo free for
    DO_SET_SERVO over 1000..2000 us, and the motor thrust curve of the plant's rotors.
    ArduPilot sends PWM = MOT_PWM_MIN + (MAX - MIN) (SPIN_MIN + (SPIN_MAX - SPIN_MIN)
    sqrt-curve(thrust)); with MOT_THST_EXPO 1, SPIN_MIN 0, SPIN_MAX 1 and 1000..2000 us the
    plant's command c = (PWM - 1000) / 1000 is sqrt(thrust), so T = u T_max as for PX4 (the
    plant's thrust is k_f (c omega_max)^2). MOT_BAT_VOLT_MAX 0: no voltage scaling.
    ATC_RAT_RLL_P 0.35 (default 0.135): in contact the vehicle turns about the tool tip, and
    the default left that roll mode lightly damped (docs/REAL_FIRMWARE.md); free air stays
    stable past 0.7. On a real vehicle these belong to its motors and its tuning."""
    out: dict[str, float] = {
        "FRAME_CLASS": 1,
        "FRAME_TYPE": 1,
        "GUID_OPTIONS": 8,
        "ATC_ANGLE_BOOST": 0,
        f"SERVO{servo}_FUNCTION": 0,
        f"SERVO{servo}_MIN": 1000,
        f"SERVO{servo}_MAX": 2000,
        f"SERVO{servo}_TRIM": 1500,
        "MOT_THST_EXPO": 1,
        "MOT_SPIN_ARM": 0,
        "MOT_SPIN_MIN": 0,
        "MOT_SPIN_MAX": 1,
        "MOT_PWM_MIN": 1000,
        "MOT_PWM_MAX": 2000,
        "MOT_BAT_VOLT_MAX": 0,
        "ATC_RAT_RLL_P": 0.35,
    }
    if position_source == "mocap":
        out.update(ARDUPILOT_MOCAP_PARAMS)
    return out


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def px4_rc_params(params: dict[str, float]) -> str:
    """A ``px4-rc.params`` that sets each parameter (PX4's rcS sources it from PATH)."""
    body = "".join(f"param set {k} {_num(v)}\n" for k, v in params.items())
    return "#!/bin/sh\n# udt-sitl: the SITL parameters of this run\n" + body


def px4_bin_links(binary: Path, bindir: Path) -> None:
    """``bindir/px4`` and one ``px4-NAME`` link to it for each ``alias NAME=`` of the build's
    ``px4-alias.sh`` (copied too): PX4's start script runs its commands through them, and a
    copy of a build may have lost them as links (shared/firmware/README.md)."""
    (bindir / "px4").symlink_to(binary)
    alias = binary.parent / "px4-alias.sh"
    text = alias.read_text() if alias.is_file() else ""
    (bindir / "px4-alias.sh").write_text(text)
    for name in re.findall(r"^alias ([A-Za-z0-9_]+)=", text, flags=re.M):
        if name != "set":
            (bindir / f"px4-{name}").symlink_to("px4")


def sitl_binary(var: str, environ: dict[str, str] | None = None) -> Path:
    """The executable an environment variable names (a path, or a name on PATH), absolute:
    the firmware runs in a working directory of its own."""
    env = os.environ if environ is None else environ
    value = env.get(var)
    if not value:
        raise SitlError(f"{var} is not set: point it at the SITL binary (see the README)")
    p = Path(value)
    if not p.is_file() or not os.access(p, os.X_OK):
        found = shutil.which(value)
        if found is None:
            raise SitlError(f"{var}={value} is not an executable file")
        p = Path(found)
    return p.resolve()


def _free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            # a TCP port whose last connection lingers in TIME_WAIT is free to a listener that
            # sets SO_REUSEADDR, as the firmware's and the plant's do; a listening one is not
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass
class Claim:
    """An instance number held for this process (a lock file, released on ``release``)."""

    instance: int
    lock: IO[str] | None = None

    def release(self) -> None:
        if self.lock is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self.lock, fcntl.LOCK_UN)
            self.lock.close()
            self.lock = None


def claim_instance(kind: str, ports_of: dict[int, list[tuple[int, int]]] | None = None) -> Claim:
    """The lowest instance of ``kind`` ("px4" or "ardupilot") whose ports are all free on
    loopback, locked for this process (``flock`` on a file in the temp folder) so that a run
    started at the same moment takes the next one."""
    table = ports_of if ports_of is not None else {i: _ports(kind, i) for i in range(MAX_INSTANCES)}
    for i, ports in sorted(table.items()):
        path = Path(tempfile.gettempdir()) / f"udt-sitl-{kind}-{i}.lock"
        f = path.open("a")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if all(_free(p, k) for p, k in ports):
            return Claim(i, f)
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
    raise SitlError(f"no free {kind} SITL instance: every one of 0..{len(table) - 1} is in use")


def _ports(kind: str, i: int) -> list[tuple[int, int]]:
    tcp, udp = socket.SOCK_STREAM, socket.SOCK_DGRAM
    if kind == "px4":
        return [(4560 + i, tcp), (14540 + i, udp), (14580 + i, udp), (18570 + i, udp)]
    return [
        (9002 + 10 * i, udp),
        (9003 + 10 * i, udp),
        (5760 + 10 * i, tcp),
        (5762 + 10 * i, tcp),
        (5763 + 10 * i, tcp),
    ]


@dataclass
class Px4Sitl:
    """PX4 SITL, airframe 10016 none_iris, connecting to the plant as a TCP client."""

    binary: Path
    work: Path
    instance: int = 0
    params: dict[str, float] = field(default_factory=lambda: dict(PX4_SITL_PARAMS))
    speed: float | None = None

    @property
    def sim_port(self) -> int:
        return 4560 + self.instance

    @property
    def offboard_port(self) -> int:
        """Where PX4's onboard link sends (the companion listens here)."""
        return 14540 + self.instance

    @property
    def gcs_local_port(self) -> int:
        """PX4's GCS link listens here and sends to 14550 until a partner writes to it."""
        return 18570 + self.instance

    @property
    def bindir(self) -> Path:
        return self.work / "bin"

    def prepare(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)  # parameters persist in parameters.bson
        self.bindir.mkdir(parents=True)
        px4_bin_links(self.binary, self.bindir)
        (self.bindir / "px4-rc.params").write_text(px4_rc_params(self.params))

    def env(self, base: dict[str, str]) -> dict[str, str]:
        env = {
            **base,
            "PX4_SYS_AUTOSTART": "10016",
            "PX4_SIM_MODEL": "none_iris",
            "PX4_SIM_HOSTNAME": "127.0.0.1",
            "PATH": f"{self.bindir}{os.pathsep}{base.get('PATH', os.defpath)}",
            **{f"PX4_PARAM_{k}": _num(v) for k, v in self.params.items()},
        }
        if self.speed is not None and self.speed != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = _num(self.speed)
        return env

    def argv(self) -> list[str]:
        etc = self.binary.parent.parent / "etc"
        return [
            str(self.bindir / "px4"),
            "-d",
            "-i",
            str(self.instance),
            "-w",
            str(self.work),
            str(etc),
        ]

    def logs(self) -> list[Path]:
        return sorted(self.work.glob("log/*/*.ulg"))


@dataclass
class ArduPilotSitl:
    """ArduCopter SITL with the JSON backend (it sends servo packets to the plant's UDP port)."""

    binary: Path
    work: Path
    home: tuple[float, float, float, float]  # lat deg, lon deg, alt m AMSL, heading deg
    instance: int = 0
    params: dict[str, float] = field(default_factory=dict)
    speed: float = 1.0

    @property
    def json_port(self) -> int:
        return 9002 + 10 * self.instance

    @property
    def mavlink_port(self) -> int:
        """SERIAL0, TCP: the companion's link (ArduPilot steps nothing until a client connects)."""
        return 5760 + 10 * self.instance

    @property
    def gcs_port(self) -> int:
        """SERIAL1, TCP: a ground station's link."""
        return 5762 + 10 * self.instance

    @property
    def defaults_file(self) -> Path:
        return self.work / "udt.parm"

    def prepare(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)  # eeprom.bin keeps the last run's parameters
        self.work.mkdir(parents=True)
        self.defaults_file.write_text("".join(f"{k} {_num(v)}\n" for k, v in self.params.items()))

    def env(self, base: dict[str, str]) -> dict[str, str]:
        return dict(base)

    def argv(self) -> list[str]:
        home = ",".join(_num(x) for x in self.home)
        return [
            str(self.binary),
            "--model",
            "JSON:127.0.0.1",
            "--speedup",
            _num(self.speed),
            f"-I{self.instance}",
            "--home",
            home,
            "--defaults",
            str(self.defaults_file),
        ]

    def logs(self) -> list[Path]:
        return sorted(self.work.glob("logs/*.BIN"))
