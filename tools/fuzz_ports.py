#!/usr/bin/env python3
"""Fuzz campaign (issue 13): mutated valid frames to every port of the three programs during a
lockstep run, from a seeded mutator.

    .venv/bin/python tools/fuzz_ports.py [--frames 100000] [--seed 1] [--case 3]
        [--parts stack plant] [--out DIR] [--json FILE]

Two parts, each a pass or a failure with the reason:

``stack``: a ``udt-sitl run`` of a paper case (udt-autopilot, lockstep, signed as by default).
From take-off on, ``--frames`` mutated frames go to each UDP port a stranger on the machine can
reach: the companion's, the autopilot's offboard and GCS links (of every message type each one
parses: the handlers its dispatcher registers), and the plant's companion-clock port (its own
8- and 16-byte reports, mutated). Mutations: bit flips, truncation, a wrong length byte, a
wrong length with the CRC made right, extreme and non-finite field values, random system and
component ids, sequence jumps, and a signature with a wrong key. Passes when the mission ends
``mission_ok`` with the true force within 2 % of f_E^d, no program crashed or hung (each exits
0, the run ends within its wall bound), the kernel dropped none of them (so every one reached
its program), and each program counted every frame that should be dropped: its count of
dropped datagrams equals what pymavlink's own parser, set up with the run's signing rules,
says of the same bytes.

``plant``: udt-sim in lockstep with this tool playing PX4 on the TCP simulator link: after each
real HIL_ACTUATOR_CONTROLS the stream carries one mutated HIL_ACTUATOR_CONTROLS, COMMAND_LONG or
HEARTBEAT frame (the types the plant parses). Then udt-sim as ArduPilot's JSON backend, this
tool playing ArduPilot, and a stranger's mutated servo packet (valid ones that would reset or
step the world, truncated, bit-flipped, too long) before each frame. Passes when the plant's
truth records are byte-identical to those of the same run without the mutated frames (none
stepped, reset or steered the world) and each one shows in the plant's link counters.

Linux only: the backpressure and the kernel's drop counts come from /proc/net/udp. Wall clock:
this is a load tool; it paces its sends on the wall clock.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav
from pymavlink.generator.mavcrc import x25crc

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_interface.companion_clock import DONE_US, END, TIME  # noqa: E402
from firmware_interface.signing import DEFAULT_ACCEPT_UNSIGNED  # noqa: E402

__all__ = ["Mutator", "expected_dropped", "fuzz_plant", "fuzz_stack", "main", "parsed_types"]

#: the kinds of mutation, drawn uniformly per frame
MUTATIONS = (
    "bit_flip",
    "truncate",
    "wrong_length",
    "wrong_length_crc",
    "extreme_values",
    "random_ids",
    "sequence_jump",
    "bad_signature",
)
_F32_MAX = 3.4028234663852886e38
_EXTREME_FLOATS = (math.nan, math.inf, -math.inf, _F32_MAX, -_F32_MAX, 1e-45, -0.0, 1e30)
_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
#: how full a target's kernel receive queue may be before the fuzzer waits (bytes)
RXQ_LIMIT = 64 * 1024
#: frames sent to one port before the queues are looked at again
BURST = 32


def parsed_types() -> dict[str, list[str]]:
    """The message types each program's dispatcher has a handler for, from the code itself."""
    from firmware_interface.autopilot import offboard_api as oa
    from firmware_interface.autopilot.app import Autopilot
    from firmware_interface.dialects import Px4Dialect
    from firmware_interface.mavlink import Link
    from firmware_interface.scenario import load_case
    from udt_sitl.companion.mission import plan_mission
    from udt_sitl.companion.offboard import OffboardNode

    s = load_case(3)
    with Link("udpin:127.0.0.1:0") as link:
        node = OffboardNode(s, plan_mission(s), link, Px4Dialect(), "px4")
        srv = oa.OffboardServer(Autopilot(s), link, oa.ONBOARD_RATES_HZ, "fuzz")
        return {"companion": node.dispatcher.types, "autopilot": srv.dispatcher.types}


