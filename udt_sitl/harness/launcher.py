"""``udt-sitl run``: plant, autopilot and companion as three processes on loopback (issue 6).

The launcher is the only part of ``udt_sitl`` that knows ``sim``, and only as a program it
starts (never an import), so the companion installs without PyBullet.

Default: full lockstep. The plant waits for the autopilot each sensor tick
(``udt-sim --lockstep``) and the autopilot waits for the companion each control period
(``udt-autopilot --lockstep-companion``, docs/INTERFACES.md), so a run is as fast as the three
programs allow and one seed gives one run. ``--realtime [--speed X]`` paces the plant on the
wall clock with the companion free-running, as on a bench.

With ``--autopilot px4`` / ``ardupilot`` the simulated autopilot is replaced by a real SITL
binary named by ``PX4_SITL_BIN`` / ``ARDUPILOT_SITL_BIN`` (PROTOCOLS.md §1-4, ``udt_sitl.harness.sitl``):
the lowest free instance (PX4 ``-i N``: 4560 + N, 14540 + N; ArduPilot ``-I N``: 9002 + 10 N,
tcp:5760 + 10 N), so runs side by side do not collide.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import os
import queue
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from firmware_interface import tap
from firmware_interface.companion_clock import END_TAIL_US
from firmware_interface.mavlink import parse_url
from firmware_interface.scenario import Scenario, ScenarioError, load_case, resolve, to_dict
from udt_sitl.companion import model
from udt_sitl.harness.paper_table import print_table, table_rows
from udt_sitl.harness.sitl import (
    ArduPilotSitl,
    Claim,
    Px4Sitl,
    SitlError,
    ardupilot_sitl_params,
    claim_instance,
    px4_sitl_params,
    sitl_binary,
)
from udt_sitl.harness.summary import desired_pose, json_safe, summarize

LISTEN_RE = re.compile(r"udt-sim: listening on (tcp|udp):([\d.]+):(\d+)")
START_TIMEOUT_S = 60.0
#: wall time for the plant to end by itself after the companion ended (besides the tail's sim
#: time at the run's speed): the autopilot's last answers on a loaded 2-CPU machine
PLANT_END_WAIT_S = 5.0
LOCKSTEP_MODES = ("pipelined", "exact")
AUTOPILOTS = ("sim", "px4", "ardupilot")
UNTIL = ("mission", "plant")
SPEED_RANGE = (0.01, 1000.0)  # --speed: real-time factors the plant can pace


class LaunchError(RuntimeError):
    """A program did not start or the run could not be set up."""


# ---- scenario file the three programs share -------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def scenario_toml(s: Scenario) -> str:
    """The whole resolved scenario as TOML (None values are left out: they mean the default)."""
    lines: list[str] = []

    def section(name: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if name:
            lines.append(f"\n[{name}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in tables.items():
            section(f"{name}.{k}" if name else k, v)

    section("", to_dict(s))
    return "\n".join(lines).lstrip() + "\n"


def apply_overrides(
    s: Scenario,
    *,
    beta_deg: float | None = None,
    roll_deg: float | None = None,
    force_n: float | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    observer: str | None = None,
) -> Scenario:
    o: dict[str, Any] = {}
    if beta_deg is not None:
        o["surface.beta_deg"] = float(beta_deg)
        o["name"] = f"{s.name}-beta{beta_deg:g}"
        o["case"] = None
    if roll_deg is not None or force_n is not None:
        o["mission.roll_deg"] = None if roll_deg is None else float(roll_deg)
        o["mission.force_n"] = None if force_n is None else float(force_n)
        o["case"] = None
    elif beta_deg is not None and s.mission.roll_deg is not None:
        # A new beta with the case's roll magnitude, in beta's sign (k_s).
        o["mission.roll_deg"] = math.copysign(abs(s.mission.roll_deg), beta_deg)
    if duration_s is not None:
        o["run.duration_s"] = float(duration_s)
    if seed is not None:
        o["run.seed"] = int(seed)
    if observer is not None:
        o["companion.observer.kind"] = observer
    return s.override(o) if o else s


# ---- processes ------------------------------------------------------------------------------


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _entry(module: str) -> list[str]:
    """A console entry point run by this interpreter (works without the scripts on PATH)."""
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())"]


_STATUS_T = re.compile(r"udt-sim: t=\s*([0-9.]+) s")


def cpu_plan(cpus: set[int] | None = None) -> dict[str, int]:
    """Which CPU each program is pinned to in a lockstep run ({} when there is only one).

    In the pipelined lockstep the plant and the autopilot compute at the same time, but a
    socket wake-up is a "sync" wake-up: Linux puts the woken program on the waker's CPU, so
    unpinned the two take turns on one CPU while the other idles. The plant (the bigger share)
    gets a CPU of its own, the autopilot another; the companion a third one if there is one,
    else it is left to the kernel: pinned to the autopilot's CPU its start-up (the filterpy
    import) competed with the autopilot's for that one CPU, and --share-cpu has it yield
    wherever it runs (figures: docs/PERFORMANCE.md, launcher).
    """
    if cpus is None:
        cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    c = sorted(cpus)
    if len(c) < 2:
        return {}
    if len(c) == 2:
        return {"plant": c[0], "autopilot": c[1]}
    return {"plant": c[0], "autopilot": c[1], "companion": c[2]}


@dataclass(frozen=True)
class RunFolder:
    """What a run folder holds before the programs start: the record files they will write,
    the resolved scenario they all read, and the run's signing key."""

    files: dict[str, Path]  # plant, autopilot, companion -> their JSON-lines records
    scenario_file: Path
    signing_key: Path | None = None
    signing_passphrase: Path | None = None

    @classmethod
    def prepare(cls, out: Path, scenario: Scenario, *, signing: bool) -> RunFolder:
        files = {name: out / f"{name}.jsonl" for name in ("plant", "autopilot", "companion")}
        for f in (*files.values(), out / "summary.json", out / "companion.json"):
            f.unlink(missing_ok=True)  # a reused folder must not feed the last run's records
        scenario_file = out / "scenario.toml"
        scenario_file.write_text(scenario_toml(scenario))
        if not signing:
            return cls(files, scenario_file)
        # a key made for this run and kept in its folder (owner-only): SHA-256 of a passphrase,
        # as MAVProxy's `signing key PASSPHRASE` and QGroundControl make it, so a ground
        # station given the passphrase signs with it
        passphrase = secrets.token_urlsafe(24)
        key, phrase = out / "signing.key", out / "signing.passphrase"
        for path, text in (
            (key, hashlib.sha256(passphrase.encode()).hexdigest()),
            (phrase, passphrase),
        ):
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as kf:
                kf.write(text + "\n")
        return cls(files, scenario_file, key, phrase)


