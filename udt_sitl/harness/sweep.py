"""``udt-sitl sweep SPEC.toml --out DIR``: many runs of one scenario, one Parquet row each (issue 15).

The spec (README "Sweeps")::

    base = "case3"                 # a named scenario, or a scenario file relative to the spec
    repeats = 1                    # each point of the cross product this many times
    [set]                          # optional: fixed values for every run (scenario keys)
    "mission.hold_s" = 4.0
    [axes]                         # scenario keys; the cross product is swept
    "surface.beta_deg" = [-30.0, -60.0, -90.0]                       # a list
    "mission.force_n" = { start = 1.0, stop = 3.0, num = 5 }         # a range, both ends in
    "physics.friction" = { start = 0.5, stop = 1.0, step = 0.25 }    # a range by step
    "sensors.imu_scale" = { random = "uniform", low = 0.9, high = 1.1, n = 4, seed = 7 }
    "run.seed" = [1, 2]

``"mission.force_n"`` and ``"mission.roll_deg"`` replace the base's roll or force as
``--force-n`` / ``--roll-deg`` do, ``"surface.beta_deg"`` is ``--beta-deg`` (the roll keeps
its magnitude in beta's sign), ``"run.seed"`` the seed (launcher.apply_overrides). Every
other key is set as it is (``Scenario.override``).

Every run goes through ``run_one`` (the one place that calls the launcher's ``run``); the
executor is a process pool of this machine (``LocalExecutor``) or an existing Dask cluster
(``DaskExecutor``, ``--scheduler tcp://HOST:PORT``), nothing else differs. Each finished run
is one small Parquet file in ``DIR/rows/``; ``DIR/results.parquet`` is their merge, made at
the end (and on an interrupt, and again on resume). ``DIR/sweep.json`` holds the spec's hash:
the same command on the same DIR resumes, a different spec is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import re
import shutil
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from firmware_interface.scenario import (
    Scenario,
    ScenarioError,
    _check_value,
    load_scenario,
    named_scenarios,
    to_dict,
)

SPEC_KEYS = ("base", "repeats", "axes", "set")
RANGE_KEYS = ("start", "stop", "num", "step")
#: random draws: kind -> its parameters (besides n and seed, which every kind needs)
RANDOM_KINDS: dict[str, tuple[str, ...]] = {
    "uniform": ("low", "high"),  # [low, high)
    "normal": ("mean", "std"),
    "integers": ("low", "high"),  # both ends included
    "choice": ("values",),  # n draws from the list, with replacement
}
MAX_RUNS = 1_000_000
MAX_AXIS_VALUES = 100_000
#: the keys that go through launcher.apply_overrides (as the ``udt-sitl run`` flags do)
FLAG_KEYS = {
    "surface.beta_deg": "beta_deg",
    "mission.roll_deg": "roll_deg",
    "mission.force_n": "force_n",
    "run.duration_s": "duration_s",
    "run.seed": "seed",
    "companion.observer.kind": "observer",
}
#: columns of the Parquet that carry wall time (and so differ between two runs of one seed)
WALL_COLUMNS = ("wall_time_s", "rtf", "rtf_running", "wall_startup_s", "wall_s")
STATUSES = ("ok", "failed", "error")
#: wall time the executor gives a run past its --run-timeout before it abandons it: the
#: launcher stops the programs itself at the timeout (their SIGTERM grace, the summary), and a
#: fresh worker process imports the stack first
EXECUTOR_GRACE_S = 60.0


class SpecError(ValueError):
    """A sweep spec that cannot be swept: one line naming the key (and its valid range)."""


# ---- the spec -------------------------------------------------------------------------------


def _leaf_field(key: str) -> dataclasses.Field[Any]:
    """The scenario field a dotted key names (SpecError naming the key and its section's keys)."""
    obj: Any = Scenario()
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(obj)}
        where = ".".join(parts[:i]) or "the scenario"
        if part not in fields:
            raise SpecError(f'axes."{key}": not a scenario key ({where} has {", ".join(fields)})')
        value = getattr(obj, part)
        if i < len(parts) - 1:
            if not dataclasses.is_dataclass(value):
                raise SpecError(
                    f'axes."{key}": {".".join(parts[: i + 1])} is a value, not a section'
                )
            obj = value
        elif dataclasses.is_dataclass(value):
            raise SpecError(
                f'axes."{key}": a section, not a value (it has {", ".join(f.name for f in dataclasses.fields(value))})'
            )
    return fields[parts[-1]]


