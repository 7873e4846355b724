"""The companion in closed loop with the plant and the simulated autopilot (issue 5, "What it
must show"): ``udt-sim --lockstep`` + ``udt-autopilot --lockstep-companion`` + ``udt-offboard``
on free loopback ports, the mission to DONE, and the observers against the plant's true
contact force (``plant/truth/force_e`` z): steady-state error <= 0.05 N, RMS during the contact
phase (INTERACT + HOLD) <= 0.1 N, for the Kalman and the hybrid observer side by side.
"""

from __future__ import annotations

import json
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_interface.tap import read_records

pytestmark = [pytest.mark.integration, pytest.mark.slow]

LISTEN = re.compile(r"udt-sim: listening on tcp:([\d.]+):(\d+)")
SS_WINDOW_US = 2_000_000  # steady state: the last 2 s of HOLD


def _entry(module: str) -> list[str]:
    return [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())"]


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    def __init__(self, name: str, argv: list[str]) -> None:
        self.name = name
        self.lines: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        self.p = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.all.append(line.rstrip("\n"))
            self.lines.put(line)

    def wait_line(self, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None:
                    break
                continue
            m = pattern.search(line)
            if m:
                return m
        raise AssertionError(
            f"{self.name} never printed {pattern.pattern}:\n" + "\n".join(self.all[-20:])
        )

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=10)


def run_stack(tmp: Path, scenario_text: str, timeout_s: float = 240.0) -> dict[str, Any]:
    scen = tmp / "scenario.toml"
    scen.write_text(scenario_text)
    files = {k: tmp / f"{k}.jsonl" for k in ("plant", "autopilot", "companion")}
    procs: list[Proc] = []
    try:
        sim_argv = [*_entry("sim.cli"), "--autopilot", "px4", "--port", "0", "--lockstep"]
        sim_argv += [
            "--scenario",
            str(scen),
            "--duration",
            "80",
            "--record-to",
            str(files["plant"]),
        ]
        plant = Proc("plant", sim_argv)
        procs.append(plant)
        port = int(plant.wait_line(LISTEN, 120).group(2))
        oport = _free_udp_port()
        comp_argv = [
            *_entry("udt_sitl.companion.offboard"),
            "--connect",
            f"udpin:127.0.0.1:{oport}",
        ]
        comp_argv += ["--autopilot", "px4", "--scenario", str(scen)]
        comp_argv += [
            "--record-to",
            str(files["companion"]),
            "--summary-out",
            str(tmp / "companion.json"),
        ]
        comp = Proc("companion", comp_argv)
        procs.append(comp)
        ap_argv = [*_entry("firmware_interface.autopilot.cli"), "--sim", f"tcp:127.0.0.1:{port}"]
        ap_argv += ["--offboard", f"udpout:127.0.0.1:{oport}", "--scenario", str(scen)]
        ap_argv += ["--lockstep-companion", "--record-to", str(files["autopilot"])]
        procs.append(Proc("autopilot", ap_argv))
        rc = comp.p.wait(timeout=timeout_s)
    finally:
        for p in reversed(procs):
            p.stop()
    return {"rc": rc, "files": files, "companion_out": "\n".join(comp.all)}


def observer_errors(files: dict[str, Path]) -> dict[str, Any]:
    truth: dict[int, float] = {}
    for r in read_records(files["plant"]):
        if r["p"] == "plant/truth/force_e":
            truth[r["t"]] = r["v"][2]
    est: dict[str, dict[int, float]] = {"kalman": {}, "hybrid": {}}
    phases: list[tuple[int, str]] = []
    for r in read_records(files["companion"]):
        p = r["p"]
        if p == "companion/force_est_n":
            est["kalman"][r["t"]] = r["v"]
        elif p == "companion/force_est_hybrid_n":
            est["hybrid"][r["t"]] = r["v"]
        elif p == "companion/phase":
            phases.append((r["t"], r["s"]))
    names = [n for _, n in phases]
    t_int = phases[names.index("INTERACT")][0]
    t_hold = phases[names.index("HOLD")][0]
    t_end = phases[names.index("HOLD") + 1][0]
    t_truth = np.array(sorted(truth))
    f_truth = np.array([truth[t] for t in t_truth])
    out: dict[str, Any] = {"phases": names}
    for kind, series in est.items():
        t = np.array(sorted(series))
        f = np.array([series[k] for k in t])
        # Truth at the estimate's times (both on the 20 ms grid; interpolation covers offsets).
        ft = np.interp(t, t_truth, f_truth)
        contact = (t >= t_int) & (t < t_end)
        ss = (t >= max(t_hold, t_end - SS_WINDOW_US)) & (t < t_end)
        out[kind] = {
            "ss_est_n": float(f[ss].mean()),
            "ss_true_n": float(ft[ss].mean()),
            "ss_error_n": float(abs(f[ss].mean() - ft[ss].mean())),
            "rms_error_n": float(np.sqrt(np.mean((f[contact] - ft[contact]) ** 2))),
            "samples": int(contact.sum()),
        }
    return out


CASES = {
    "case3": 'base = "case3"\n',
    "beta_plus60": 'base = "case3"\n[surface]\nbeta_deg = 60.0\n[mission]\nroll_deg = 10.0\n',
}


@pytest.mark.parametrize("name", list(CASES))
def test_closed_loop_observer_accuracy(name: str, tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    res = run_stack(tmp_path, CASES[name])
    assert res["rc"] == 0, res["companion_out"][-4000:]
    err = observer_errors(res["files"])
    assert err["phases"][-1] == "DONE"
    summary = json.loads((tmp_path / "companion.json").read_text())
    assert summary["final_phase"] == "DONE"
    print(
        f"\nnode step wall {summary.get('step_cost_us')}, CPU/step {summary.get('cpu_per_step_us')} us"
    )
    print(f"\n{name}: observer vs plant truth (steady state = last 2 s of HOLD)")
    print(f"{'observer':>8} {'ss est N':>9} {'ss true N':>9} {'ss err N':>9} {'rms N':>7}")
    for kind in ("kalman", "hybrid"):
        e = err[kind]
        print(
            f"{kind:>8} {e['ss_est_n']:9.4f} {e['ss_true_n']:9.4f} {e['ss_error_n']:9.4f} {e['rms_error_n']:7.4f}"
        )
    for kind in ("kalman", "hybrid"):
        e = err[kind]
        assert e["samples"] > 200  # INTERACT + HOLD at 50 Hz: several seconds of contact
        # Issue 5: steady-state error <= 0.05 N, RMS over the contact phase <= 0.1 N.
        assert e["ss_error_n"] <= 0.05, (kind, e)
        assert e["rms_error_n"] <= 0.1, (kind, e)
