"""``udt-sitl sweep-report DIR``: the figures and the statistics of a sweep (issue 15).

Writes into DIR (or --out):

- ``feasibility_map.png``: success (left) and steady-state force error (right) of the runs
  over beta x phi_d, on the model's map of the plane: infeasible (phi0 >= beta0 or mixed
  signs), within 0.5 deg of the singularity, beyond the vehicle's thrust
  (mission.max_thrust_fraction of the rotors' maximum), and the singular line beta0 = phi0;
- ``settle_times.png``: the distribution of settle times (the sim autopilot's 3 s bound drawn);
- ``observer_error.png``: the observer's error against the desired force;
- ``report.md``: counts by status, statistics of each quantity, success by axis value, the
  errors, and the figures.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from firmware_interface.scenario import Scenario, scenario_from_dict
from udt_sitl.companion import model
from udt_sitl.harness.summary import BOUNDS

#: the model's map of the (beta, phi) plane: code -> (label, colour)
REGIONS = {
    0: ("feasible", "#ffffff"),
    1: ("infeasible (phi0 >= beta0 or mixed signs)", "#d9d9d9"),
    2: ("singular (alpha0 < 0.5 deg)", "#9e9e9e"),
    3: ("beyond the vehicle's thrust", "#fdd9a8"),
}


class ReportError(ValueError):
    """A folder that holds no sweep results."""


def load(dir_: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    import pyarrow.parquet as pq

    res = dir_ / "results.parquet"
    if not res.is_file():
        raise ReportError(f"{res}: no such file (run udt-sitl sweep SPEC --out {dir_} first)")
    meta: dict[str, Any] = {}
    if (dir_ / "sweep.json").is_file():
        meta = json.loads((dir_ / "sweep.json").read_text())
    return pq.read_table(res).to_pylist(), meta


def region_grid(s: Scenario, beta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    """REGIONS code of each (phi, beta) grid point, by what the model refuses there."""
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    t_max = s.mission.max_thrust_fraction * s.vehicle.thrust_max_n
    out = np.zeros((phi_deg.size, beta_deg.size), dtype=int)
    for i, p in enumerate(np.radians(phi_deg)):
        for j, b in enumerate(np.radians(beta_deg)):
            try:
                model.pose_for_roll(b, p, g_t, t_max)
            except model.ThrustLimitError:
                out[i, j] = 3
            except model.SingularPoseError:
                out[i, j] = 2
            except model.ModelError:
                out[i, j] = 1
    return out


def _num(rows: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    return np.array(
        [float(r[key]) if r.get(key) is not None else np.nan for r in rows], dtype=float
    )


def _force_error_pct(rows: Sequence[dict[str, Any]]) -> np.ndarray:
    got, want = _num(rows, "force_true_ss_n"), _num(rows, "force_desired_n")
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (got - want) / want


def _plane(rows: Sequence[dict[str, Any]]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The beta and phi windows of the maps: the half plane of the runs' betas, phi from 0 to
    past the runs' largest |phi| (so the singular line and the thrust limit are in view)."""
    b, p = _num(rows, "beta_deg"), _num(rows, "roll_deg_desired")
    fb = b[np.isfinite(b)]
    neg = fb.size > 0 and bool(np.all(fb < 0))
    pos = fb.size > 0 and bool(np.all(fb > 0))
    bw = (-90.0, 0.0) if neg else (0.0, 90.0) if pos else (-90.0, 90.0)
    fp = np.abs(p[np.isfinite(p)])
    reach = max(45.0, float(fp.max()) + 5.0 if fp.size else 45.0)
    pw = (-reach, 0.0) if neg else (0.0, reach) if pos else (-reach, reach)
    return bw, pw