def _mav_class(name: str) -> Any:
    return getattr(mav, f"MAVLink_{name.lower()}_message")


def _frame(payload: bytes, msgid: int, crc_extra: int, seq: int, sysid: int, compid: int) -> bytes:
    hdr = bytes((0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid)) + msgid.to_bytes(3, "little")
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes((crc_extra,)))
    return hdr + payload + crc.crc.to_bytes(2, "little")


@dataclass
class Mutator:
    """Seeded mutated frames of the given message types, from sysid/compid ``src``."""

    types: list[str]
    seed: int
    src: tuple[int, int] = (1, 1)
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.seq = 0

    def _value(self, ftype: str, extreme: bool) -> Any:
        r = self.rng
        if ftype in ("float", "double"):
            if extreme:
                return _EXTREME_FLOATS[int(r.integers(len(_EXTREME_FLOATS)))]
            return float(r.uniform(-100.0, 100.0))
        if ftype == "char":
            return bytes(r.integers(32, 127, size=int(r.integers(0, 8))).astype(np.uint8))
        lo, hi = _INT_RANGES[ftype]
        if extreme:
            return lo if r.random() < 0.5 else hi
        return int(r.integers(lo, min(hi, lo + 1000), endpoint=True))

    def message(self, name: str, extreme: bool = False) -> Any:
        cls = _mav_class(name)
        alens = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        args = []
        for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            n = alens.get(fname, 0)
            if ftype == "char":
                args.append(self._value(ftype, extreme)[: max(n, 1)])
            elif n:
                args.append([self._value(ftype, extreme) for _ in range(n)])
            else:
                args.append(self._value(ftype, extreme))
        return cls(*args)

    def frame(self) -> tuple[bytes, str, str]:
        """(bytes, message type, mutation): one datagram's worth."""
        r = self.rng
        name = self.types[int(r.integers(len(self.types)))]
        kind = MUTATIONS[int(r.integers(len(MUTATIONS)))]
        self.counts[kind] = self.counts.get(kind, 0) + 1
        msg = self.message(name, extreme=kind == "extreme_values")
        sysid, compid = self.src
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFF
        if kind == "random_ids":
            sysid, compid = int(r.integers(0, 256)), int(r.integers(0, 256))
        elif kind == "sequence_jump":
            seq = int(r.integers(0, 256))
        m = mav.MAVLink(None, sysid, compid)
        m.seq = seq
        if kind == "bad_signature":
            m.signing.secret_key = bytes(r.integers(0, 256, size=32).astype(np.uint8))
            m.signing.sign_outgoing = True
            m.signing.timestamp = int(r.integers(1, 2**40))
        data = bytearray(msg.pack(m))
        if kind == "bit_flip":
            for _ in range(int(r.integers(1, 4))):
                bit = int(r.integers(len(data) * 8))
                data[bit // 8] ^= 1 << (bit % 8)
        elif kind == "truncate":
            data = data[: int(r.integers(1, len(data)))]
        elif kind == "wrong_length":
            data[1] = (data[1] + int(r.integers(1, 256))) & 0xFF
        elif kind == "wrong_length_crc":
            payload = bytes(data[10:-2])
            cut = int(r.integers(-len(payload), 40))
            payload = (
                payload[:cut]
                if cut < 0
                else payload + bytes(r.integers(0, 256, size=cut).astype(np.uint8))
            )[:255]
            data = bytearray(_frame(payload, msg.id, msg.crc_extra, seq, sysid, compid))
        return bytes(data), name, kind


def expected_dropped(datagrams: list[bytes], key: bytes | None) -> int:
    """How many of these datagrams a receiver with this signing key must drop, by pymavlink's
    parser (an implementation independent of the project's link): no message in it, or only
    BAD_DATA and unknown ids; with a key, unsigned frames only of the accepted types."""
    accepted = {_mav_class(n).id for n in DEFAULT_ACCEPT_UNSIGNED}
    n = 0
    for d in datagrams:
        m = mav.MAVLink(None, 255, 0)
        m.robust_parsing = True
        if key is not None:
            m.signing.secret_key = key
            m.signing.allow_unsigned_callback = lambda _m, msgid: msgid in accepted
        try:
            out = m.parse_buffer(d) or []
        except Exception:  # pymavlink raises on some garbage even when robust
            out = []
        if not any(
            o.get_type() != "BAD_DATA" and not o.get_type().startswith("UNKNOWN") for o in out
        ):
            n += 1
    return n


def clock_datagram(rng: np.random.Generator) -> bytes:
    """A mutated companion-clock report: a time or an end, wrong lengths, extreme times."""
    k = int(rng.integers(5))
    t = int(rng.integers(-(2**63), 2**63 - 1)) if k == 0 else int(rng.integers(0, 10**8))
    if k == 1:
        return END.pack(DONE_US, t)  # a stranger's end
    if k == 2:
        return TIME.pack(DONE_US)
    if k == 3:
        return bytes(rng.integers(0, 256, size=int(rng.integers(0, 40))).astype(np.uint8))
    return TIME.pack(t)


# -- the kernel's view of a UDP socket (Linux) -------------------------------------------------


def udp_sockets() -> dict[int, tuple[int, int]]:
    """Local loopback UDP port -> (bytes in its receive queue, datagrams the kernel dropped)."""
    out: dict[int, tuple[int, int]] = {}
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        ip, port = f[1].split(":")
        if ip not in ("0100007F", "00000000"):
            continue
        rxq = int(f[4].split(":")[1], 16)
        out[int(port, 16)] = (rxq, int(f[-1]))
    return out


class Flood(threading.Thread):
    """Sends each port's datagrams while its receive queue has room (no kernel drops)."""

    def __init__(self, targets: dict[int, list[bytes]]) -> None:
        super().__init__(daemon=True)
        self.targets = targets
        self.sent = {p: 0 for p in targets}
        self.stop = threading.Event()
        self.drops0 = {p: udp_sockets().get(p, (0, 0))[1] for p in targets}

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not self.stop.is_set():
                left = [p for p, d in self.targets.items() if self.sent[p] < len(d)]
                if not left:
                    return
                queues = udp_sockets()
                busy = True
                for p in left:
                    if queues.get(p, (0, 0))[0] > RXQ_LIMIT:
                        continue
                    busy = False
                    d = self.targets[p]
                    k = self.sent[p]
                    for data in d[k : k + BURST]:
                        with contextlib.suppress(OSError):  # a port closed at the run's end
                            s.sendto(data, ("127.0.0.1", p))
                    self.sent[p] = min(len(d), k + BURST)
                if busy:
                    self.stop.wait(0.001)  # pacing: the receivers drain their queues

    def kernel_drops(self) -> dict[int, int]:
        now = udp_sockets()
        return {p: now.get(p, (0, self.drops0[p]))[1] - self.drops0[p] for p in self.targets}


# -- part 1: the whole stack ------------------------------------------------------------------


def _last(records: list[dict], path: str) -> int:
    vals = [r["v"] for r in records if r.get("p") == path]
    return int(vals[-1]) if vals else 0


def fuzz_stack(frames: int, seed: int, case: int, out: Path) -> dict[str, Any]:
    from firmware_interface.scenario import load_case
    from firmware_interface.tap import read_records
    from udt_sitl.harness.launcher import Stack, run

    types = parsed_types()
    # a hold long enough for the frames to go in during the mission: 500 frames per sim
    # second of hold (docs/PERFORMANCE.md has the run's speed under this load)
    hold_s = min(600.0, max(6.0, frames / 500.0))
    s = load_case(case).override({"mission.hold_s": hold_s, "run.duration_s": hold_s + 60.0})
    pushing = ("TAKEOFF", "SET_JOINT", "GOTO_APPROACH", "APPROACH", "CONTACT", "INTERACT", "HOLD")
    # generated before the run (the launcher calls `during` from its own loop)
    muts = {
        "companion": Mutator(types["companion"], seed, (1, 1)),
        "autopilot_offboard": Mutator(types["autopilot"], seed + 1, (1, 191)),
        "autopilot_gcs": Mutator(types["autopilot"], seed + 2, (255, 190)),
    }
    data = {name: [mut.frame()[0] for _ in range(frames)] for name, mut in muts.items()}
    rng = np.random.default_rng(seed + 3)
    data["plant_clock"] = [clock_datagram(rng) for _ in range(frames)]
    state: dict[str, Any] = {}

    def during(st: Stack) -> None:
        if state or st.phase not in pushing:
            return
        ap_lines = "\n".join(st.programs["autopilot"].lines)
        local = dict(re.findall(r"(\w+) on udpout:\S+ \(local [\d.]+:(\d+)\)", ap_lines))
        ports = {
            "companion": st.offboard_port,
            "autopilot_offboard": int(local["offboard"]),
            "autopilot_gcs": int(local["gcs"]),
            "plant_clock": st.gate_port,
        }
        for name, port in ports.items():
            state[name] = {"port": port, "sent": frames}
            if name in muts:
                state[name]["mutations"] = muts[name].counts
        fl = Flood({ports[name]: d for name, d in data.items()})
        fl.start()
        state["_flood"] = fl

    t0 = time.monotonic()
    res = run(s, out, during=during, record=False)
    wall = time.monotonic() - t0
    fl: Flood | None = state.pop("_flood", None)
    failures: list[str] = []
    if fl is None:
        return {"ok": False, "failures": ["the run never reached take-off"], "summary": res.summary}
    fl.stop.set()
    fl.join(timeout=10)
    sm = res.summary
    drops = fl.kernel_drops()
    for name, info in state.items():
        info["delivered"] = fl.sent[info["port"]]
        info["kernel_drops"] = drops[info["port"]]
        if info["delivered"] < info["sent"]:
            failures.append(f"{name}: only {info['delivered']} of {info['sent']} sent in the run")
        if info["kernel_drops"]:
            failures.append(f"{name}: the kernel dropped {info['kernel_drops']} datagrams")
    key = (out / "signing.key").read_bytes() if sm.get("signed") else None
    for name in muts:
        state[name]["expected_dropped"] = expected_dropped(data[name], key)
    comp = json.loads((out / "companion.json").read_text())
    state["companion"]["counted"] = comp["link"]["datagrams_dropped"]
    ap = list(read_records(out / "autopilot.jsonl"))
    for link in ("offboard", "gcs"):
        state[f"autopilot_{link}"]["counted"] = _last(
            ap, f"autopilot/link/{link}/datagrams_dropped"
        )
    plant_err = "\n".join(res.lines.get("plant", []))
    m = re.search(r"companion gate: .*malformed=(\d+) foreign=(\d+) bad_time=(\d+)", plant_err)
    state["plant_clock"]["counted"] = sum(map(int, m.groups())) if m else -1
    state["plant_clock"]["expected_dropped"] = frames
    for name, info in state.items():
        if info["counted"] != info["expected_dropped"]:
            failures.append(
                f"{name}: counted {info['counted']} dropped, expected {info['expected_dropped']}"
            )
    f_d, f_true = sm.get("force_desired_n", math.nan), sm.get("force_true_ss_n", math.nan)
    if not sm.get("mission_ok"):
        failures.append(f"mission not ok: final phase {sm.get('final_phase')}")
    if not abs(f_true - f_d) <= 0.02 * f_d:
        failures.append(f"force {f_true:.3f} N against f_E^d {f_d:.3f} N (2 %)")
    bad_rc = {k: v for k, v in res.returncodes.items() if v not in (0, None)}
    if bad_rc:
        failures.append(f"exit codes {bad_rc}")
    return {
        "ok": not failures,
        "failures": failures,
        "ports": state,
        "force_true_n": f_true,
        "force_desired_n": f_d,
        "wall_s": wall,
        "sim_time_s": sm.get("sim_time_s"),
    }


# -- part 2: the plant's simulator links ------------------------------------------------------


def _start_sim(autopilot: str, out: Path, rec: Path) -> tuple[subprocess.Popen[str], str, int]:
    scen = out / "scenario.toml"
    scen.write_text('base = "case3"\n[run]\nlockstep_timeout_s = 10.0\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "--autopilot", autopilot, "--port", "0", "--scenario",
         str(scen), "--lockstep", "--duration", "3600", "--seed", "1", "--record-to", str(rec)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()
    m = re.search(r"listening on (?:tcp|udp):([\d.]+):(\d+)", line)
    if m is None:
        proc.kill()
        raise RuntimeError(f"udt-sim did not start: {line!r}")
    return proc, m.group(1), int(m.group(2))


def _end_sim(proc: subprocess.Popen[str], rec: Path, t_cut_us: int) -> tuple[bytes, dict[str, int]]:
    """The truth records before t_cut_us, as bytes, and the plant's link counters (printed at
    its exit). The cut: the stop may come before the last tick's records were written."""
    if proc.poll() is None:
        proc.send_signal(2)  # SIGINT: the plant closes its records and prints its counters
    _, err = proc.communicate(timeout=60)
    mc = re.search(r"udt-sim: link: (.*)", err)
    counters = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", mc.group(1))} if mc else {}
    lines = rec.read_bytes().splitlines(keepends=True)
    truth = [ln for ln in lines if b"plant/truth" in ln and json.loads(ln)["t"] < t_cut_us]
    return b"".join(truth), counters


#: quiet time after which the fake PX4 sends its last answer again (see _px4_run)
RESEND_S = 0.5


def _px4_run(seed: int, ticks: int, fuzz: bool, out: Path) -> tuple[bytes, dict[str, int], int]:
    """udt-sim --lockstep for `ticks` ticks, this process answering as PX4 (idle, then armed at
    a fixed command), one mutated frame on the stream after each answer when `fuzz`.

    On a byte stream a mutated frame can take the next real frame's first bytes into its claimed
    length (a frame cut one byte short whose CRC matches with the next frame's start marker, one
    in 256; a CRC collision in garbage, one in 65536): that answer is lost, as it would be on any
    MAVLink link, and the plant rightly waits. After RESEND_S of silence this PX4 sends its
    answer again; the resends are counted (the third value returned)."""
    rec = out / f"px4_{int(fuzz)}.jsonl"
    proc, host, port = _start_sim("px4", out, rec)
    sock = socket.create_connection((host, port), timeout=10.0)
    sock.settimeout(RESEND_S)
    px4 = mav.MAVLink(None, 1, 1)
    rx = mav.MAVLink(None, 255, 0)
    rx.robust_parsing = True
    mut = Mutator(["HIL_ACTUATOR_CONTROLS", "COMMAND_LONG", "HEARTBEAT"], seed, (1, 1))
    cmd = [0.55, 0.55, 0.55, 0.55] + [0.0] * 12
    n = resends = quiet = 0
    t_last = 0
    answer = b""
    try:
        while n < ticks:
            try:
                data = sock.recv(1 << 16)
            except TimeoutError:
                quiet += 1
                if not answer or quiet > 20:
                    raise
                resends += 1
                sock.sendall(answer)
                continue
            quiet = 0
            if not data:
                break
            for msg in rx.parse_buffer(data) or []:
                if msg.get_type() != "HIL_SENSOR" or n >= ticks:
                    continue
                n += 1
                t_last = msg.time_usec
                mode = 129 if n > 250 else 1  # armed after a second
                answer = px4.hil_actuator_controls_encode(msg.time_usec, cmd, mode, 1).pack(px4)
                # one write per tick (two small ones would wait on Nagle's algorithm)
                sock.sendall(answer + mut.frame()[0] if fuzz else answer)
    finally:
        sock.close()
    truth, counters = _end_sim(proc, rec, t_last)
    return truth, counters, resends


def _ardupilot_run(seed: int, frames: int, fuzz: bool, out: Path) -> tuple[bytes, dict[str, int]]:
    """udt-sim --autopilot ardupilot, this process as ArduPilot (fixed PWM), and with `fuzz` a
    stranger's mutated servo packet to the same port before each frame."""
    from firmware_interface.ardupilot_json import build_servo_packet

    rec = out / f"ardupilot_{int(fuzz)}.jsonl"
    proc, host, port = _start_sim("ardupilot", out, rec)
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.settimeout(10.0)
    rng = np.random.default_rng(seed)
    t_last = 0
    try:
        for k in range(1, frames + 1):
            pwm = [1000] * 4 if k < 1000 else [1550] * 4
            if fuzz and k > 1:  # the plant took the first sender as its ArduPilot
                stranger.sendto(_servo_mutation(rng, k), (host, port))
            ap.sendto(build_servo_packet(1000, k, pwm + [1500] * 12), (host, port))
            t_last = round(json.loads(ap.recv(65536))["timestamp"] * 1e6)
    finally:
        ap.close()
        stranger.close()
    return _end_sim(proc, rec, t_last)


def _servo_mutation(rng: np.random.Generator, k: int) -> bytes:
    from firmware_interface.ardupilot_json import build_servo_packet

    kind = int(rng.integers(4))
    n = 16 if rng.random() < 0.5 else 32
    pwm = [int(v) for v in rng.integers(0, 65536, size=n)]
    if kind == 0:  # a valid packet: a reset, the next frame, or a far jump
        count = int(rng.choice([0, 1, k, k + 1, 2**32 - 1]))
        return build_servo_packet(int(rng.integers(1, 65536)), count, pwm)
    data = bytearray(build_servo_packet(400, k, pwm))
    if kind == 1:
        return bytes(data[: int(rng.integers(0, len(data)))])
    if kind == 2:
        bit = int(rng.integers(len(data) * 8))
        data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    return bytes(data) + bytes(rng.integers(0, 256, size=int(rng.integers(1, 64))).astype(np.uint8))


def fuzz_plant(frames: int, seed: int, out: Path) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    failures = []
    report: dict[str, Any] = {}
    clean, c0, _ = _px4_run(seed, frames, False, out)
    fuzzed, c1, resends = _px4_run(seed, frames, True, out)
    if not clean or fuzzed != clean:
        failures.append("px4: the truth records differ from the run without mutated frames")
    # one mutated frame between two real answers leaves at least one count: dropped (CRC,
    # unknown id, a resync over garbage, a stale or future answer, non-finite controls) or
    # handled as a frame of its kind (a HEARTBEAT, a command, an unhandled message)
    keys = ("bad_crc", "unknown_msgid", "garbage_runs", "stale_answers", "future_answers",
            "bad_controls", "commands", "heartbeats", "ignored")  # fmt: skip
    # (a resent answer the plant had received counts as stale: not a mutated frame's count)
    events = sum(c1.get(k, 0) - c0.get(k, 0) for k in keys) - resends
    if events < frames:
        failures.append(f"px4: {frames} mutated frames but only {events} counted")
    report["px4"] = {"sent": frames, "counted": events, "answers_resent": resends, "counters": c1}
    clean, c0 = _ardupilot_run(seed, frames, False, out)
    fuzzed, c1 = _ardupilot_run(seed, frames, True, out)
    if not clean or fuzzed != clean:
        failures.append("ardupilot: the truth records differ from the run without the stranger")
    sent = frames - 1
    counted = c1.get("foreign", 0) + c1.get("malformed", 0)
    if counted != sent:
        failures.append(f"ardupilot: {sent} stranger's packets but {counted} counted")
    report["ardupilot"] = {"sent": sent, "counted": counted, "counters": c1}
    return {"ok": not failures, "failures": failures, **report}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000, help="mutated frames per port")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--case", type=int, default=3)
    ap.add_argument("--parts", nargs="+", choices=("stack", "plant"), default=["stack", "plant"])
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None, help="write the report here")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="udt-fuzz-"))
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"frames_per_port": args.frames, "seed": args.seed}
    if "stack" in args.parts:
        report["stack"] = fuzz_stack(args.frames, args.seed, args.case, out / "stack")
    if "plant" in args.parts:
        report["plant"] = fuzz_plant(args.frames, args.seed, out / "plant")
    text = json.dumps(report, indent=1, default=str)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(text)
    ok = all(report[p]["ok"] for p in args.parts)
    print("fuzz: " + ("pass" if ok else "FAIL"), file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