@dataclass
class Program:
    name: str
    argv: list[str]
    proc: subprocess.Popen[str] | None = None
    lines: list[str] = field(default_factory=list)
    returncode: int | None = None
    #: (wall clock on arrival, sim time s) of the plant's once-a-sim-second status lines: the
    #: reader thread stamps them as they come, whatever the pump's priority
    status: list[tuple[float, float]] = field(default_factory=list)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid


class Stack:
    """The three programs of one run, their output, and their record files."""

    def __init__(
        self,
        scenario: Scenario,
        out_dir: str | Path,
        *,
        autopilot: str = "sim",
        realtime: bool = False,
        speed: float = 1.0,
        echo: Callable[[str], None] | None = None,
        offboard_via: Callable[[int], int] | None = None,
        extra_env: dict[str, str] | None = None,
        lockstep: str = "pipelined",
        pin_cpus: bool = True,
        signing: bool = True,
        gcs: str | None = None,
        share_cpu: bool | None = None,
    ) -> None:
        if autopilot not in ("sim", "px4", "ardupilot"):
            raise LaunchError(f"unsupported autopilot {autopilot!r}: sim, px4 or ardupilot")
        if lockstep not in LOCKSTEP_MODES:
            raise LaunchError(f"unsupported lockstep {lockstep!r}: {' or '.join(LOCKSTEP_MODES)}")
        self.scenario = scenario
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.autopilot = autopilot
        self.realtime = realtime
        self.speed = speed
        # Pipelined lockstep (docs/INTERFACES.md) needs an autopilot that answers every
        # HIL_SENSOR in order: udt-autopilot does, PX4 need not, ArduPilot has its own protocol.
        self.lockstep = "exact" if autopilot != "sim" else lockstep
        if self.lockstep == "exact" and scenario.autopilot.companion_pipeline:
            scenario = scenario.override({"autopilot.companion_pipeline": False})
            self.scenario = scenario
        self.echo = echo
        # CPU pinning only for the simulated autopilot's lockstep (a real SITL binary runs
        # threads of its own that must not be squeezed onto one CPU)
        self.cpus = cpu_plan() if pin_cpus and autopilot == "sim" and not realtime else {}
        # the companion yields between its step's stages when it has no CPU of its own
        if share_cpu is None:
            share_cpu = bool(self.cpus) and "companion" not in self.cpus
        self.share_cpu = share_cpu
        self.offboard_via = offboard_via
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(extra_env or {})}
        self.programs: dict[str, Program] = {}
        self.events: queue.Queue[tuple[str, str]] = queue.Queue()
        folder = RunFolder.prepare(
            self.out, scenario, signing=signing and autopilot in ("sim", "ardupilot")
        )
        self.files = folder.files
        self.scenario_file = folder.scenario_file
        self.sim_port = 0
        self.offboard_port = 0
        self.gcs_port = 0  # udt-autopilot's GCS link sends there (0 before it starts)
        #: where udt-autopilot's GCS link goes (a ground station's udpout URL), else a free port
        self.gcs_url = gcs
        #: the companion's motion-capture port (the plant sends the pose there), 0 = no mocap
        self.mocap_port = free_port(socket.SOCK_DGRAM) if scenario.sensors.mocap_rate_hz > 0 else 0
        #: MAVLink 2 signing (on unless signing=False) where the autopilot supports it: given
        #: to udt-autopilot on its command line and to ArduPilot by the companion
        #: (SETUP_SIGNING); the PX4 build here has no signing (README)
        self.signing_key = folder.signing_key
        self.signing_passphrase = folder.signing_passphrase
        #: PX4 (in full lockstep, or paced: asked for more speed than the machine has, a paced
        #: run is an unpaced one): the plant also keeps within two control periods of the
        #: the companion's clock to the plant (sim/companion_gate.py): with PX4 the plant is
        #: gated on it; in every run the companion's end ends the plant a fixed sim time later
        self.gate_port = free_port(socket.SOCK_DGRAM)
        self.phase = "START"  # the companion's mission phase, from its records
        self.sitl: Px4Sitl | ArduPilotSitl | None = None
        self._claim: Claim | None = None
        if autopilot != "sim":
            try:
                self._claim = claim_instance(autopilot)
                self.sitl = self._make_sitl(self._claim.instance)
            except SitlError as exc:
                if self._claim is not None:
                    self._claim.release()
                raise LaunchError(str(exc)) from None

    def _make_sitl(self, instance: int) -> Px4Sitl | ArduPilotSitl:
        s = self.scenario
        speed = self.speed if self.realtime else None
        if self.autopilot == "px4":
            return Px4Sitl(
                sitl_binary("PX4_SITL_BIN", self.env),
                self.out / "px4",
                instance,
                px4_sitl_params(s.vehicle, s.sensors.position_source),
                speed=speed,
            )
        w = s.world
        return ArduPilotSitl(
            sitl_binary("ARDUPILOT_SITL_BIN", self.env),
            self.out / "ardupilot",
            (w.home_lat_deg, w.home_lon_deg, w.home_alt_m, 0.0),
            instance,
            ardupilot_sitl_params(s.arm.ardupilot_servo, s.sensors.position_source),
            speed=speed if speed is not None else 1.0,
        )

    def gcs_description(self) -> str:
        """Where a ground station (QGroundControl, MAVProxy) finds the autopilot."""
        if isinstance(self.sitl, Px4Sitl):
            return (
                f"PX4's GCS link sends to udp 14550 (listens on {self.sitl.gcs_local_port}): "
                "mavproxy.py --master=udpin:127.0.0.1:14550"
            )
        key = (
            f", signed (MAVProxy: signing key $(cat {self.signing_passphrase}))"
            if self.signing_passphrase is not None
            else ""
        )
        if isinstance(self.sitl, ArduPilotSitl):
            return f"ArduPilot serves tcp:127.0.0.1:{self.sitl.gcs_port} (SERIAL1){key}"
        return f"udt-autopilot's GCS link sends to {self.gcs_url}{key}"

    # -- start ----------------------------------------------------------------------------
    def start(self) -> None:
        try:
            if self.autopilot == "ardupilot":
                # ArduPilot serves MAVLink on tcp:5760 and steps nothing until a client connects.
                self._start_plant()
                self._start_autopilot()
                self._start_companion()
            else:
                # The companion first: it listens without either peer, and its imports (filterpy
                # pulls in scipy.stats) overlap the plant's PyBullet start-up.
                self._start_companion()
                self._start_plant()
                self._start_autopilot()
        except BaseException:
            self.stop()
            raise

    def _spawn(self, name: str, argv: list[str], cwd: str | None = None) -> Program:
        prog = Program(name, argv)
        prog.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=self.env,
            cwd=cwd,
            # Its own process group (signals from the terminal do not reach it; stop() signals
            # the group), in the launcher's session: with CONFIG_SCHED_AUTOGROUP a session per
            # program made each its own scheduling group, and the companion's sched_yield
            # (--share-cpu) then yielded only within its own group, never to the autopilot.
            process_group=0,
        )
        self.programs[name] = prog
        cpu = self.cpus.get(name)
        if cpu is not None:
            with contextlib.suppress(OSError):  # a restricted container: run unpinned
                os.sched_setaffinity(prog.proc.pid, {cpu})
        threading.Thread(target=self._reader, args=(prog,), daemon=True).start()
        return prog

    def _reader(self, prog: Program) -> None:
        assert prog.proc is not None and prog.proc.stdout is not None
        out: IO[str] = prog.proc.stdout
        status = prog.status if prog.name == "plant" else None
        for line in out:
            line = line.rstrip("\n")
            if status is not None and line.startswith("udt-sim: t="):
                m = _STATUS_T.match(line)
                if m:
                    status.append((time.monotonic(), float(m.group(1))))
            prog.lines.append(line)
            self.events.put((prog.name, line))
        self.events.put((prog.name, "\x00exit"))

    def _wait_line(self, name: str, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        prog = self.programs[name]
        seen = 0
        while time.monotonic() < deadline:
            while seen < len(prog.lines):
                m = pattern.search(prog.lines[seen])
                seen += 1
                if m:
                    return m
            assert prog.proc is not None
            if prog.proc.poll() is not None and seen >= len(prog.lines):
                tail = "\n".join(prog.lines[-10:])
                raise LaunchError(
                    f"{name} exited with {prog.proc.returncode} before it was ready:\n{tail}"
                )
            try:
                src, line = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            self._show(src, line)
        raise LaunchError(f"{name} did not print {pattern.pattern!r} within {timeout_s:.0f} s")

    def _start_plant(self) -> None:
        s = self.scenario
        ap = "ardupilot" if self.autopilot == "ardupilot" else "px4"
        if isinstance(self.sitl, Px4Sitl):
            port = self.sitl.sim_port
        elif isinstance(self.sitl, ArduPilotSitl):
            port = self.sitl.json_port
        else:
            port = 0
        argv = [
            *_entry("sim.cli"),
            "--autopilot",
            ap,
            "--port",
            str(port),
            "--scenario",
            str(self.scenario_file),
        ]
        argv += ["--speed", str(self.speed)] if self.realtime else ["--lockstep"]
        if self.lockstep == "pipelined" and ap == "px4":
            argv += ["--pipeline"]
        argv += ["--duration", str(s.run.duration_for(self.autopilot)), "--seed", str(s.run.seed)]
        argv += ["--record-to", str(self.files["plant"])]
        if self.mocap_port:
            argv += ["--mocap-to", f"127.0.0.1:{self.mocap_port}"]
        if self.gate_port:
            gated = self.autopilot == "px4"
            argv += ["--companion-gate" if gated else "--companion-clock", str(self.gate_port)]
        self._spawn("plant", argv)
        m = self._wait_line("plant", LISTEN_RE, START_TIMEOUT_S)
        self.sim_port = int(m.group(3))

    def _start_companion(self) -> None:
        if isinstance(self.sitl, ArduPilotSitl):
            conn = f"tcp:127.0.0.1:{self.sitl.mavlink_port}"
        else:
            self.offboard_port = (
                self.sitl.offboard_port
                if isinstance(self.sitl, Px4Sitl)
                else free_port(socket.SOCK_DGRAM)
            )
            conn = f"udpin:127.0.0.1:{self.offboard_port}"
        dialect = "ardupilot" if self.autopilot == "ardupilot" else "px4"
        argv = [*_entry("udt_sitl.companion.offboard"), "--connect", conn, "--autopilot", dialect]
        argv += ["--scenario", str(self.scenario_file), "--record-to", str(self.files["companion"])]
        argv += ["--summary-out", str(self.out / "companion.json")]
        if self.mocap_port:
            argv += ["--mocap", f"udpin:127.0.0.1:{self.mocap_port}"]
        if self.gate_port:
            argv += ["--clock-to", f"127.0.0.1:{self.gate_port}"]
        if self.signing_key is not None:
            argv += ["--signing-key", str(self.signing_key)]
            if self.autopilot == "ardupilot":
                argv += ["--setup-signing"]
        if self.sitl is not None:
            # what the SITL was set up with, read back before arming (udt-offboard --expect-param)
            for k, v in self.sitl.params.items():
                argv += ["--expect-param", f"{k}={v!r}"]
        if self.autopilot == "sim" and not self.realtime:
            argv.append("--lockstep")  # udt-autopilot waits for it (--lockstep-companion)
        if self.share_cpu:
            # no CPU of its own (2 CPUs): the companion yields between the stages of its step,
            # so the autopilot's next tick does not wait for the whole step (pays where a
            # wake-up is costly, neutral elsewhere: docs/PERFORMANCE.md)
            argv.append("--share-cpu")
        self._spawn("companion", argv)

    def _start_autopilot(self) -> None:
        if self.autopilot == "sim":
            port = self.offboard_port
            if self.offboard_via is not None:
                port = self.offboard_via(port)
            argv = [
                *_entry("firmware_interface.autopilot.cli"),
                "--sim",
                f"tcp:127.0.0.1:{self.sim_port}",
            ]
            argv += [
                "--offboard",
                f"udpout:127.0.0.1:{port}",
                "--scenario",
                str(self.scenario_file),
            ]
            if self.gcs_url is None:
                self.gcs_port = free_port(socket.SOCK_DGRAM)
                self.gcs_url = f"udpout:127.0.0.1:{self.gcs_port}"
            else:
                self.gcs_port = parse_url(self.gcs_url).port
            argv += ["--gcs", self.gcs_url]
            if not self.realtime:
                argv.append("--lockstep-companion")
            if self.signing_key is not None:
                argv += ["--signing-key", str(self.signing_key)]
            argv += ["--record-to", str(self.files["autopilot"])]
            self._spawn("autopilot", argv)
        elif self.autopilot == "px4":
            self._start_px4()
        else:
            self._start_ardupilot()

    def _start_px4(self) -> None:
        """PX4 SITL connecting to the plant (udt_sitl.harness.sitl.Px4Sitl: instance, bin links,
        px4-rc.params, working folder ``<out>/px4`` with its ULog)."""
        assert isinstance(self.sitl, Px4Sitl)
        self.sitl.prepare()
        self.env = self.sitl.env(self.env)
        self._spawn("autopilot", self.sitl.argv(), cwd=str(self.sitl.work))

    def _start_ardupilot(self) -> None:
        """ArduCopter SITL with the JSON backend (udt_sitl.harness.sitl.ArduPilotSitl: instance,
        defaults file, working folder ``<out>/ardupilot`` with its dataflash log)."""
        assert isinstance(self.sitl, ArduPilotSitl)
        self.sitl.prepare()
        self._spawn("autopilot", self.sitl.argv(), cwd=str(self.sitl.work))

    # -- run ------------------------------------------------------------------------------
    def _show(self, src: str, line: str) -> None:
        if self.echo is not None and line != "\x00exit":
            self.echo(f"[{src}] {line}")

    def wait(
        self, timeout_s: float, on_tick: Callable[[], None] | None = None, until: str = "mission"
    ) -> None:
        """Until the plant ends, or (``until="mission"``) the companion ended and the plant
        has had the time to end by itself, END_TAIL_US of sim time later (the run's sim time is
        then the same whatever the load), or the wall timeout."""
        now = time.monotonic()
        deadline = now + timeout_s
        plant_end_by: float | None = None
        while now < deadline:
            try:
                src, line = self.events.get(timeout=0.05)
            except queue.Empty:
                src, line = "", ""
            if line:
                self._show(src, line)
            if on_tick is not None:
                on_tick()
            now = time.monotonic()
            if self._ended("plant"):
                return
            if until == "mission" and self._ended("companion"):
                if plant_end_by is None:
                    tail_s = END_TAIL_US * 1e-6 / (self.speed if self.realtime else 1.0)
                    plant_end_by = now + PLANT_END_WAIT_S + tail_s
                elif now >= plant_end_by:
                    return
        raise LaunchError(f"the run did not end within {timeout_s:.0f} s of wall time")

    def _ended(self, name: str) -> bool:
        p = self.programs.get(name)
        return p is not None and p.proc is not None and p.proc.poll() is not None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.programs[name]
        if p.proc is not None and p.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.proc.pid, sig)

    def stop(self, grace_s: float = 5.0) -> None:
        """Terminate what still runs (the companion last: it may still be landing)."""
        for name in ("plant", "autopilot", "companion"):
            p = self.programs.get(name)
            if p is None or p.proc is None:
                continue
            if p.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.proc.pid, signal.SIGTERM)
        for p in self.programs.values():
            if p.proc is None:
                continue
            try:
                p.returncode = p.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.proc.pid, signal.SIGKILL)
                p.returncode = p.proc.wait()
        if self._claim is not None:
            self._claim.release()
            self._claim = None

    def returncodes(self) -> dict[str, int | None]:
        return {
            n: (p.proc.poll() if p.proc is not None else None) for n, p in self.programs.items()
        }