def _background(
    ax: Any, s: Scenario, bw: tuple[float, float], pw: tuple[float, float]
) -> list[Any]:
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    beta = np.linspace(bw[0], bw[1], 181)
    phi = np.linspace(pw[0], pw[1], 121)
    codes = region_grid(s, beta, phi)
    cmap = ListedColormap([REGIONS[k][1] for k in sorted(REGIONS)])
    ax.pcolormesh(
        beta, phi, codes, cmap=cmap, vmin=-0.5, vmax=len(REGIONS) - 0.5, shading="nearest"
    )
    lo, hi = max(bw[0], pw[0]), min(bw[1], pw[1])
    ax.plot([lo, hi], [lo, hi], "k--", lw=1.2)
    ax.set_xlim(bw[0] - 2.0, bw[1] + 2.0)  # a point at +-90 deg whole
    ax.set_ylim(*pw)
    ax.set_xlabel(r"surface angle $\beta$ (deg)")
    ax.set_ylabel(r"desired roll $\phi_d$ (deg)")
    ax.grid(True, color="#bbbbbb", lw=0.4, alpha=0.6)
    present = set(np.unique(codes).tolist())
    handles: list[Any] = [
        Patch(facecolor=REGIONS[k][1], edgecolor="#888888", label=REGIONS[k][0])
        for k in sorted(REGIONS)
        if k in present
    ]
    handles.append(Line2D([], [], color="k", ls="--", label=r"singular line $\beta_0 = \phi_0$"))
    return handles


def _points(rows: Sequence[dict[str, Any]]) -> dict[tuple[float, float], list[dict[str, Any]]]:
    """The runs by their (beta, phi_d) point (repeats and other axes together)."""
    out: dict[tuple[float, float], list[dict[str, Any]]] = {}
    for r in rows:
        b, p = r.get("beta_deg"), r.get("roll_deg_desired")
        if b is None or p is None:
            continue
        out.setdefault((round(float(b), 6), round(float(p), 6)), []).append(r)
    return out