def _number(where: str, name: str, v: Any, *, integer: bool = False) -> Any:
    ok = isinstance(v, int) if integer else isinstance(v, int | float)
    if isinstance(v, bool) or not ok or (isinstance(v, float) and not math.isfinite(v)):
        raise SpecError(
            f"{where}: {name} = {v!r} must be {'an integer' if integer else 'a finite number'}"
        )
    return v


def expand_axis(key: str, spec: Any) -> list[Any]:
    """The values of one axis (a list, a range table or a random table), unchecked."""
    where = f'axes."{key}"'
    if isinstance(spec, list):
        if not spec:
            raise SpecError(f"{where}: an empty list")
        return list(spec)
    if not isinstance(spec, dict):
        raise SpecError(
            f"{where}: expected a list, a range {{ start, stop, num | step }} or random draws "
            f"{{ random = {' | '.join(RANDOM_KINDS)}, n, seed, ... }}, got {spec!r}"
        )
    if "random" in spec:
        return _draws(where, spec)
    unknown = sorted(set(spec) - set(RANGE_KEYS))
    if unknown:
        raise SpecError(
            f"{where}: unknown range key {unknown[0]!r}; a range has {', '.join(RANGE_KEYS)} (or random = ...)"
        )
    for k in ("start", "stop"):
        if k not in spec:
            raise SpecError(f"{where}: a range needs start and stop")
        _number(where, k, spec[k])
    if ("num" in spec) == ("step" in spec):
        raise SpecError(f"{where}: a range needs exactly one of num and step")
    start, stop = spec["start"], spec["stop"]
    if "num" in spec:
        num = _number(where, "num", spec["num"], integer=True)
        if not 1 <= num <= MAX_AXIS_VALUES:
            raise SpecError(f"{where}: num = {num} outside [1, {MAX_AXIS_VALUES}]")
        if num == 1:
            if start != stop:
                raise SpecError(f"{where}: num = 1 needs start = stop")
            return [start]
        vals = np.linspace(float(start), float(stop), num)
        return [float(v) for v in vals]
    step = _number(where, "step", spec["step"])
    if step == 0 or (stop - start) * step < 0:
        raise SpecError(
            f"{where}: step = {step!r} does not go from start = {start!r} to stop = {stop!r}"
        )
    n = math.floor((stop - start) / step + 1e-9) + 1
    if n > MAX_AXIS_VALUES:
        raise SpecError(f"{where}: {n} values, more than {MAX_AXIS_VALUES}")
    if all(isinstance(spec[k], int) for k in ("start", "stop", "step")):
        return [start + i * step for i in range(n)]
    # start + i * step rounded to 12 significant digits: 0.1 steps give 0.3, not 0.30000000000000004
    return [float(f"{start + i * step:.12g}") for i in range(n)]


def _draws(where: str, spec: dict[str, Any]) -> list[Any]:
    kind = spec["random"]
    if kind not in RANDOM_KINDS:
        raise SpecError(f"{where}: random = {kind!r}: expected one of {', '.join(RANDOM_KINDS)}")
    need = (*RANDOM_KINDS[kind], "n", "seed")
    unknown = sorted(set(spec) - {"random", *need})
    if unknown:
        raise SpecError(
            f"{where}: unknown key {unknown[0]!r} for random = {kind!r} (it takes {', '.join(need)})"
        )
    for k in need:
        if k not in spec:
            raise SpecError(f"{where}: random = {kind!r} needs {k} (it takes {', '.join(need)})")
    n = _number(where, "n", spec["n"], integer=True)
    if not 1 <= n <= MAX_AXIS_VALUES:
        raise SpecError(f"{where}: n = {n} outside [1, {MAX_AXIS_VALUES}]")
    seed = _number(where, "seed", spec["seed"], integer=True)
    if seed < 0:
        raise SpecError(f"{where}: seed = {seed} must be >= 0")
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        lo, hi = _number(where, "low", spec["low"]), _number(where, "high", spec["high"])
        if not lo < hi:
            raise SpecError(f"{where}: low = {lo!r} must be below high = {hi!r}")
        return [float(v) for v in rng.uniform(lo, hi, n)]
    if kind == "normal":
        mu, sd = _number(where, "mean", spec["mean"]), _number(where, "std", spec["std"])
        if not sd > 0:
            raise SpecError(f"{where}: std = {sd!r} must be above 0")
        return [float(v) for v in rng.normal(mu, sd, n)]
    if kind == "integers":
        lo = _number(where, "low", spec["low"], integer=True)
        hi = _number(where, "high", spec["high"], integer=True)
        if not lo <= hi:
            raise SpecError(f"{where}: low = {lo} must not be above high = {hi}")
        return [int(v) for v in rng.integers(lo, hi, n, endpoint=True)]
    values = spec["values"]
    if not isinstance(values, list) or not values:
        raise SpecError(f"{where}: values must be a non-empty list")
    return [values[int(i)] for i in rng.integers(0, len(values), n)]


