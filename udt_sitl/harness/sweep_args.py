"""The flags of ``udt-sitl sweep`` and ``udt-sitl sweep-report`` (issue 15), apart from their
modules so that building the CLI's parser imports neither NumPy nor PyArrow."""

from __future__ import annotations

import argparse


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "spec", help="the sweep spec (TOML: base, repeats, [set], [axes]; README Sweeps)"
    )
    p.add_argument("--out", default=None, help="sweep folder (default runs/sweep-<spec name>)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local process pool size (default: the CPUs this process may use)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run on this existing Dask distributed cluster instead of the local pool",
    )
    p.add_argument(
        "--run-timeout",
        type=float,
        default=None,
        metavar="S",
        help="wall time limit of one run (default 120 s + 2 x the scenario's run.duration_s)",
    )
    p.add_argument(
        "--keep-runs", action="store_true", help="keep each run's folder in DIR/runs/run-NNNNNN"
    )
    p.add_argument(
        "--record", action="store_true", help="a Rerun recording in each kept run folder"
    )
    p.add_argument(
        "--autopilot",
        choices=("sim", "px4", "ardupilot"),
        default="sim",
        help="the simulated autopilot in process (default), or real SITL builds via "
        "PX4_SITL_BIN / ARDUPILOT_SITL_BIN, each run on its own instance",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        help="real-time factor of a real-firmware run (ArduPilot is always paced, default 1; "
        "PX4 runs in its lockstep unless given)",
    )
    p.add_argument(
        "--retry-errors",
        action="store_true",
        help="on resume, run again the runs whose row has status error",
    )


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="a sweep folder (with results.parquet and sweep.json)")
    p.add_argument("--out", default=None, help="where the PNGs and report.md go (default DIR)")