def draw_maps(rows: Sequence[dict[str, Any]], s: Scenario, path: Path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    bw, pw = _plane(rows)
    pts = _points(rows)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(14, 6.8), constrained_layout=True)
    handles = _background(a1, s, bw, pw)
    _background(a2, s, bw, pw)
    xs = np.array([k[0] for k in pts])
    ys = np.array([k[1] for k in pts])
    ran = [[r for r in v if r["status"] != "error"] for v in pts.values()]
    frac = np.array([np.mean([r["status"] == "ok" for r in v]) if v else np.nan for v in ran])
    has = np.isfinite(frac)
    sc = a1.scatter(
        xs[has], ys[has], c=frac[has], cmap="RdYlGn", vmin=0, vmax=1, s=70, edgecolors="k", zorder=3
    )
    if np.any(~has):
        a1.scatter(xs[~has], ys[~has], marker="x", c="k", s=50, zorder=3)
    if len(pts) <= 60:
        for (x, y), v in zip(pts, pts.values(), strict=True):
            ok = sum(r["status"] == "ok" for r in v)
            a1.annotate(
                f"{ok}/{len(v)}", (x, y), textcoords="offset points", xytext=(6, 5), fontsize=7
            )
    fig.colorbar(sc, ax=a1, label="success fraction (mission_ok)", shrink=0.85)
    a1.set_title(f"success of {len(rows)} runs (numbers: ok / runs at the point)")
    error_mark = Line2D(
        [],
        [],
        marker="x",
        color="k",
        ls="",
        label="error (refused before flight, or did not finish)",
    )
    fig.legend(
        handles=[*handles, error_mark],
        loc="outside lower center",
        ncol=3,
        fontsize=8,
        frameon=False,
    )
    err = (
        np.array(
            [
                np.nanmean(e) if np.any(np.isfinite(e := _force_error_pct(v))) else np.nan
                for v in pts.values()
            ]
        )
        if pts
        else np.zeros(0)
    )
    fe = np.isfinite(err)
    # a scale the points fill (at least +-0.1 %), zero in the middle
    lim = max(0.1, 1.1 * float(np.nanmax(np.abs(err)))) if np.any(fe) else 1.0
    sc2 = a2.scatter(
        xs[fe],
        ys[fe],
        c=err[fe],
        cmap="coolwarm",
        vmin=-lim,
        vmax=lim,
        s=70,
        edgecolors="k",
        zorder=3,
    )
    if np.any(~fe):
        a2.scatter(xs[~fe], ys[~fe], marker="x", c="k", s=50, zorder=3)
    if len(pts) <= 60:
        for x, y, e in zip(xs[fe], ys[fe], err[fe], strict=True):
            a2.annotate(
                f"{e:+.2f} %", (x, y), textcoords="offset points", xytext=(6, 5), fontsize=7
            )
    fig.colorbar(
        sc2, ax=a2, label=r"force error $(f_{ss} - f_E^d)/f_E^d$ (%), mean per point", shrink=0.85
    )
    a2.set_title("steady-state contact force error (x: no steady state: did not run or hold)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_settle(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), constrained_layout=True)
    by = {
        st: _num([r for r in rows if r["status"] == st], "settle_time_s") for st in ("ok", "failed")
    }
    vals = [v[np.isfinite(v)] for v in by.values()]
    allv = np.concatenate(vals) if vals else np.zeros(0)
    never = sum(int(np.sum(~np.isfinite(v))) for v in by.values())
    if allv.size:
        bins = np.linspace(0.0, max(float(allv.max()) * 1.05, BOUNDS["sim"]["settle_s"] * 1.1), 30)
        ax.hist(
            vals,
            bins=bins.tolist(),
            stacked=True,
            color=["#4caf50", "#e53935"],
            label=["ok", "failed"],
            edgecolor="k",
            lw=0.4,
        )
    ax.axvline(BOUNDS["sim"]["settle_s"], color="k", ls="--", lw=1, label="sim bound (3 s)")
    ax.set_xlabel("settle time to the +-5 % band (s)")
    ax.set_ylabel("runs")
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"settle times of {int(allv.size)} runs ({never} ran but never settled)")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_observer(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), constrained_layout=True)
    f = _num(rows, "force_desired_n")
    for key, label, m in (
        ("observer_rms_n", "Kalman, RMS over contact", "o"),
        ("observer_hybrid_rms_n", "hybrid, RMS over contact", "s"),
    ):
        v = _num(rows, key)
        ok = np.isfinite(v) & np.isfinite(f)
        if np.any(ok):
            ax.scatter(f[ok], v[ok], marker=m, label=label, alpha=0.75, edgecolors="k", lw=0.4)
    ss = np.abs(_num(rows, "force_est_ss_n") - _num(rows, "force_true_ss_n"))
    ok = np.isfinite(ss) & np.isfinite(f)
    if np.any(ok):
        ax.scatter(
            f[ok],
            ss[ok],
            marker="^",
            label="Kalman, |steady-state error|",
            alpha=0.75,
            edgecolors="k",
            lw=0.4,
        )
    ax.set_xlabel(r"desired force $f_E^d$ (N)")
    ax.set_ylabel("observer error against the true contact force (N)")
    ax.set_ylim(bottom=0)
    ax.set_title("wrench observer error against force")
    ax.grid(True, alpha=0.4)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no run reached contact", ha="center", transform=ax.transAxes)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _stats_line(name: str, v: np.ndarray) -> str:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return f"| {name} | 0 | | | | | | |"
    q = np.percentile(v, [50, 95])
    cells = (v.mean(), v.std(ddof=1) if v.size > 1 else 0.0, v.min(), q[0], q[1], v.max())
    return f"| {name} | {v.size} | " + " | ".join(f"{c:.4g}" for c in cells) + " |"