# ---- tailing record files into the recorder -------------------------------------------------


class Tail:
    """Reads the complete new lines of a growing file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.pos = 0
        self.partial = ""

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        with self.path.open() as f:
            f.seek(self.pos)
            data = f.read()
            self.pos = f.tell()
        data = self.partial + data
        cut = data.rfind("\n") + 1
        self.partial = data[cut:]
        body = data[:cut].rstrip("\n")
        if not body:
            return []
        # All complete lines as one JSON array: one C-level parse instead of one json.loads a
        # line (about 1500 records a sim second).
        try:
            out: list[dict[str, Any]] = json.loads("[" + body.replace("\n", ",") + "]")
        except json.JSONDecodeError:
            out = []  # a torn or foreign line somewhere: line by line, dropping the bad ones
            for line in body.split("\n"):
                with contextlib.suppress(json.JSONDecodeError):
                    out.append(json.loads(line))
        return out


@dataclass
class RunResult:
    summary: dict[str, Any]
    returncodes: dict[str, int | None]
    out_dir: Path
    lines: dict[str, list[str]] = field(default_factory=dict)


def _gcs_url(text: str) -> str:
    """``--gcs``: a ``udpout:HOST:PORT`` URL (argparse names it when it is not one)."""
    try:
        ok = parse_url(text).kind == "udpout"
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected udpout:HOST:PORT, got {text!r}")
    return text


#: the lock file of a run folder in use (flock: released when its run ends, or dies)
RUN_LOCK = ".udt-sitl.lock"


@contextlib.contextmanager
def claim_run_folder(out: Path) -> Iterator[Path]:
    """The run folder, made if missing and held (an exclusive flock on RUN_LOCK) for the run;
    a LaunchError of one line when it is a file, cannot be made or written, or another run
    holds it (a second run on it would have deleted the first one's records)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise LaunchError(f"run folder {out}: a file is in the way, not a folder") from None
    except PermissionError:
        raise LaunchError(f"run folder {out}: cannot be made (permission denied)") from None
    except OSError as exc:
        raise LaunchError(f"run folder {out}: cannot be made ({exc.strerror})") from None
    try:
        fh = open(out / RUN_LOCK, "a")  # noqa: SIM115 (held open for the whole run)
    except OSError as exc:
        raise LaunchError(f"run folder {out}: not writable ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LaunchError(
                f"run folder {out}: another run is using it (give another --out)"
            ) from None
        yield out
    finally:
        fh.close()


@dataclass(frozen=True)
class RunOptions:
    """How one run goes (``run``): the CLI builds one from its flags; ``demo``, the tests and
    tools/ build theirs directly. The scenario says what is flown, these how it is run."""

    autopilot: str = "sim"  # sim (udt-autopilot), px4 or ardupilot (real SITL binaries)
    realtime: bool = False  # pace the plant on the wall clock (else full lockstep)
    speed: float = 1.0  # real-time factor with realtime
    lockstep: str = "pipelined"  # or exact (docs/INTERFACES.md)
    pin_cpus: bool = True
    record: bool = True  # the Rerun recording
    spawn: bool = False  # a viewer on the live run
    signing: bool = True  # MAVLink 2 signing on the companion <-> udt-autopilot link
    gcs: str | None = None  # udt-autopilot's GCS link (udpout:HOST:PORT); None: a free port
    until: str = "mission"  # the run ends with the mission, or with the plant
    wall_timeout_s: float | None = None  # None: from the scenario's duration
    #: the launcher's work at idle priority in a pinned lockstep run (``_wait_at_idle_priority``);
    #: None: yes unless ``during`` acts on the live run and needs its phase as it happens
    idle_pump: bool | None = None
    #: udt-offboard --share-cpu (yields between the stages of its step); None: when the
    #: companion has no CPU of its own in a pinned lockstep run
    share_cpu: bool | None = None
    echo: Callable[[str], None] | None = None  # every line the programs print
    progress: Callable[[str], None] | None = None  # the phase and rate lines
    during: Callable[[Stack], None] | None = None  # called with the live stack at every pump
    offboard_via: Callable[[int], int] | None = None  # the companion's port -> a proxy's port
    #: the three programs in this interpreter over in-memory links (udt_sitl.harness.inprocess):
    #: the exact lockstep's records, without three processes' start-up and wake-ups
    in_process: bool = False

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise LaunchError(f"unsupported autopilot {self.autopilot!r}: {', '.join(AUTOPILOTS)}")
        if self.lockstep not in LOCKSTEP_MODES:
            raise LaunchError(
                f"unsupported lockstep {self.lockstep!r}: {' or '.join(LOCKSTEP_MODES)}"
            )
        if self.until not in UNTIL:
            raise LaunchError(f"unsupported until {self.until!r}: {' or '.join(UNTIL)}")
        if self.in_process and (self.autopilot != "sim" or self.realtime):
            raise LaunchError(
                "--in-process runs the simulated autopilot in full lockstep: not with "
                "--autopilot px4 / ardupilot or --realtime"
            )
        if not (SPEED_RANGE[0] <= self.speed <= SPEED_RANGE[1]):
            raise ScenarioError(
                "--speed", self.speed, f"valid range is [{SPEED_RANGE[0]:g}, {SPEED_RANGE[1]:g}]"
            )

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        """The options of ``udt-sitl run``'s flags (``add_run_arguments``)."""
        return cls(
            autopilot=args.autopilot,
            realtime=args.realtime,
            speed=args.speed,
            lockstep=args.lockstep,
            pin_cpus=not args.no_pin,
            record=not args.no_record,
            spawn=args.spawn,
            signing=not args.no_signing,
            gcs=args.gcs,
            in_process=args.in_process,
            echo=(lambda line: print(line, file=sys.stderr)) if args.verbose else None,
            progress=lambda line: print(f"udt-sitl: {line}", file=sys.stderr, flush=True),
        )


def run(
    scenario: Scenario,
    out_dir: str | Path,
    options: RunOptions | None = None,
    **changes: Any,
) -> RunResult:
    """One whole run; refuses an infeasible pose before anything starts (ModelError).

    ``options`` (default ``RunOptions()``) with ``changes`` applied: ``run(s, out,
    record=False)`` is ``run(s, out, RunOptions(record=False))``."""
    opts = dataclasses.replace(options or RunOptions(), **changes)
    t_wall0 = time.monotonic()  # wall_time_s and the start-up include the checks below
    pose = desired_pose(scenario)  # raises before flight
    from udt_sitl.companion.mission import plan_mission

    plan_mission(scenario)  # the arm's limits and the approach geometry (MissionPlanError)
    if scenario.run.duration_s is None:  # the autopilot's limit, in the run folder's scenario
        scenario = scenario.override({"run.duration_s": scenario.run.duration_for(opts.autopilot)})
    if (
        not opts.realtime
        and scenario.autopilot.companion_timeout_s >= scenario.run.lockstep_timeout_s
    ):
        raise ScenarioError(
            "autopilot.companion_timeout_s",
            scenario.autopilot.companion_timeout_s,
            f"must be below run.lockstep_timeout_s = {scenario.run.lockstep_timeout_s} in full lockstep "
            "(the autopilot gives up on a dead companion before the plant gives up on the autopilot)",
        )
    out = Path(out_dir)
    with claim_run_folder(out):  # refused with one line when it is in use or not writable
        if opts.in_process:
            return _run_in_process(scenario, out, pose, t_wall0, opts)
        return _Session(scenario, out, pose, t_wall0, opts).run()


def _run_in_process(
    scenario: Scenario, out: Path, pose: model.Pose, t_wall0: float, opts: RunOptions
) -> RunResult:
    """``run`` with the three programs in this interpreter (udt_sitl.harness.inprocess), in the
    exact lockstep; the records are read back and recorded once the run has ended."""
    from udt_sitl.harness.inprocess import run_in_process

    if scenario.autopilot.companion_pipeline:  # the exact lockstep, as Stack makes it
        scenario = scenario.override({"autopilot.companion_pipeline": False})
    folder = RunFolder.prepare(out, scenario, signing=opts.signing)
    if opts.progress is not None:
        opts.progress("in process: the plant, udt-autopilot and the companion in this interpreter")
    ran = run_in_process(
        folder.scenario_file, folder.files, out / "companion.json", folder.signing_key
    )
    if opts.echo is not None:
        for name, lines in ran.lines.items():
            for line in lines:
                opts.echo(f"[{name}] {line}")
    records = [r for f in folder.files.values() for r in Tail(f).read()]
    rrd = out / "recording.rrd"
    if opts.record:
        from udt_sitl.harness.recorder import Recorder

        recorder = Recorder(rrd, scenario, spawn=opts.spawn)
        recorder.add(records)
        recorder.close()
    wall = time.monotonic() - t_wall0  # the recording included: it is part of the run's cost
    codes = ran.returncodes
    summary = summarize(
        records,
        scenario,
        wall_time_s=wall,
        recording=str(rrd) if opts.record else "",
        mission_exit_ok=codes.get("companion") == 0,
    )
    running = wall - (ran.t_loop0 - t_wall0)
    summary["wall_startup_s"] = ran.t_loop0 - t_wall0
    summary["rtf_running"] = summary["sim_time_s"] / running if running > 0 else float("nan")
    summary["returncodes"] = codes
    summary["why_not_ok"] = (
        []
        if summary["mission_ok"]
        else why_not_ok_of(scenario, out, ran.lines, codes, summary, "sim")
    )
    summary["lockstep"] = "exact"
    summary["in_process"] = True
    summary["sitl_instance"] = None
    summary["signed"] = folder.signing_key is not None
    summary["cpus"] = {}
    summary["force_model_n"] = float(pose.force_n)
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    return RunResult(summary, codes, out, ran.lines)


class _Session:
    """One run once its folder is claimed: the stack, the record tails, the recorder and the
    progress line (``run``)."""

    def __init__(
        self, scenario: Scenario, out: Path, pose: model.Pose, t_wall0: float, opts: RunOptions
    ) -> None:
        self.scenario = scenario
        self.out = out
        self.pose = pose
        self.t_wall0 = t_wall0
        self.opts = opts
        self.rrd = out / "recording.rrd"
        self.recorder: Any = (
            None  # udt_sitl.harness.recorder.Recorder once open (Rerun imported late)
        )
        self.recorder_lock = threading.Lock()  # the idle worker, or the end of an interrupted run
        self.stack = Stack(
            scenario,
            out,
            autopilot=opts.autopilot,
            realtime=opts.realtime,
            speed=opts.speed,
            echo=opts.echo,
            offboard_via=opts.offboard_via,
            lockstep=opts.lockstep,
            pin_cpus=opts.pin_cpus,
            signing=opts.signing,
            gcs=opts.gcs,
            share_cpu=opts.share_cpu,
        )
        self.tails = {k: Tail(p) for k, p in self.stack.files.items()}
        self.records: list[dict[str, Any]] = []
        self.phase = "START"
        self.last_progress = 0.0
        self.last_flush = 0.0
        self.t_first_sim: float | None = None  # wall clock when sim time was first seen running

    def _take(self, new: list[dict[str, Any]]) -> None:
        self.records.extend(new)
        if self.recorder is not None:
            self.recorder.add(new)

    def pump(self) -> None:
        """The records so far into the summary's list and the recording, and the progress."""
        progress = self.opts.progress
        for tl in self.tails.values():
            new = tl.read()
            if not new:
                continue
            self._take(new)
            if self.t_first_sim is None and any(r.get("t", 0) > 0 for r in new):
                self.t_first_sim = time.monotonic()  # sim time runs: start-up is over
            for r in new:
                p = r.get("p")
                if p == "companion/phase":
                    self.phase = str(r.get("s"))
                    if progress is not None:
                        progress(f"phase {self.phase}: {r.get('why', '')}")
                elif p == "companion/statustext" and progress is not None:
                    progress(f"autopilot says: {r.get('s')}")
        now = time.monotonic()
        if progress is not None and now - self.last_progress >= 1.0:
            self.last_progress = now
            t_sim = (
                max((r["t"] for r in self.records[-200:] if isinstance(r.get("t"), int)), default=0)
                * 1e-6
            )
            wall = now - self.t_wall0
            progress(
                f"phase {self.phase:<14} sim {t_sim:6.1f} s  wall {wall:6.1f} s  rtf {t_sim / wall if wall > 0 else 0:5.1f}x"
            )
        if self.recorder is not None and now - self.last_flush >= 0.5:
            self.last_flush = now
            self.recorder.flush()  # column batches twice a second: the viewer stays live
        self.stack.phase = self.phase
        if self.opts.during is not None:
            self.opts.during(self.stack)

    def open_recorder(self) -> None:
        with self.recorder_lock:
            if self.opts.record and self.recorder is None:
                # after the start: importing Rerun overlaps the programs' start-up
                from udt_sitl.harness.recorder import Recorder

                self.recorder = Recorder(self.rrd, self.scenario, spawn=self.opts.spawn)

    def run(self) -> RunResult:
        opts, stack = self.opts, self.stack
        try:
            stack.start()
            if opts.progress is not None:
                opts.progress(f"ground station: {stack.gcs_description()}")
            limit = (
                opts.wall_timeout_s
                if opts.wall_timeout_s is not None
                else max(
                    120.0,
                    self.scenario.run.duration_for(opts.autopilot)
                    * (2.0 / opts.speed if opts.realtime else 1.0)
                    + 120.0,
                )
            )
            idle_pump = opts.during is None if opts.idle_pump is None else opts.idle_pump
            if stack.cpus and not opts.spawn and idle_pump:
                # the recorder opened in the idle worker: the Rerun SDK's threads inherit its
                # policy (not with --spawn: the viewer would inherit it too)
                _wait_at_idle_priority(
                    stack, limit, self.pump, opts.until, first=self.open_recorder
                )
            else:
                self.open_recorder()
                stack.wait(limit, on_tick=self.pump, until=opts.until)
        finally:
            self._end()
        return self._result()

    def _end(self) -> None:
        """Stop the programs; the recording gets every record they wrote."""
        stack = self.stack
        # the companion may still be landing when the plant ends, and udt-autopilot ends by
        # itself once the plant has (a SIGTERM while it shuts down would kill it outright):
        # give them a moment
        ends = ["companion"] + (
            ["autopilot"] if stack._ended("plant") and stack.sitl is None else []
        )
        for name in ends:
            prog = stack.programs.get(name)
            if prog is not None and prog.proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    prog.proc.wait(timeout=5.0)
        stack.stop()
        self.wall = time.monotonic() - self.t_wall0
        if stack.programs:
            # interrupted before the idle worker opened it: the recording still gets what ran
            self.open_recorder()
        for tl in self.tails.values():
            self._take(tl.read())
        if self.recorder is not None:
            self.recorder.close()

    def _result(self) -> RunResult:
        stack, opts, wall = self.stack, self.opts, self.wall
        codes = stack.returncodes()
        summary = summarize(
            self.records,
            self.scenario,
            wall_time_s=wall,
            recording=str(self.rrd) if opts.record else "",
            mission_exit_ok=codes.get("companion") == 0,
        )
        # Start-up (imports, PyBullet, the rendezvous) apart from the running loop.
        plant = stack.programs.get("plant")
        st = plant.status if plant is not None else []
        if len(st) >= 2 and st[-1][0] > st[0][0]:
            # The loop's own rate: sim time between the plant's first and last status lines
            # over the wall time between their arrival (start-up and shut-down apart); start-up
            # ends where that rate puts sim time 0.
            (w0, s0), (w1, s1) = st[0], st[-1]
            rate = (s1 - s0) / (w1 - w0)
            summary["rtf_running"] = rate
            summary["wall_startup_s"] = max(0.0, w0 - s0 / rate - self.t_wall0)
        else:  # too short for two status lines: from the records' first sim time to the end
            t_run0 = self.t_first_sim if self.t_first_sim is not None else self.t_wall0
            summary["wall_startup_s"] = t_run0 - self.t_wall0
            running = wall - (t_run0 - self.t_wall0)
            summary["rtf_running"] = (
                summary["sim_time_s"] / running if running > 0 else float("nan")
            )
        summary["returncodes"] = codes
        summary["why_not_ok"] = [] if summary["mission_ok"] else why_not_ok(stack, codes, summary)
        summary["lockstep"] = "realtime" if opts.realtime else stack.lockstep
        summary["in_process"] = False
        # the real SITL's instance (PX4 -i N, ArduPilot -I N: its ports), None for udt-autopilot
        summary["sitl_instance"] = stack.sitl.instance if stack.sitl is not None else None
        summary["signed"] = stack.signing_key is not None
        summary["cpus"] = stack.cpus
        summary["force_model_n"] = float(self.pose.force_n)
        (self.out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2) + "\n")
        return RunResult(summary, codes, self.out, {n: p.lines for n, p in stack.programs.items()})


