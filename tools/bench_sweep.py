#!/usr/bin/env python3
"""Sweep throughput (issue 15, item 5): N case-3-like runs (case 3 with a 3 s hold: the mission
completes in about 25 s of sim time) on the local pool and on a Dask cluster of this machine
(distributed.LocalCluster: one single-threaded worker process per CPU), runs/min of each and
the projection to 1000 runs.

    .venv/bin/python tools/bench_sweep.py [--runs 8] [--workers N] [--only local|dask] [--json]

Each run is what ``udt-sitl sweep`` runs (sweep.run_one: the in-process stack in the
worker, exact lockstep, no recording). The clock is the whole sweep's, pool start-up included.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from udt_sitl.harness import sweep as sw

SPEC = """\
base = "case3"
[set]
"mission.hold_s" = 3.0
[axes]
"run.seed" = {{ start = 1, stop = {n}, step = 1 }}
"""


def bench(name: str, n: int, opts: sw.SweepOptions) -> dict[str, Any]:
    spec = sw.parse_spec(SPEC.format(n=n))
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as d:
        t0 = time.monotonic()
        res = sw.sweep(spec, Path(d) / name, opts)
        wall = time.monotonic() - t0
        import pyarrow.parquet as pq

        assert res.path is not None
        rows = pq.read_table(res.path).to_pylist()
    sim = [r["sim_time_s"] for r in rows if r.get("sim_time_s") is not None]
    per_min = 60.0 * n / wall
    return {
        "executor": name,
        "runs": n,
        "ok": res.counts["ok"],
        "failed": res.counts["failed"],
        "error": res.counts["error"],
        "wall_s": round(wall, 1),
        "sim_s_per_run": round(sum(sim) / len(sim), 2) if sim else None,
        "runs_per_min": round(per_min, 2),
        "minutes_for_1000": round(1000.0 / per_min, 1),
    }


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--workers", type=int, default=sw.cpu_count())
    p.add_argument("--only", choices=("local", "dask"))
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    out = []
    if a.only in (None, "local"):
        out.append(bench("local", a.runs, sw.SweepOptions(workers=a.workers)))
    if a.only in (None, "dask"):
        from distributed import LocalCluster

        with LocalCluster(
            n_workers=a.workers, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster:
            out.append(bench("dask", a.runs, sw.SweepOptions(scheduler=cluster.scheduler_address)))
    for r in out:
        if a.json:
            print(json.dumps(r))
        else:
            print(
                f"{r['executor']:>5}: {r['runs']} runs ({r['ok']} ok, {r['failed']} failed, "
                f"{r['error']} error, {r['sim_s_per_run']} s of sim each) in {r['wall_s']} s on "
                f"{a.workers} workers: {r['runs_per_min']} runs/min, 1000 runs in "
                f"{r['minutes_for_1000']} min"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
