#!/usr/bin/env python3
"""Inspect a run's Rerun recording with the SDK's own reader (``rerun.chunk``).

    .venv/bin/python tools/inspect_recording.py runs/demo/recording.rrd            # entities
    .venv/bin/python tools/inspect_recording.py runs/demo/recording.rrd --plot timeline.png

The listing gives every entity with its row count and, for scalar series, the sim-time span
and value range, then the file's size per simulated second. ``--plot`` draws the force, thrust and angle series and the mission phases
from the recording alone (the README's timeline picture).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(
    path: Path,
) -> tuple[
    dict[str, tuple[np.ndarray, np.ndarray]], dict[str, list[tuple[float, str]]], dict[str, int]
]:
    import rerun.chunk as rc

    scalars: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    texts: dict[str, list[tuple[float, str]]] = defaultdict(list)
    rows: dict[str, int] = defaultdict(int)
    for chunk in rc.RrdReader(str(path)).store().stream():
        rows[chunk.entity_path] += chunk.num_rows
        if "sim_time" not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        t = rb.column("sim_time").cast("int64").to_numpy() * 1e-9  # durations in ns
        if "Scalars:scalars" in names:
            v = np.array(
                [
                    np.ravel(x)[0] if x is not None else np.nan
                    for x in rb.column("Scalars:scalars").to_pylist()
                ],
                dtype=float,
            )
            scalars[chunk.entity_path].append((t, v))
        elif "TextLog:text" in names:
            for ti, s in zip(t, rb.column("TextLog:text").to_pylist(), strict=True):
                texts[chunk.entity_path].append(
                    (float(ti), str(s[0] if isinstance(s, list) else s))
                )
    merged = {}
    for e, parts in scalars.items():
        tt = np.concatenate([p[0] for p in parts])
        vv = np.concatenate([p[1] for p in parts])
        order = np.argsort(tt, kind="stable")
        merged[e] = (tt[order], vv[order])
    return merged, dict(texts), dict(rows)


def plot(path: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc, texts, _ = load(path)
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    panels = (
        (
            "contact force along $Z_E$ (N)",
            [
                ("/companion/force_des_n", "desired", "k--"),
                ("/companion/force_est_n", "estimated (Kalman)", "C0-"),
                ("/companion/force_est_hybrid_n", "estimated (hybrid)", "C2-"),
                ("/plant/truth/force_e/z", "true (plant)", "C3-"),
            ],
        ),
        (
            "total thrust (N)",
            [
                ("/companion/thrust_sp_n", "setpoint", "k--"),
                ("/plant/truth/thrust_n", "measured (plant)", "C3-"),
            ],
        ),
        (
            "angle (deg)",
            [
                ("/companion/roll_sp_deg", "roll setpoint", "k--"),
                ("/plant/truth/roll_deg", "roll (plant)", "C0-"),
                ("/companion/alpha_sp_deg", "joint setpoint", "k:"),
                ("/plant/truth/joint_deg", "joint (plant)", "C1-"),
            ],
        ),
    )
    for ax, (title, series) in zip(axes, panels, strict=True):
        for ent, label, style in series:
            if ent in sc:
                t, v = sc[ent]
                ax.plot(t, v, style, lw=1.2, label=label)
        ax.set_ylabel(title)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, ncol=2)
    if "/companion/force_des_n" in sc:
        # On the ground the observer sees the ground's reaction as a large "external" force;
        # scale the force panel to the push itself.
        f_max = float(np.nanmax(sc["/companion/force_des_n"][1]))
        axes[0].set_ylim(-0.5, 1.6 * f_max if f_max > 0 else 1.0)
    phases = texts.get("/companion/phase", [])
    for i, (t0, name) in enumerate(phases):
        t1 = phases[i + 1][0] if i + 1 < len(phases) else None
        label = name.split(":")[0]
        for ax in axes:
            ax.axvline(t0, color="0.6", lw=0.6)
        if t1 is None or t1 - t0 > 1.0:
            axes[0].text(
                t0 + 0.1,
                0.98,
                label,
                transform=axes[0].get_xaxis_transform(),
                fontsize=7,
                va="top",
                rotation=90,
                color="0.35",
            )
    axes[-1].set_xlabel("sim_time (s)")
    fig.suptitle(
        f"{path.parent.name}: truth, estimates and setpoints of the three programs on one timeline"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("recording", type=Path)
    p.add_argument("--plot", type=Path, help="write the timeline picture to this PNG")
    a = p.parse_args()
    if a.plot:
        plot(a.recording, a.plot)
        print(f"wrote {a.plot}")
        return 0
    sc, texts, rows = load(a.recording)
    for e in sorted(rows):
        if e in sc:
            t, v = sc[e]
            fin = v[np.isfinite(v)]
            rng = f"[{fin.min():.4g}, {fin.max():.4g}]" if fin.size else "-"
            print(f"{e:<45} {rows[e]:>7} rows  t {t[0]:7.2f}..{t[-1]:7.2f} s  values {rng}")
        elif e in texts:
            print(f"{e:<45} {rows[e]:>7} rows  last: {texts[e][-1][1][:60]}")
        else:
            print(f"{e:<45} {rows[e]:>7} rows")
    # the size at sweep scale: bytes on disk per simulated second
    span = max((t[-1] for t, _ in sc.values() if t.size), default=0.0)
    size = a.recording.stat().st_size
    if span > 0:
        print(
            f"{size / 1e6:.2f} MB for {span:.1f} s of sim time: {size / span / 1e3:.0f} kB per sim s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