def _wait_at_idle_priority(
    stack: Stack,
    limit: float,
    pump: Callable[[], None],
    until: str,
    first: Callable[[], None] | None = None,
) -> None:
    """``stack.wait`` with its pump (the record tails, the Rerun logging, the progress line) in
    a thread of scheduling policy SCHED_IDLE, while the programs of a pinned lockstep run keep
    both CPUs busy: the launcher then works in their idle moments instead of taking turns with
    them (docs/PERFORMANCE.md, launcher). Nothing waits for the launcher, so it only falls
    behind and catches up. The main thread keeps its policy: the programs of a later run are
    its children and would inherit it, and an unprivileged process cannot leave SCHED_IDLE
    again. ``first`` runs in the worker before the wait."""
    err: list[BaseException] = []
    # The end is waited for on an Event, not Thread.join: a KeyboardInterrupt inside join()
    # makes CPython 3.11 release the running thread's state lock and take it for ended
    # (bpo-45274), and the caller's clean-up would then race the worker's last pump.
    done = threading.Event()

    def body() -> None:
        with contextlib.suppress(AttributeError, OSError):  # not Linux, or not allowed
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        try:
            if first is not None:
                first()
            stack.wait(limit, on_tick=pump, until=until)
        except BaseException as exc:  # handed to the caller's thread
            err.append(exc)
        finally:
            done.set()

    worker = threading.Thread(target=body, name="udt-sitl-pump", daemon=True)
    worker.start()
    try:
        while not done.wait(0.25):
            pass
    except BaseException:
        stack.stop()  # Ctrl-C: the programs end, and with the plant the worker's wait
        done.wait(30.0)
        raise
    if err:
        raise err[0]


