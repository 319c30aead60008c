"""Sweeps: a grid of scenario settings, R runs per point on common random numbers.

Every point runs the same R seeds (``derive_seeds(seed, R)``), so differences between points
are the settings', not the noise's. The points go through the one chunked runner
(:mod:`diffdrive.studies.distributed`); the per-run rows stream to ``runs.csv`` (or
``runs.parquet``) in point order as points complete, so the client holds only the points in
flight, and the file is the same whatever the workers or the chunking.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.stats import describe, identical_runs
from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.noise import derive_seeds
from diffdrive.sim.output import write_csv_rows
from diffdrive.sim.plan import batchable
from diffdrive.studies.distributed import (
    DEFAULT_CHUNK,
    BatchSpec,
    ChunkFailure,
    Executor,
    Members,
    run_batches,
    split_members,
)
from diffdrive.studies.montecarlo import identical_warning
from diffdrive.studies.objective import STATS, Objective, failed_share

GRID_HELP = "key=a:b:n (linear), key=a..b:n:log, or key=v1,v2,..."
_KEY = re.compile(r"^([A-Za-z_][\w.]*?)(?:\[(\d+)\])?$")
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LINEAR = re.compile(rf"^({_NUM})(?::|\.\.)({_NUM}):(\d+)$")
_LOG = re.compile(rf"^({_NUM})\.\.({_NUM}):(\d+):log$")


@dataclass(frozen=True)
class Axis:
    """One swept key: its name (``a.b`` or ``a.b[i]`` for an element of a list) and values."""

    key: str
    values: tuple[Any, ...]

    @property
    def numeric(self) -> bool:
        return all(isinstance(v, int | float) and not isinstance(v, bool) for v in self.values)

    @property
    def log(self) -> bool:
        v = self.values
        return (self.numeric and len(v) > 2 and min(v) > 0
                and np.allclose(np.diff(np.log(v)), math.log(v[1] / v[0]))
                and not np.allclose(np.diff(v), v[1] - v[0]))


def parse_grid(item: str) -> Axis:
    """``controller.C2=1:8:8`` → Axis("controller.C2", (1.0, 2.0, …, 8.0))."""
    if "=" not in item:
        raise ScenarioError(f"--grid {item!r}: expected {GRID_HELP}")
    key, spec = (x.strip() for x in item.split("=", 1))
    if not _KEY.match(key):
        raise ScenarioError(f"--grid {item!r}: key {key!r}: expected a dotted key such as "
                            "controller.C2 or robot.initial_pose[1]")
    if m := _LOG.match(spec):
        a, b, n = float(m.group(1)), float(m.group(2)), int(m.group(3))
        if a <= 0 or b <= 0 or n < 2:
            raise ScenarioError(f"--grid {item!r}: a log grid needs a, b > 0 and n >= 2")
        vals: tuple[Any, ...] = tuple(float(v) for v in np.geomspace(a, b, n))
    elif m := _LINEAR.match(spec):
        a, b, n = float(m.group(1)), float(m.group(2)), int(m.group(3))
        if n < 2:
            raise ScenarioError(f"--grid {item!r}: expected n >= 2 points")
        vals = tuple(float(v) for v in np.linspace(a, b, n))
    elif "," in spec:
        vals = tuple(_value(v.strip()) for v in spec.split(",") if v.strip())
        if len(vals) < 2:
            raise ScenarioError(f"--grid {item!r}: expected two or more values")
    else:
        raise ScenarioError(f"--grid {item!r}: expected {GRID_HELP}")
    return Axis(key, vals)


def _value(raw: str) -> Any:
    """A listed value as TOML reads it (numbers, booleans), else the bare string."""
    import tomllib

    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and v.is_integer() and abs(v) < 2.0 ** 53 and repr(v) != "-0.0":
        # a linear or log axis gives floats: a whole one is written whole, so that an integer
        # key (types are strict) takes it, and a float key the same value
        return str(int(v))
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(v) if not isinstance(v, str) or not re.fullmatch(r"[\w.-]+", v) else v


@dataclass
class Point:
    index: int
    values: tuple[Any, ...]
    overrides: list[str]
    scenario: Scenario


def build_points(spec: str, axes: Sequence[Axis], overrides: Sequence[str]) -> list[Point]:
    """Every grid point's scenario, validated before any run starts."""
    if len({a.key for a in axes}) != len(axes):
        raise ScenarioError("--grid: a key is given twice")
    base = load_scenario(spec, list(overrides)).model_dump(mode="json")
    points = []
    for i, combo in enumerate(itertools.product(*[a.values for a in axes])):
        lists: dict[str, list[Any]] = {}
        sets: list[str] = []
        for axis, v in zip(axes, combo, strict=True):
            m = _KEY.match(axis.key)
            assert m is not None
            path, idx = m.group(1), m.group(2)
            if idx is None:
                sets.append(f"{path}={_toml(v)}")
                continue
            if path not in lists:
                node: Any = base
                for part in path.split("."):
                    node = node.get(part) if isinstance(node, dict) else None
                if not isinstance(node, list) or int(idx) >= len(node):
                    raise ScenarioError(f"--grid {axis.key}: {path} is not a list with an "
                                        f"element {idx}")
                lists[path] = list(node)
            lists[path][int(idx)] = v
        sets += [f"{p}={_toml(v)}" for p, v in lists.items()]
        points.append(Point(i, combo, sets, load_scenario(spec, [*overrides, *sets])))
    return points