def check_axis_value(key: str, value: Any) -> Any:
    """One axis value through the scenario's own check (type and valid range); the value as
    the scenario keeps it (an integer given for a float key becomes a float)."""
    f = _leaf_field(key)
    try:
        return _check_value(key, value, f)
    except ScenarioError as exc:
        raise SpecError(f'axes."{key}": {exc}') from None


@dataclass(frozen=True)
class Spec:
    base: Scenario
    base_name: str  # as the spec gives it
    repeats: int
    axes: dict[str, list[Any]]  # checked values, in the spec's order
    fixed: dict[str, Any]  # the [set] table

    def runs(self) -> int:
        return math.prod(len(v) for v in self.axes.values()) * self.repeats

    def digest(self) -> str:
        """What identifies the sweep (for resuming): the resolved base and the expanded axes."""
        doc = {
            "base": to_dict(self.base),
            "repeats": self.repeats,
            "axes": self.axes,
            "set": self.fixed,
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _load_base(base: Any, folder: Path) -> Scenario:
    if not isinstance(base, str) or not base:
        raise SpecError(
            f"base = {base!r}: expected a scenario name ({', '.join(named_scenarios())}) or a scenario file"
        )
    try:
        if base in named_scenarios():
            res = resources.files("firmware_interface") / "scenarios" / f"{base}.toml"
            with resources.as_file(res) as p:
                return load_scenario(p)
        path = Path(base) if Path(base).is_absolute() else folder / base
        if not path.is_file():
            raise SpecError(
                f"base = {base!r}: no such named scenario ({', '.join(named_scenarios())}) nor file {path}"
            )
        return load_scenario(path)
    except ScenarioError as exc:
        raise SpecError(f"base = {base!r}: {exc}") from None


def parse_spec(text: str, folder: Path = Path(".")) -> Spec:
    """A spec from its TOML text (``folder``: where a base file is looked for)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"not valid TOML: {exc}") from None
    unknown = [k for k in doc if k not in SPEC_KEYS]
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown spec key; a spec has {', '.join(SPEC_KEYS)}")
    if "base" not in doc:
        raise SpecError('base: missing (a scenario name such as "case3" or a scenario file)')
    base = _load_base(doc["base"], folder)
    repeats = doc.get("repeats", 1)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or not 1 <= repeats <= 10_000:
        raise SpecError(f"repeats = {repeats!r}: expected an integer in [1, 10000]")
    raw_axes = doc.get("axes", {})
    if not isinstance(raw_axes, dict):
        raise SpecError("axes: expected a table of scenario keys")
    fixed_raw = doc.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise SpecError("set: expected a table of scenario keys")
    fixed: dict[str, Any] = {}
    for key, value in _dotted(fixed_raw):
        try:
            fixed[key] = _check_value(key, value, _leaf_field(key))
        except SpecError as exc:
            raise SpecError(str(exc).replace("axes.", "set.", 1)) from None
        except ScenarioError as exc:
            raise SpecError(f'set."{key}": {exc}') from None
    axes: dict[str, list[Any]] = {}
    for key, value in _dotted(raw_axes):
        if key in fixed:
            raise SpecError(f'axes."{key}": also in [set]; give it in one of them')
        vals = [check_axis_value(key, v) for v in expand_axis(key, value)]
        axes[key] = vals
    both = {"mission.roll_deg", "mission.force_n"}
    if both <= set(axes) | set(fixed):
        raise SpecError(
            'axes."mission.force_n": give mission.force_n or mission.roll_deg, not both (each replaces the other)'
        )
    spec = Spec(base, doc["base"], repeats, axes, fixed)
    if spec.runs() > MAX_RUNS:
        raise SpecError(f"axes: {spec.runs()} runs, more than {MAX_RUNS}")
    return spec


def _dotted(table: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    """("surface.beta_deg", v) pairs of a table written with quoted dotted keys or as nested
    tables ([axes.surface] beta_deg = [...]): a table that is not a range or a random draw
    is a section."""
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not (set(v) & {"random", "start", "stop"}):
            yield from _dotted(v, key + ".")
        else:
            yield key, v


def load_spec(path: str | Path) -> Spec:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"{p}: no such spec file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{p}: cannot be read ({exc})") from None
    return parse_spec(text, p.resolve().parent)


# ---- the runs -------------------------------------------------------------------------------


def apply_point(base: Scenario, point: Mapping[str, Any]) -> Scenario:
    """The scenario of one point: the flag keys as ``udt-sitl run``'s flags, the rest as set."""
    from udt_sitl.harness.launcher import apply_overrides

    flags = {FLAG_KEYS[k]: v for k, v in point.items() if k in FLAG_KEYS}
    rest = {k: v for k, v in point.items() if k not in FLAG_KEYS}
    s = base.override(rest) if rest else base
    return apply_overrides(s, **flags)


def repeat_seed(seed: int, repeat: int) -> int:
    """Repeat 0 keeps the seed; repeat r > 0 runs with a seed drawn from (seed, r)."""
    if repeat == 0:
        return seed
    return int(np.random.SeedSequence([seed, repeat]).generate_state(1)[0]) % (2**31 - 1)


@dataclass(frozen=True)
class Job:
    index: int
    repeat: int
    point: dict[str, Any]  # axis key -> value
    seed: int
    scenario: Scenario | None  # None: it could not be made (error)
    error: str  # why it cannot run ("" when it can)
    inputs_hash: str

    @property
    def row_name(self) -> str:
        return f"{self.index:06d}-{self.inputs_hash[:12]}.parquet"


def plan(spec: Spec) -> list[Job]:
    """Every run of the spec in order (the last axis fastest, then the repeats): its scenario
    made and checked as ``run`` would before flight (pose, mission plan); a run that cannot be
    made is a Job with its error."""
    from udt_sitl.companion.mission import MissionPlanError, plan_mission
    from udt_sitl.companion.model import ModelError
    from udt_sitl.harness.summary import desired_pose

    keys = list(spec.axes)
    grids = (
        np.meshgrid(*[np.arange(len(spec.axes[k])) for k in keys], indexing="ij") if keys else []
    )
    idx = np.stack([g.ravel() for g in grids], axis=1) if keys else np.zeros((1, 0), dtype=int)
    jobs: list[Job] = []
    for row in idx:
        point = {k: spec.axes[k][int(i)] for k, i in zip(keys, row, strict=True)}
        for r in range(spec.repeats):
            s: Scenario | None = None
            err = ""
            try:
                s = apply_point(spec.base, {**spec.fixed, **point})
                seed = repeat_seed(s.run.seed, r)
                if seed != s.run.seed:
                    s = s.override({"run.seed": seed})
                desired_pose(s)  # as run() checks before flight
                plan_mission(s)
            except (ScenarioError, ModelError, MissionPlanError) as exc:
                err = f"{type(exc).__name__}: {exc}"
                seed = repeat_seed(
                    int(point.get("run.seed", spec.fixed.get("run.seed", spec.base.run.seed))), r
                )
            doc = {
                "point": point,
                "repeat": r,
                "scenario": to_dict(s) if s is not None else None,
                "error": err,
            }
            h = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
            jobs.append(Job(len(jobs), r, point, seed, s, err, h))
    return jobs


def default_timeout_s(s: Scenario, autopilot: str = "sim") -> float:
    """--run-timeout's default: the run's sim-time limit at half real time, plus two minutes
    of start-up and shut-down (two runs share each CPU of a loaded 2-CPU machine)."""
    return 120.0 + 2.0 * s.run.duration_for(autopilot)


def run_one(
    scenario: Scenario,
    timeout_s: float,
    keep_dir: str | None = None,
    record: bool = False,
    autopilot: str = "sim",
    speed: float | None = None,
) -> dict[str, Any]:
    """One run of a sweep, wherever the executor runs it: the summary (strict JSON values)
    or the error text, and the wall time. The one call of the launcher's ``run``."""
    from udt_sitl.harness.launcher import RunOptions, run
    from udt_sitl.harness.summary import json_safe

    t0 = time.monotonic()
    folder = Path(keep_dir) if keep_dir else Path(tempfile.mkdtemp(prefix="udt-sweep-"))
    try:
        if autopilot == "sim":
            # the three programs in this worker, in the exact lockstep: deterministic (same
            # seed, same numbers) and without three processes' start-up per run
            opts = RunOptions(
                record=record, in_process=True, progress=None, wall_timeout_s=timeout_s
            )
        else:
            # a real SITL build: its own processes, on the lowest free instance (each parallel
            # run claims its own: udt_sitl.harness.sitl.claim_instance); ArduPilot is paced at
            # --speed (it has no lockstep), PX4 runs in its lockstep unless --speed paces it
            paced = autopilot == "ardupilot" or speed is not None
            opts = RunOptions(
                autopilot=autopilot,
                record=record,
                realtime=paced,
                speed=speed if speed is not None else 1.0,
                progress=None,
                wall_timeout_s=timeout_s,
            )
        res = run(scenario, folder, opts)
        return {"summary": json_safe(res.summary), "error": "", "wall_s": time.monotonic() - t0}
    except Exception as exc:
        return {
            "summary": None,
            "error": f"{type(exc).__name__}: {exc}",
            "wall_s": time.monotonic() - t0,
        }
    finally:
        if not keep_dir:
            shutil.rmtree(folder, ignore_errors=True)


def _cell(v: Any) -> Any:
    """A summary value as a Parquet cell: dicts and lists JSON-encoded, NaN / inf as null."""
    if isinstance(v, dict | list | tuple):
        return json.dumps(v, sort_keys=True)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def planned_pose(s: Scenario) -> dict[str, Any]:
    """beta, phi_d and f_E^d a run that did not run asked for (the summary's key names), as far
    as the model gives them: an infeasible request still has its place on the beta x phi map."""
    from udt_sitl.companion import model

    out: dict[str, Any] = {"beta_deg": s.surface.beta_deg}
    g_t = s.mass_total_kg * s.world.gravity_m_s2
    beta = math.radians(s.surface.beta_deg)
    if s.mission.roll_deg is not None:
        out["roll_deg_desired"] = s.mission.roll_deg
        with contextlib.suppress(model.ModelError):
            out["force_desired_n"] = float(
                model.forward(beta, math.radians(s.mission.roll_deg), g_t)[0]
            )
    elif s.mission.force_n is not None:
        out["force_desired_n"] = s.mission.force_n
        if abs(beta) > 1e-12:  # phi0 from the closed-form inverse, even where it is refused
            b0 = abs(beta)
            p0 = math.atan2(
                s.mission.force_n * math.sin(b0), g_t + s.mission.force_n * math.cos(b0)
            )
            out["roll_deg_desired"] = math.copysign(math.degrees(p0), beta)
    return out


def build_row(job: Job, outcome: Mapping[str, Any] | None) -> dict[str, Any]:
    """The Parquet row of one run: its axis values, repeat, index, seed, status and error,
    every summary key (dicts and lists JSON-encoded) and the sweep's wall time of the run."""
    row: dict[str, Any] = dict(job.point)
    row.update(repeat=job.repeat, run_index=job.index, seed=job.seed)
    summary = None if outcome is None else outcome.get("summary")
    error = job.error if outcome is None else str(outcome.get("error") or "")
    if summary is not None:
        status = "ok" if summary.get("mission_ok") else "failed"
        if status == "failed" and not error:
            error = "; ".join(summary.get("why_not_ok") or []) or "mission_ok false"
    else:
        status = "error"
        error = error or "no result"
    row.update(status=status, error=error)
    if summary is None and job.scenario is not None:
        summary = planned_pose(job.scenario)  # where the run would have been, for the maps
    for k, v in (summary or {}).items():
        if k not in row:
            row[k] = _cell(v)
    row["wall_s"] = None if outcome is None else outcome.get("wall_s")
    row["inputs_hash"] = job.inputs_hash
    return row


# ---- rows on disk ---------------------------------------------------------------------------

FIRST_COLUMNS = ("repeat", "run_index", "seed", "status", "error")


def write_row(rows_dir: Path, job: Job, row: Mapping[str, Any]) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows_dir.mkdir(parents=True, exist_ok=True)
    path = rows_dir / job.row_name
    tmp = path.with_suffix(".tmp")
    pq.write_table(pa.Table.from_pylist([dict(row)]), tmp)
    os.replace(tmp, path)  # a row file is whole or absent, whenever the sweep is killed
    return path


def finished(rows_dir: Path, jobs: list[Job], retry_errors: bool = False) -> set[int]:
    """The indexes of the jobs whose row file is there (same index, same inputs)."""
    names = {p.name for p in rows_dir.glob("*.parquet")} if rows_dir.is_dir() else set()
    done = {j.index for j in jobs if j.row_name in names}
    if retry_errors and done:
        import pyarrow.parquet as pq

        for j in jobs:
            if j.index in done:
                st = pq.read_table(rows_dir / j.row_name, columns=["status"]).column(0)[0].as_py()
                if st == "error":
                    done.discard(j.index)
    return done


def merge(out: Path, jobs: list[Job], axis_keys: Iterable[str]) -> Path | None:
    """DIR/results.parquet from the row files of ``jobs`` (by run_index); None when none."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows_dir = out / "rows"
    tables = [
        pq.read_table(rows_dir / j.row_name) for j in jobs if (rows_dir / j.row_name).is_file()
    ]
    if not tables:
        return None
    t = pa.concat_tables(tables, promote_options="permissive")
    t = t.sort_by("run_index")
    first = [c for c in (*axis_keys, *FIRST_COLUMNS) if c in t.column_names]
    t = t.select(first + [c for c in t.column_names if c not in first])
    path = out / "results.parquet"
    tmp = path.with_suffix(".tmp")
    pq.write_table(t, tmp)
    os.replace(tmp, path)
    return path


# ---- executors ------------------------------------------------------------------------------

#: (key, "ok" or "exc", the function's value or the exception's text)
Done = tuple[int, str, Any]


class Executor(Protocol):
    def slots(self) -> int: ...
    def submit(self, key: int, fn: Callable[..., Any], *args: Any) -> None: ...
    def wait(self, timeout_s: float) -> list[Done]: ...
    def abandon(self, key: int) -> None: ...
    def close(self) -> None: ...


def _worker_loop(conn: multiprocessing.connection.Connection) -> None:
    while True:
        try:
            msg = conn.recv()
        except (EOFError, KeyboardInterrupt):
            return
        if msg is None:
            return
        key, fn, args = msg
        try:
            out: Done = (key, "ok", fn(*args))
        except BaseException as exc:
            out = (key, "exc", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            return


class LocalExecutor:
    """A pool of worker processes of this machine, one run at a time each; a hung run's
    worker is killed and replaced (concurrent.futures cannot stop one task)."""

    def __init__(self, workers: int) -> None:
        self.ctx = multiprocessing.get_context("spawn")
        self.n = max(1, workers)
        self.idle: list[tuple[Any, multiprocessing.connection.Connection]] = []
        self.busy: dict[int, tuple[Any, multiprocessing.connection.Connection]] = {}
        for _ in range(self.n):
            self.idle.append(self._start())

    def _start(self) -> tuple[Any, multiprocessing.connection.Connection]:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_loop, args=(child,), name="udt-sweep-worker")
        proc.start()
        child.close()
        return proc, parent

    def slots(self) -> int:
        return self.n

    def submit(self, key: int, fn: Callable[..., Any], *args: Any) -> None:
        proc, conn = self.idle.pop()
        conn.send((key, fn, args))
        self.busy[key] = (proc, conn)

    def wait(self, timeout_s: float) -> list[Done]:
        if not self.busy:
            return []
        by_conn = {conn: key for key, (_, conn) in self.busy.items()}
        out: list[Done] = []
        for ready in multiprocessing.connection.wait(list(by_conn), timeout_s):
            key = by_conn[ready]  # type: ignore[index]
            proc, conn = self.busy.pop(key)
            try:
                out.append(conn.recv())
                self.idle.append((proc, conn))
            except (EOFError, OSError):
                proc.join(5.0)
                out.append((key, "exc", f"the worker process died (exit code {proc.exitcode})"))
                self.idle.append(self._start())
        return out

    def abandon(self, key: int) -> None:
        proc, conn = self.busy.pop(key)
        proc.kill()
        proc.join(5.0)
        conn.close()
        self.idle.append(self._start())

    def close(self) -> None:
        for _proc, conn in self.idle:
            with contextlib.suppress(OSError):
                conn.send(None)
            conn.close()
        for proc, conn in self.busy.values():
            proc.kill()
            conn.close()
        for proc, _ in [*self.idle, *self.busy.values()]:
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        self.idle, self.busy = [], {}


class DaskExecutor:
    """The same runs on an existing Dask distributed cluster (``distributed.Client``): as many
    runs at once as the cluster has worker threads."""

    def __init__(self, address: str) -> None:
        from distributed import Client

        self.client = Client(address, timeout="30s")
        self.futures: dict[Any, int] = {}

    def slots(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def submit(self, key: int, fn: Callable[..., Any], *args: Any) -> None:
        fut = self.client.submit(fn, *args, pure=False, retries=0)
        self.futures[fut] = key

    def wait(self, timeout_s: float) -> list[Done]:
        from distributed import wait as dwait

        if not self.futures:
            return []
        with contextlib.suppress(TimeoutError):
            dwait(list(self.futures), timeout=timeout_s, return_when="FIRST_COMPLETED")
        out: list[Done] = []
        for fut in [f for f in self.futures if f.done()]:
            key = self.futures.pop(fut)
            if fut.status == "finished":
                out.append((key, "ok", fut.result()))
            else:
                exc = fut.exception()
                out.append((key, "exc", f"{type(exc).__name__}: {exc} (dask {fut.status})"))
        return out

    def abandon(self, key: int) -> None:
        for fut, k in list(self.futures.items()):
            if k == key:
                self.futures.pop(fut)
                self.client.cancel(fut)  # a running task finishes in its thread, unread

    def close(self) -> None:
        if self.futures:
            self.client.cancel(list(self.futures))
        self.client.close()


# ---- the sweep ------------------------------------------------------------------------------


@dataclass
class SweepOptions:
    workers: int | None = None  # local pool size (None: the CPUs this process may use)
    scheduler: str | None = None  # tcp://HOST:PORT of a Dask scheduler
    run_timeout_s: float | None = None  # None: default_timeout_s of each run's scenario
    keep_runs: bool = False  # per-run folders in DIR/runs/
    record: bool = False  # a Rerun recording in each kept folder
    retry_errors: bool = False  # on resume, redo the runs whose row is an error
    autopilot: str = "sim"  # or px4 / ardupilot: the real SITL builds (PX4_SITL_BIN, ...)
    speed: float | None = None  # real-time factor of a paced real-firmware run
    progress: Callable[[str], None] | None = None
    #: what runs one job (a module-level function, so that worker processes and Dask workers
    #: import it by name): run_one; tests give stand-ins
    runner: Callable[..., dict[str, Any]] | None = None


@dataclass
class SweepResult:
    path: Path | None  # results.parquet (None when no row)
    total: int
    ran: int  # runs this call ran
    skipped: int  # runs a previous call had finished
    counts: dict[str, int]


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _claim_dir(out: Path, spec: Spec, spec_text: str, firmware: str = "sim") -> None:
    meta = out / "sweep.json"
    # a sweep on real firmware is another sweep than the same spec on udt-autopilot
    digest = spec.digest() if firmware == "sim" else f"{spec.digest()}+{firmware}"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text()).get("spec_hash")
        except (OSError, ValueError):
            old = None
        if old != digest:
            raise SpecError(
                f"{out} holds a sweep of a different spec (spec hash {str(old)[:12]}, this one "
                f"{digest[:12]}): give another --out"
            )
        return
    if out.is_dir() and any(out.iterdir()):
        raise SpecError(f"{out} is not empty and holds no sweep: give another --out")
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "spec_hash": digest,
        "autopilot": firmware,
        "spec": spec_text,
        "base": to_dict(spec.base),
        "axes": spec.axes,
        "set": spec.fixed,
        "repeats": spec.repeats,
        "runs": spec.runs(),
    }
    meta.write_text(json.dumps(doc, indent=2) + "\n")


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return (
        f"{int(s // 3600)}h{int(s % 3600 // 60):02d}m"
        if s >= 3600
        else f"{int(s // 60)}m{int(s % 60):02d}s"
    )


def sweep(spec: Spec, out: Path, opts: SweepOptions, spec_text: str = "") -> SweepResult:
    """Run every job of ``spec`` not yet finished in ``out``, one row file each, then merge."""
    out = Path(out)
    firmware = opts.autopilot if opts.speed is None else f"{opts.autopilot}@{opts.speed:g}x"
    _claim_dir(out, spec, spec_text, firmware)
    rows_dir = out / "rows"
    jobs = plan(spec)
    done = finished(rows_dir, jobs, opts.retry_errors)
    todo = [j for j in jobs if j.index not in done]
    counts = {s: 0 for s in STATUSES}
    progress = opts.progress
    total, t0, ran, executed = len(jobs), time.monotonic(), 0, 0
    queue = [j for j in todo if not j.error]
    if progress is not None:
        where = opts.scheduler or f"{opts.workers or cpu_count()} local workers"
        progress(
            f"{total} runs, {len(done)} already done, {len(todo) - len(queue)} refused before "
            f"flight, {len(queue)} to run on {where}"
        )

    def finish(job: Job, outcome: Mapping[str, Any] | None) -> None:
        nonlocal ran, executed
        row = build_row(job, outcome)
        write_row(rows_dir, job, row)
        counts[row["status"]] += 1
        ran += 1
        if outcome is None:
            return  # refused before flight: no progress line, no share of the ETA
        executed += 1
        if progress is not None:
            n_done = len(done) + ran
            el = time.monotonic() - t0
            eta = (
                el / executed * (total - n_done)
            )  # the executed runs' pace, the pool's width in it
            progress(
                f"{n_done}/{total} runs done, {counts['failed']} failed, {counts['error']} error, "
                f"elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)}"
            )

    for j in [j for j in todo if j.error]:
        finish(j, None)
    t0 = time.monotonic()
    executor: Executor | None = None
    try:
        if queue:
            executor = (
                DaskExecutor(opts.scheduler)
                if opts.scheduler
                else LocalExecutor(opts.workers or cpu_count())
            )
        running: dict[int, tuple[Job, float]] = {}  # index -> (job, its --run-timeout)
        started: dict[int, float] = {}
        queue.reverse()  # pop() from the end: the lowest index first
        while queue or running:
            assert executor is not None
            slots = executor.slots()
            while queue and len(running) < slots:
                j = queue.pop()
                assert j.scenario is not None
                timeout = opts.run_timeout_s or default_timeout_s(j.scenario, opts.autopilot)
                keep = (
                    str((out / "runs" / f"run-{j.index:06d}").resolve()) if opts.keep_runs else None
                )
                executor.submit(
                    j.index,
                    opts.runner or run_one,
                    j.scenario,
                    timeout,
                    keep,
                    opts.record and opts.keep_runs,
                    opts.autopilot,
                    opts.speed,
                )
                running[j.index] = (j, timeout)
                started[j.index] = time.monotonic()
            for key, kind, value in executor.wait(1.0):
                j, _ = running.pop(key)
                outcome = (
                    value if kind == "ok" else {"summary": None, "error": value, "wall_s": None}
                )
                finish(j, outcome)
            now = time.monotonic()
            for key, (j, timeout) in list(running.items()):
                if now - started[key] > timeout + EXECUTOR_GRACE_S:
                    executor.abandon(key)
                    running.pop(key)
                    why = (
                        f"timeout: no result {now - started[key]:.0f} s after the run started "
                        f"(--run-timeout {timeout:g} s plus {EXECUTOR_GRACE_S:g} s): abandoned"
                    )
                    finish(j, {"summary": None, "error": why, "wall_s": now - started[key]})
    finally:
        if executor is not None:
            executor.close()
        path = merge(out, jobs, spec.axes)
    return SweepResult(path, total, ran, len(done), counts)


def sweep_from_args(args: Any) -> int:
    """``udt-sitl sweep``: exit 0 when every run has its row (failed runs are rows too),
    2 for a bad spec (one line, before any run), 130 when interrupted."""
    out = Path(args.out or f"runs/sweep-{Path(args.spec).stem}")
    try:
        spec = load_spec(args.spec)
        text = Path(args.spec).read_text(encoding="utf-8")
        if args.workers is not None and args.workers < 1:
            raise SpecError(f"--workers {args.workers}: at least 1")
        if args.speed is not None and not 0.01 <= args.speed <= 1000:
            raise SpecError(f"--speed {args.speed}: valid range is [0.01, 1000]")
        if args.autopilot != "sim" and args.scheduler is not None:
            raise SpecError(
                f"--autopilot {args.autopilot} runs the firmware on this machine: not with "
                "--scheduler"
            )
        if args.run_timeout is not None and not args.run_timeout > 0:
            raise SpecError(f"--run-timeout {args.run_timeout}: must be above 0 s")
        if args.scheduler is not None and not re.match(r"^(tcp|tls|inproc|ucx)://", args.scheduler):
            raise SpecError(f"--scheduler {args.scheduler!r}: expected tcp://HOST:PORT")
        tty = sys.stderr.isatty()

        def progress(line: str) -> None:
            print(
                f"\rudt-sitl sweep: {line}\x1b[K" if tty else f"udt-sitl sweep: {line}",
                end="" if tty else "\n",
                file=sys.stderr,
                flush=True,
            )

        opts = SweepOptions(
            workers=args.workers,
            scheduler=args.scheduler,
            run_timeout_s=args.run_timeout,
            keep_runs=args.keep_runs or args.record,
            record=args.record,
            retry_errors=args.retry_errors,
            autopilot=args.autopilot,
            speed=args.speed,
            progress=progress,
        )
        res = sweep(spec, out, opts, text)
    except SpecError as exc:
        print(f"udt-sitl sweep: {args.spec}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"\nudt-sitl sweep: interrupted; the finished runs are in {out}/rows (and results.parquet): "
            "the same command resumes",
            file=sys.stderr,
        )
        return 130
    if tty:
        print(file=sys.stderr)
    c = res.counts
    print(
        f"udt-sitl sweep: wrote {res.path} ({res.total} rows; ran {res.ran}: {c['ok']} ok, "
        f"{c['failed']} failed, {c['error']} error; {res.skipped} from before)"
    )
    return 0