# ---- command line ---------------------------------------------------------------------------


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--case", type=int, help="paper Table I case 1..6 (default 3)")
    g.add_argument("--scenario", help="scenario TOML file")
    p.add_argument(
        "--beta-deg", type=float, help="override the surface angle beta (deg), either sign"
    )
    f = p.add_mutually_exclusive_group()
    f.add_argument("--roll-deg", type=float, help="override the desired roll (deg)")
    f.add_argument(
        "--force-n",
        type=float,
        help="override the desired force (N): roll and joint from the model",
    )
    p.add_argument(
        "--autopilot",
        choices=("sim", "px4", "ardupilot"),
        default="sim",
        help="simulated autopilot, or real SITL via PX4_SITL_BIN / ARDUPILOT_SITL_BIN",
    )
    p.add_argument(
        "--observer", choices=("kalman", "hybrid"), help="observer feeding the force loop"
    )
    p.add_argument(
        "--duration",
        type=float,
        help="sim-time limit (s; default run.duration_s, unset: 40 on udt-autopilot, 90 on PX4, "
        "150 on ArduPilot)",
    )
    p.add_argument("--seed", type=int, help="seed of every random generator")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>)")
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.add_argument("--spawn", action="store_true", help="open a Rerun viewer on the live run")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the plant on the wall clock, companion free-running",
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="real-time speed factor with --realtime"
    )
    p.add_argument(
        "--lockstep",
        choices=LOCKSTEP_MODES,
        default="pipelined",
        help="full lockstep with the simulated autopilot: pipelined (default; one sensor period "
        "of actuator latency and one companion period of setpoint latency, the three programs "
        "computing at once) or exact (PX4's timing: each answer applies to the next step)",
    )
    p.add_argument(
        "--no-pin",
        action="store_true",
        help="do not pin the plant and the autopilot to CPUs of their own in lockstep",
    )
    p.add_argument("--no-record", action="store_true", help="no Rerun recording")
    p.add_argument(
        "--gcs",
        default=None,
        metavar="udpout:HOST:PORT",
        type=_gcs_url,
        help="the simulated autopilot's GCS link goes here (QGroundControl and MAVProxy listen "
        "on udpout:127.0.0.1:14550); default a free loopback port. Real PX4 SITL sends its own "
        "to 14550 + N",
    )
    p.add_argument(
        "--in-process",
        action="store_true",
        help="the plant, the simulated autopilot and the companion in this one interpreter, "
        "over in-memory links carrying the same MAVLink bytes: the records of --lockstep exact, "
        "faster",
    )
    p.add_argument(
        "--no-signing",
        action="store_true",
        help="no MAVLink 2 signing on the companion <-> simulated autopilot link (on by default, "
        "a key per run in the run folder)",
    )
    p.add_argument(
        "--verbose", action="store_true", help="echo every line the three programs print"
    )


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    s = resolve(getattr(args, "case", None), getattr(args, "scenario", None))
    return apply_overrides(
        s,
        beta_deg=args.beta_deg,
        roll_deg=args.roll_deg,
        force_n=args.force_n,
        duration_s=args.duration,
        seed=args.seed,
        observer=args.observer,
    )