def markdown(rows: Sequence[dict[str, Any]], meta: dict[str, Any], figures: Sequence[str]) -> str:
    counts = Counter(r["status"] for r in rows)
    n = len(rows)
    lines = [
        "# Sweep report",
        "",
        f"{n} runs of `{json.loads(json.dumps(meta.get('base', {}))).get('name', '?')}`"
        f" ({meta.get('repeats', 1)} repeat(s)): "
        + ", ".join(f"{counts.get(s, 0)} {s}" for s in ("ok", "failed", "error"))
        + (f"; success {100.0 * counts.get('ok', 0) / n:.1f} %" if n else ""),
        "",
        "Statistics over the runs that have the quantity (std: sample standard deviation):",
        "",
        "| quantity | n | mean | std | min | median | p95 | max |",
        "|---|---|---|---|---|---|---|---|",
        _stats_line("force error (%)", _force_error_pct(rows)),
        _stats_line(
            "force error (N)", _num(rows, "force_true_ss_n") - _num(rows, "force_desired_n")
        ),
    ]
    with np.errstate(invalid="ignore", divide="ignore"):
        thr = (
            100.0
            * (_num(rows, "thrust_ss_n") - _num(rows, "thrust_desired_n"))
            / _num(rows, "thrust_desired_n")
        )
    lines.append(_stats_line("thrust error (%)", thr))
    for key in (
        "settle_time_s",
        "observer_rms_n",
        "observer_hybrid_rms_n",
        "slide_m",
        "first_contact_s",
        "sim_time_s",
        "wall_s",
    ):
        lines.append(_stats_line(key, _num(rows, key)))
    for key in meta.get("axes", {}):
        lines += [
            "",
            f"Success by `{key}`:",
            "",
            "| value | runs | ok | failed | error | success (%) |",
            "|---|---|---|---|---|---|",
        ]
        by: dict[Any, Counter[str]] = {}
        for r in rows:
            by.setdefault(r.get(key), Counter())[r["status"]] += 1
        for value in sorted(
            by, key=lambda v: (v is None, v if not isinstance(v, str) else 0, str(v))
        ):
            c = by[value]
            tot = sum(c.values())
            lines.append(
                f"| {value} | {tot} | {c['ok']} | {c['failed']} | {c['error']} | {100.0 * c['ok'] / tot:.1f} |"
            )
    # grouped by their words, the numbers apart (one line per kind, an example of it)
    kinds: Counter[str] = Counter()
    example: dict[str, dict[str, Any]] = {}
    for r in rows:
        if r["status"] != "ok":
            text = str(r.get("error") or "")
            kind = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", text)[:200]
            kinds[kind] += 1
            example.setdefault(kind, r)
    if kinds:
        lines += ["", "Why runs failed or did not run (most frequent first, one example each):"]
        lines += ["", "| runs | status | example |", "|---|---|---|"]
        for kind, k in kinds.most_common(12):
            ex = example[kind]
            text = str(ex.get("error") or "")[:240].replace("|", "/")
            lines.append(f"| {k} | {ex['status']} | {text} |")
    lines += ["", *[f"![{f}]({f})" for f in figures], ""]
    return "\n".join(lines)


def report(dir_: str | Path, out: str | Path | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    d = Path(dir_)
    o = Path(out) if out is not None else d
    o.mkdir(parents=True, exist_ok=True)
    rows, meta = load(d)
    s = scenario_from_dict(meta["base"]) if meta.get("base") else Scenario()
    paths = [o / "feasibility_map.png", o / "settle_times.png", o / "observer_error.png"]
    draw_maps(rows, s, paths[0])
    draw_settle(rows, paths[1])
    draw_observer(rows, paths[2])
    md = o / "report.md"
    md.write_text(markdown(rows, meta, [p.name for p in paths]))
    return [*paths, md]


def report_from_args(args: Any) -> int:
    import sys

    try:
        paths = report(args.dir, args.out)
    except ReportError as exc:
        print(f"udt-sitl sweep-report: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(f"udt-sitl sweep-report: wrote {p}")
    return 0


__all__ = ["REGIONS", "draw_maps", "markdown", "region_grid", "report"]
