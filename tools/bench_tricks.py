#!/usr/bin/env python3
"""Each small speed trick against the plain code it replaces, in the current design (issue 14).

    .venv/bin/python tools/bench_tricks.py [--number N] [--repeat R] [--json]

For each trick: CPU microseconds per call of the trick and of the plain code (best of --repeat
runs of --number calls, ``time.process_time``), the calls per sim second of case 3 (the rates of
the scenario: IMU ticks, records, control steps) and what the trick saves per sim second, as a
share of the CPU the in-process stack spends on a sim second of case 3 (measured here by one
``run(..., in_process=True)`` of case 3 without recording). A trick that saves under
``--keep-above`` per cent of that (default 0.5: below the run-to-run noise of any whole-stack
benchmark here) does not pay for the harder reading.

The whole-process tricks (the autopilot's busy-poll, the companion's --share-cpu yields, the
launcher's SCHED_IDLE thread) are measured by ``tools/bench_stack.py`` A/B runs instead
(docs/PERFORMANCE.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from firmware_interface.mavlink import mavlink2, messages
from firmware_interface.scenario import load_case
from firmware_interface.tap import Tap


def _best_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    t = timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)
    return 1e6 * min(t) / number


class _Frame(NamedTuple):
    msgid: int
    sysid: int
    compid: int
    payload: bytes


def _stack_cpu_us_per_sim_s(duration_s: float) -> float:
    """CPU microseconds per sim second of the in-process stack, case 3, no recording."""
    from udt_sitl.harness.launcher import apply_overrides, run

    sc = apply_overrides(load_case(3), duration_s=duration_s)
    with tempfile.TemporaryDirectory() as d:
        c0 = time.process_time()
        run(sc, Path(d) / "run", in_process=True, record=False)
        return 1e6 * (time.process_time() - c0) / duration_s


def _tricks() -> list[tuple[str, str, float, Callable[[], object], Callable[[], object]]]:
    """(name, where, calls per sim second, trick, plain)."""
    sc = load_case(3)
    imu_hz = sc.sensors.imu_rate_hz
    rec_hz = sc.run.record_rate_hz
    ctl_hz = sc.companion.control_rate_hz
    isfinite = math.isfinite
    six = (0.1, 0.2, -9.8, 0.01, 0.02, 0.03)
    thirteen = (1.0, 2.0, 3.0, 4.0, 5.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    payload = bytes(range(40))
    new = tuple.__new__

    # A truth record's ten contact values, formatted or reused.
    contact_tpl = "".join(f'{{"t":@,"p":"truth/c{k}","v":%r}}\n' for k in range(10))
    contact = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0.1, 0.7, 1.75)
    cached = [contact, contact_tpl % contact]

    def contact_reuse() -> str:
        if cached[0] is contact:
            return cached[1]
        return contact_tpl % contact

    # A 13-line record (the plant's truth at 50 Hz): one %-template, as the programs had, against
    # Tap.log_many, which they use now.
    layout = [3, 3, 3, 4, 3, 0, 0, 4, 0, 3, 3, 0, 3]
    values: list[Any] = [0.25 if n == 0 else tuple(0.1 * k for k in range(n)) for n in layout]
    items = [(f"plant/truth/v{k}", v) for k, v in enumerate(values)]
    flat = tuple(x for v in values for x in (v if isinstance(v, tuple) else (v,)))
    fields = ["%r" if n == 0 else "[" + ",".join(["%r"] * n) + "]" for n in layout]
    tpl = "".join(f'{{"t":@,"p":"plant/truth/v{k}","v":{v}}}\n' for k, v in enumerate(fields))
    n_count = tpl.count("n")
    folder = Path(tempfile.mkdtemp())
    tap = Tap(folder / "bench.jsonl")
    sink = (folder / "template.jsonl").open("w", buffering=1 << 16)

    def template() -> None:
        text = tpl % flat
        if text.count("n") == n_count:  # finite floats' reprs hold no "n" (nan, inf do)
            sink.write(text.replace("@", "5"))

    # Small-vector math in plain floats (the autopilot's attitude) against numpy.
    qa, qb = (0.99, 0.01, -0.02, 0.1), (0.98, 0.0, 0.05, -0.1)
    na, nb = np.array(qa), np.array(qb)

    def quat_floats() -> tuple[float, float, float, float]:
        a0, a1, a2, a3 = qa
        b0, b1, b2, b3 = qb
        return (
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        )

    def quat_numpy() -> np.ndarray:
        w = na[0] * nb[0] - na[1:] @ nb[1:]
        v = na[0] * nb[1:] + nb[0] * na[1:] + np.cross(na[1:], nb[1:])
        return np.concatenate(([w], v))

    # Received-message builders: the exec-built __dict__ fill against pymavlink's constructor,
    # over the five telemetry messages of the companion's control step.
    from bench_link import _messages

    built = []
    for msg in _messages()[:5]:
        plan = messages.decode_plan(msg.get_msgId())
        assert plan is not None
        payload = msg.pack(mavlink2.MAVLink(None, 1, 1))[10:-2]
        t = plan.unpack(payload.ljust(plan.size, b"\x00"))
        hd = (0xFD, len(payload), 0, 0, 3, 1, 1, msg.get_msgId(), 0)
        built.append((plan.build, plan._ctor_builder(), t, hd))

    def builders(k: int) -> None:
        for b in built:
            b[k](b[2], b[3], 0, b"", False, None)

    return [
        (
            "finite check, 6 floats: sum vs all(map)",
            "autopilot tick, companion IMU, plant controls",
            3 * imu_hz,
            lambda: isfinite(six[0] + six[1] + six[2] + six[3] + six[4] + six[5]),
            lambda: all(map(isfinite, six)),
        ),
        (
            "finite check, 13 floats: sum vs all(map)",
            "companion 50 Hz record",
            ctl_hz,
            lambda: isfinite(sum(thirteen)),
            lambda: all(map(isfinite, thirteen)),
        ),
        (
            "named tuple: tuple.__new__ vs the class",
            "plant / autopilot frames, HIL decoders",
            4 * imu_hz,
            lambda: new(_Frame, (105, 1, 1, payload)),
            lambda: _Frame(105, 1, 1, payload),
        ),
        (
            "truth contact block: reused text vs formatted",
            "plant 50 Hz truth record",
            rec_hz,
            contact_reuse,
            lambda: contact_tpl % contact,
        ),
        (
            "13 record lines: one template vs Tap.log_many",
            "plant truth record (the autopilot's and companion's are shorter)",
            rec_hz,
            template,
            lambda: tap.log_many(5, items),
        ),
        (
            "quaternion product: plain floats vs numpy",
            "autopilot attitude (at least once a tick)",
            imu_hz,
            quat_floats,
            quat_numpy,
        ),
        (
            "5 received messages: exec-built __dict__ vs constructor",
            "companion telemetry datagram, each control step",
            ctl_hz,
            lambda: builders(0),
            lambda: builders(1),
        ),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--number", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--duration", type=float, default=10.0, help="sim s of the reference run")
    ap.add_argument("--keep-above", type=float, default=0.5, help="per cent of the stack's CPU")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    stack = _stack_cpu_us_per_sim_s(a.duration)
    rows: list[dict[str, Any]] = []
    for name, where, per_s, trick, plain in _tricks():
        tu, pu = _best_us(trick, a.number, a.repeat), _best_us(plain, a.number, a.repeat)
        saved = (pu - tu) * per_s
        rows.append(
            {
                "trick": name,
                "where": where,
                "trick_us": round(tu, 3),
                "plain_us": round(pu, 3),
                "calls_per_sim_s": per_s,
                "saved_us_per_sim_s": round(saved, 1),
                "saved_pct_of_stack": round(100 * saved / stack, 3),
                "pays": 100 * saved / stack >= a.keep_above,
            }
        )
    if a.json:
        print(json.dumps({"stack_cpu_us_per_sim_s": round(stack), "tricks": rows}, indent=1))
        return 0
    print(f"in-process stack, case 3: {stack / 1e3:.0f} ms CPU per sim second")
    print(f"{'trick':55} {'trick':>7} {'plain':>7} {'/sim s':>7} {'saved %':>8}  pays")
    for r in rows:
        print(
            f"{r['trick']:55} {r['trick_us']:7.3f} {r['plain_us']:7.3f} "
            f"{r['calls_per_sim_s']:7.0f} {r['saved_pct_of_stack']:8.3f}  {r['pays']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