SUMMARY_LINE_KEYS = (
    "force_desired_n",
    "force_true_ss_n",
    "force_est_ss_n",
    "thrust_desired_n",
    "thrust_ss_n",
    "roll_ss_deg",
    "settle_time_s",
    "slide_m",
    "observer_rms_n",
    "contact_lost",
    "mission_ok",
    "sim_time_s",
    "wall_time_s",
    "rtf",
    "rtf_running",
    "wall_startup_s",
)


def print_summary(summary: dict[str, Any]) -> None:
    for k in SUMMARY_LINE_KEYS:
        v = summary.get(k)
        print(f"{k:>18}  {v:.4f}" if isinstance(v, float) else f"{k:>18}  {v}")
    for why in summary.get("why_not_ok", []):
        print(f"{'why not ok':>18}  {why}")


def why_not_ok(stack: Stack, codes: dict[str, int | None], summary: dict[str, Any]) -> list[str]:
    """What ended a failed run, in the programs' own words: the companion's abort reason,
    the sim-time limit if the run reached it, and for each program that exited non-zero its
    last 'stopped:' line (or its last line)."""
    lines = {name: prog.lines for name, prog in stack.programs.items()}
    return why_not_ok_of(stack.scenario, stack.out, lines, codes, summary, stack.autopilot)


