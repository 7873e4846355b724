#!/usr/bin/env python3
"""A screenshot of the real Rerun viewer on a run's recording, at a chosen sim time.

    .venv/bin/python tools/viewer_screenshot.py runs/demo/recording.rrd docs/viewer.png

The viewer runs headless (``rerun --headless``: an offscreen harness on Mesa's software Vulkan,
no display needed; ``apt-get install mesa-vulkan-drivers``), opens the recording with the
blueprint the recorder wrote, and is driven through its gRPC port (``rerun.experimental.
ViewerClient``): the time cursor goes to the middle of HOLD (from the run folder's
``summary.json``; ``--at`` gives a sim time instead), paused, and the whole window is saved.
"""

from __future__ import annotations

import argparse
import itertools
import json
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hold_middle_s(rrd: Path) -> float:
    """The middle of the HOLD phase of the run whose folder holds ``rrd``."""
    summary = json.loads((rrd.parent / "summary.json").read_text())
    phases = summary["phases"]
    for a, b in itertools.pairwise(phases):
        if a["phase"] == "HOLD":
            return 0.5 * (a["t_s"] + b["t_s"])
    raise SystemExit(f"{rrd.parent / 'summary.json'}: no HOLD phase; give --at")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("recording", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--at", type=float, default=None, help="sim time (s); default mid-HOLD")
    ap.add_argument("--size", default="1600x1000", help="window size in points (WxH)")
    ap.add_argument("--settle", type=float, default=8.0, help="wait before the shot (s)")
    ap.add_argument("--timeout", type=float, default=120.0, help="wall-clock limit (s)")
    args = ap.parse_args(argv)
    from rerun.experimental import ViewerClient

    at = args.at if args.at is not None else hold_middle_s(args.recording)
    port = free_port()
    viewer = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("rerun")),
            "--headless",
            "--port",
            str(port),
            "--window-size",
            args.size,
            str(args.recording),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + args.timeout
    try:
        client = None
        while client is None:
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                state = client.get_state()
                if not getattr(state, "recordings", None):
                    client = None  # up, the recording not yet loaded
            except Exception:  # not listening yet
                client = None
            if viewer.poll() is not None:
                raise SystemExit(
                    f"the viewer exited: {viewer.stderr.read() if viewer.stderr else ''}"
                )
            if time.monotonic() > deadline:
                raise SystemExit(f"no viewer with the recording within {args.timeout:g} s")
            if client is None:
                time.sleep(0.5)  # polling a starting process, not synchronising a test
        client.set_time("sim_time", duration=at, play_state="paused")
        time.sleep(args.settle)  # the viewer's start-up notifications fade out
        args.out.parent.mkdir(parents=True, exist_ok=True)
        client.save_screenshot(str(args.out.resolve()))
        print(f"wrote {args.out} (sim time {at:.2f} s)")
    finally:
        if viewer.poll() is None:
            viewer.terminate()
            viewer.wait(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