def converged(members: Members) -> NDArray[np.bool_]:
    """Runs that finished ok and settled (position error below the settling tolerance from
    some time on, docs/step.md)."""
    st = members.metrics.get("settling_time_s")
    if st is None:
        return np.zeros(members.n, bool)
    return (members.status == "ok") & np.isfinite(st)


@dataclass
class Sweep:
    """A finished sweep: its axes, one statistics row per point, and the runs' file."""

    spec: str
    axes: list[Axis]
    metric: str
    stat: str
    runs: int
    seed: int
    rows: list[dict[str, Any]]
    failures: list[ChunkFailure] = field(default_factory=list)
    identical_points: int = 0  # points whose runs all came out the same

    @property
    def warnings(self) -> list[str]:
        """The identical-runs line when every point's runs repeat the first (no noise)."""
        if self.rows and self.identical_points == len(self.rows):
            return [identical_warning(self.spec, self.runs, "runs of every point")]
        return []

    def column(self, name: str) -> NDArray[np.float64]:
        return np.array([r[name] for r in self.rows], dtype=float)

    def grid(self, name: str) -> NDArray[np.float64]:
        """A column shaped as the grid (len(axis 0), len(axis 1), …)."""
        return self.column(name).reshape([len(a.values) for a in self.axes])


class RunsWriter:
    """Per-run rows to runs.csv or runs.parquet, in point order, a point at a time."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._csv: Any = None
        self._fh: Any = None
        self._pq: Any = None

    def write(self, cols: dict[str, NDArray[Any]]) -> None:
        if self.path is None:
            return
        if self.path.suffix == ".parquet":
            from diffdrive._extras import require

            pa = require("pyarrow", "parquet")
            pq = require("pyarrow.parquet", "parquet")
            # object columns (seeds, statuses, listed values): let Arrow infer int64 / string
            table = pa.table({k: (pa.array(v.tolist()) if v.dtype == object else v)
                              for k, v in cols.items()})
            if self._pq is None:
                self._pq = pq.ParquetWriter(self.path, table.schema)
            self._pq.write_table(table.cast(self._pq.schema))
            return
        if self._csv is None:
            self._fh = self.path.open("w", newline="")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(list(cols))
        write_csv_rows(self._csv, cols)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        if self._pq is not None:
            self._pq.close()


def run_sweep(spec: str, axes: Sequence[Axis], overrides: Sequence[str], runs: int,
              seed: int | None = None, metric: str = "final_position_error_m",
              stat: str = "p95", runs_path: Path | None = None,
              executor: Executor | None = None, chunk: int | None = None,
              progress: Callable[[int, int], None] | None = None,
              points: Sequence[Point] | None = None,
              checkpoint: Path | None = None) -> Sweep:
    """Run every grid point on the same R seeds; write the runs' rows to ``runs_path``.

    With ``checkpoint`` (a folder), each point that completes without a failed chunk is saved
    there as it completes, and a later call with the same folder and setup loads those points
    instead of running them again: an interrupted sweep resumes. The caller removes the folder
    once the results are written.
    """
    if stat not in STATS:
        raise ScenarioError(f"--stat {stat!r}: expected one of {', '.join(STATS)}")
    pts = list(points) if points is not None else build_points(spec, axes, overrides)
    base_seed = pts[0].scenario.seed if seed is None else seed
    seeds = derive_seeds(base_seed, runs)
    objective: Objective | None = None
    rows: list[dict[str, Any] | None] = [None] * len(pts)
    ready: dict[int, dict[str, NDArray[Any]]] = {}
    writer = RunsWriter(runs_path)
    nxt = 0
    failures: list[ChunkFailure] = []
    identical = 0

    def on_point(b: int, m: Members) -> None:
        nonlocal objective, nxt, identical
        identical += identical_runs(m.metrics)
        if objective is None and m.metrics:
            if metric not in m.metrics:
                raise ScenarioError(f"--metric {metric!r}: expected one of "
                                    f"{', '.join(sorted(m.metrics))}")
            objective = Objective.parse(f"{stat}:{metric}", m.metrics)
        failures.extend(m.failures)
        pt = pts[b]
        row: dict[str, Any] = {a.key: v for a, v in zip(axes, pt.values, strict=True)}
        conv = converged(m)
        row.update({"runs": m.n, "failed": int(np.sum(m.status != "ok")),
                    "failed_share": failed_share(m.status),
                    "converged": float(conv.mean()) if m.n else math.nan})
        vals = m.metrics.get(metric, np.full(m.n, np.nan))
        row["value"] = objective(m.metrics, m.status) if objective and m.metrics else math.nan
        row.update({f"{metric} {k}": v for k, v in describe(vals).items()})
        rows[b] = row
        cols: dict[str, NDArray[Any]] = {"point": np.full(m.n, b), "run": np.arange(m.n),
                                         "seed": np.asarray(m.seeds, dtype=object)}
        for a, v in zip(axes, pt.values, strict=True):
            cols[a.key] = np.full(m.n, v, dtype=object if not a.numeric else float)
        cols["status"] = m.status
        cols["converged"] = conv
        cols.update(m.metrics)
        ready[b] = cols
        while nxt in ready:  # in point order, whatever order points finish in
            writer.write(ready.pop(nxt))
            nxt += 1

    store = _Checkpoint(checkpoint, pts, seeds) if checkpoint is not None else None
    todo = list(range(len(pts)))
    try:
        if store is not None:
            for b, m in store.load():
                on_point(b, m)
            todo = [b for b in todo if rows[b] is None]

        groups = _groups(pts, todo, len(seeds), chunk)

        def on_group(j: int, m: Members) -> None:
            for b, part in _split(m, groups[j], pts, len(seeds)):
                on_point(b, part)
                if store is not None and not part.failures:
                    store.save(b, part)

        run_batches([BatchSpec(pts[g[0]].scenario, list(seeds) * len(g), scenarios=(
            [pts[b].scenario for b in g for _ in seeds] if len(g) > 1 else None))
                     for g in groups], executor, chunk, progress, on_batch=on_group)
    finally:
        writer.close()
    return Sweep(spec, list(axes), metric, stat, runs, base_seed,
                 [r for r in rows if r is not None], failures, identical)


def _groups(pts: Sequence[Point], todo: list[int], runs: int,
            chunk: int | None) -> list[list[int]]:
    """The points to run, in groups whose runs are the members of one batch: points that
    differ in numbers only share a batch of up to a chunk's members (the loop's parameters per
    member), so a sweep of many points of few runs is the same work as one Monte Carlo."""
    if not todo:
        return []
    if not batchable(pts[todo[0]].scenario, [pts[b].scenario for b in todo]):
        return [[b] for b in todo]
    per = max(1, (int(chunk) if chunk else DEFAULT_CHUNK) // max(runs, 1))
    return [todo[a:a + per] for a in range(0, len(todo), per)]


def _split(m: Members, group: list[int], pts: Sequence[Point],
           runs: int) -> list[tuple[int, Members]]:
    """A group's gathered runs, back into one :class:`Members` per point."""
    if len(group) == 1:
        return [(group[0], m)]
    return list(zip(group, split_members(m, [pts[b].scenario for b in group], runs),
                    strict=True))