def why_not_ok_of(
    scenario: Scenario,
    out_dir: Path,
    lines: dict[str, list[str]],
    codes: dict[str, int | None],
    summary: dict[str, Any],
    autopilot: str = "sim",
) -> list[str]:
    """``why_not_ok`` of a run folder and what each program printed."""
    out: list[str] = []
    limit = scenario.run.duration_for(autopilot)
    if summary.get("final_phase") != "DONE" and summary.get("sim_time_s", 0.0) >= limit - 1e-6:
        out.append(
            f"the run reached its sim-time limit (run.duration_s = {limit:g} s, --duration) "
            f"in phase {summary.get('final_phase')}"
        )
    with contextlib.suppress(OSError, ValueError):
        comp = json.loads((out_dir / "companion.json").read_text())
        if comp.get("aborted"):
            out.append(f"companion aborted: {comp.get('abort_reason', '')}")
    for name, said_all in lines.items():
        rc = codes.get(name)
        if rc in (0, None):
            continue
        said = [ln for ln in said_all if "stopped:" in ln or "error" in ln.lower()]
        last = (said or said_all or ["(no output)"])[-1].strip()
        how = f"killed by signal {-rc}" if rc < 0 else f"exited {rc}"
        out.append(f"{name} {how}: {last}")
    return out


def run_from_args(args: argparse.Namespace) -> int:
    """``udt-sitl run``: the run of the flags, its summary printed; exit 0 when mission_ok."""
    s = scenario_from_args(args)
    desired_pose(s)  # refuse before anything starts
    return run_and_report(
        s, Path(args.out or f"runs/{s.name}"), RunOptions.from_args(args), args.json
    )


def run_and_report(s: Scenario, out: Path, opts: RunOptions, as_json: bool = False) -> int:
    """One run with its folder named first and its summary printed (``udt-sitl run``, demo)."""
    print(f"udt-sitl: {s.name}: beta {s.surface.beta_deg:g} deg, run folder {out}", file=sys.stderr)
    try:
        res = run(s, out, opts)
    except KeyboardInterrupt:
        # run() has stopped the programs and closed the recording on its way out
        print(
            f"udt-sitl: interrupted; the records and the recording so far are in {out}",
            file=sys.stderr,
        )
        return 130
    if as_json:
        print(json.dumps(json_safe(res.summary)))
    else:
        print_summary(res.summary)
        print(f"wrote {res.out_dir / 'summary.json'} and {res.summary['recording']}")
    return 0 if res.summary["mission_ok"] else 1


def demo(out: str | Path = "runs/demo") -> int:
    """``make demo``: the paper's model table, then the closed-loop run of case 3 with a recording."""
    print("The paper's Table I from the static-equilibrium model:")
    print_table(table_rows())
    print(
        "\nClosed loop, case 3 (beta -60 deg, phi_d -10 deg), plant + autopilot + companion in lockstep:"
    )
    opts = RunOptions(progress=lambda line: print(f"udt-sitl: {line}", file=sys.stderr, flush=True))
    rc = run_and_report(load_case(3), Path(out), opts)
    print("\nOpen the timeline with:  .venv/bin/rerun " + str(Path(out) / "recording.rrd"))
    return rc


__all__ = [
    "LaunchError",
    "RunOptions",
    "RunResult",
    "Stack",
    "add_run_arguments",
    "apply_overrides",
    "demo",
    "model",
    "run",
    "run_and_report",
    "run_from_args",
    "scenario_toml",
    "tap",
]