class _Checkpoint:
    """Completed points of a sweep, one ``point-<i>.npz`` each, under a setup fingerprint."""

    def __init__(self, folder: Path, pts: Sequence[Point], seeds: Sequence[int]) -> None:
        import hashlib

        self.folder = folder
        self.pts = pts
        setup = json.dumps([[p.scenario.model_dump(mode="json") for p in pts], list(seeds)],
                           sort_keys=True, default=str)
        self.key = hashlib.sha256(setup.encode()).hexdigest()
        stamp = folder / "setup.sha256"
        if folder.exists() and (not stamp.exists() or stamp.read_text() != self.key):
            raise ScenarioError(f"{folder}: a checkpoint of a different sweep; remove it or "
                                "choose another --out")
        folder.mkdir(parents=True, exist_ok=True)
        stamp.write_text(self.key)

    def save(self, b: int, m: Members) -> None:
        tmp = self.folder / f".point-{b}.npz"
        with tmp.open("wb") as fh:  # then renamed: a point file is whole or absent
            arrays: dict[str, Any] = {"seeds": np.asarray(m.seeds, np.int64),
                                      "status": np.asarray(m.status, dtype=str),
                                      "end_step": m.end_step}
            arrays.update({f"m_{k}": v for k, v in m.metrics.items()})
            np.savez(fh, **arrays)
        tmp.replace(self.folder / f"point-{b}.npz")

    def load(self) -> list[tuple[int, Members]]:
        out = []
        for b, pt in enumerate(self.pts):
            f = self.folder / f"point-{b}.npz"
            if not f.exists():
                continue
            with np.load(f) as z:
                metrics = {k[2:]: z[k] for k in z.files if k.startswith("m_")}
                n = len(z["seeds"])
                out.append((b, Members(pt.scenario, [int(x) for x in z["seeds"]], metrics,
                                       z["status"].astype(object), [""] * n, z["end_step"],
                                       None)))
        return out


def boundary(sw: Sweep, level: float = 0.5) -> list[tuple[Any, Any] | None]:
    """Per value of the first key, the (lowest, highest) value of the last key at which at
    least ``level`` of the runs converge, None where none do (one key: a single entry)."""
    conv = sw.grid("converged")
    conv = conv.reshape(1, -1) if conv.ndim == 1 else conv.reshape(conv.shape[0], -1)
    last = sw.axes[-1].values
    out: list[tuple[Any, Any] | None] = []
    for i in range(conv.shape[0]):
        ok = [last[j] for j in range(conv.shape[1]) if conv[i, j] >= level]
        out.append((min(ok), max(ok)) if ok else None)
    return out
