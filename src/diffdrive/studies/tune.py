"""Gain tuning with Optuna: TPE or CMA-ES, the study in SQLite, so it resumes and can be shared.

A trial sets the tuned keys, runs R members on the tuning seeds (``derive_seeds(seed, R)``,
the same for every trial: common random numbers) through the chunked runner, and scores them
with an :class:`~diffdrive.studies.objective.Objective`. Trials are asked a generation at a
time (:func:`generation_size`), and a generation's settings run as the members of one batch
(the loop's parameters per member), so G trials cost what one batch of G·R runs costs. A
trial in which any run fails (diverges, leaves the arena) is pruned unless the objective
prices failures itself with ``failed``. The best gains are then checked on held-out seeds
(runs R … R + H − 1 of the same derived stream, never seen while tuning) against the
scenario's own gains.

The study lives in one SQLite file. Started again with the same file and setup, ``tune`` counts
the trials already finished there and runs only the rest (a trial killed mid-way is left
``RUNNING``, then failed by Optuna's heartbeat, and does not count). Several processes given the
same file share the study.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive._extras import require
from diffdrive.analysis.stats import identical_runs
from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies.distributed import Executor, Members, run_members, run_variants
from diffdrive.studies.montecarlo import identical_warning
from diffdrive.studies.objective import Objective, failed_share

STUDY_NAME = "diffdrive-tune"
SAMPLERS = ("tpe", "cmaes")
HEARTBEAT_S = 30  # a trial whose process stopped beating this long ago twice is failed
GENERATION = 8  # TPE's trials per batch (see generation_size)
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PARAM = re.compile(rf"^([A-Za-z_][\w.]*)=({_NUM})\.\.({_NUM})(:log)?$")

ObjectiveFn = Callable[[Mapping[str, NDArray[Any]], NDArray[Any]], float]


@dataclass(frozen=True)
class Param:
    key: str
    lo: float
    hi: float
    log: bool = False


def parse_param(item: str) -> Param:
    """``controller.C2=0.5..20:log`` → Param("controller.C2", 0.5, 20.0, log=True)."""
    m = _PARAM.match(item.strip())
    if not m:
        raise ScenarioError(f"--param {item!r}: expected key=lo..hi or key=lo..hi:log")
    p = Param(m.group(1), float(m.group(2)), float(m.group(3)), bool(m.group(4)))
    if not p.lo < p.hi or (p.log and p.lo <= 0):
        raise ScenarioError(f"--param {item!r}: expected lo < hi" + (" and lo > 0 for :log"
                                                                     if p.log else ""))
    return p


@dataclass
class Tune:
    """A finished tuning: the study's trials, the best gains, the held-out check."""

    spec: str
    params: list[Param]
    objective: str
    trials: list[dict[str, Any]]
    best: dict[str, float]
    best_value: float
    baseline: dict[str, float]           # the scenario's own gains: tuning and held-out value
    held_out: dict[str, float]           # the best gains on the held-out seeds (and tuning)
    importances: dict[str, float]
    best_scenario: Scenario
    best_toml: str
    ran: int                             # trials run by this call
    resumed: int = 0                     # trials finished in the storage before it
    terms: list[str] = field(default_factory=list)
    runs: int = 0
    holdout_runs: int = 0
    seed: int = 0
    sampler: str = "tpe"
    warnings: list[str] = field(default_factory=list)


def _setup(spec: str, overrides: Sequence[str], params: Sequence[Param], objective: str,
           runs: int, seed: int, sampler: str) -> dict[str, Any]:
    return {"scenario": spec, "overrides": list(overrides),
            "params": [[p.key, p.lo, p.hi, p.log] for p in params], "objective": objective,
            "runs": runs, "seed": seed, "sampler": sampler}


def open_study(storage: Path, setup: dict[str, Any], seed: int, sampler: str) -> Any:
    """Create or load the study in ``storage``; refuse one set up differently, and a file that
    is not a study's (one line). Processes that start on one new file at once create it one
    after the other (:func:`_creating`), so that each then finds the other's schema."""
    optuna = require("optuna", "tune")
    from sqlalchemy.exc import SQLAlchemyError

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # the heartbeat that fails a killed process's trial is marked experimental; it is the point
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    # trials are asked and told a generation at a time, their heartbeats recorded by _Heartbeat
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
    url = f"sqlite:///{Path(storage).resolve()}"
    smp = (optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
           if sampler == "cmaes" else optuna.samplers.TPESampler(seed=seed, constant_liar=True))
    try:
        with _creating(Path(storage)):
            rdb = optuna.storages.RDBStorage(url, heartbeat_interval=HEARTBEAT_S,
                                             grace_period=2 * HEARTBEAT_S,
                                             engine_kwargs={"connect_args": {"timeout": 60}})
            _wal(rdb.engine)
            study = optuna.create_study(storage=rdb, study_name=STUDY_NAME,
                                        direction="minimize", sampler=smp, load_if_exists=True)
            old = study.user_attrs.get("setup")
            if old is None:
                study.set_user_attr("setup", setup)
    except (SQLAlchemyError, RuntimeError) as exc:  # not SQLite, damaged, another schema
        why = str(getattr(exc, "orig", None) or exc).strip().splitlines()
        raise ScenarioError(f"--storage {storage}: not a readable Optuna study file "
                            f"({why[0] if why else type(exc).__name__}); expected one written "
                            "by diffdrive tune, or a new file") from None
    if old is not None and old != setup:
        diff = [k for k in setup if old.get(k) != setup[k]]
        raise ScenarioError(f"--storage {storage}: holds a study set up differently "
                            f"({', '.join(diff)} differ); give another file to start afresh")
    optuna.storages.fail_stale_trials(study)
    return study


@contextmanager
def _creating(storage: Path) -> Iterator[None]:
    """An exclusive lock (``flock``) on ``.<storage name>.lock`` beside the storage while a
    process opens it: Optuna creates the schema unguarded, so two processes on one new file
    would both create its tables (``table studies already exists``). The lock file stays (a
    file removed while another process waits on it would let a third one in)."""
    import fcntl

    lock = storage.with_name(f".{storage.name}.lock")
    fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _wal(engine: Any) -> None:
    """WAL journal, synced at checkpoints: a trial's dozen small commits cost no fsync each,
    and a crashed or killed process still leaves the file consistent (only a power cut can
    lose the last trials). Readers (other workers) do not block the writer."""
    from sqlalchemy import event

    def pragmas(conn: Any, _: Any) -> None:
        cur = conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    event.listen(engine, "connect", pragmas)
    engine.dispose()  # connections opened while creating the schema get the pragmas too


def _finished(study: Any) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False,
                                states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)))


def _sets(params: Sequence[Param], values: Mapping[str, float]) -> list[str]:
    return [f"{p.key}={values[p.key]!r}" for p in params]


def score(m: Members, objective: ObjectiveFn) -> tuple[float, float, Members]:
    """(objective, failed share, members) of one setting's runs."""
    if not m.metrics:  # every chunk failed
        return math.nan, 1.0, m
    return float(objective(m.metrics, m.status)), failed_share(m.status), m


def evaluate(scn: Scenario, seeds: Sequence[int], objective: ObjectiveFn,
             executor: Executor | None, chunk: int | None) -> tuple[float, float, Members]:
    """(objective, failed share, members) of ``scn`` on ``seeds``."""
    return score(run_members(scn, seeds, chunk, executor), objective)


def generation_size(sampler: str, n_params: int) -> int:
    """Trials asked together and run as the members of one batch: CMA-ES's own population
    4 + ⌊3 ln n⌋ (Hansen 2016, eq. 48), so a generation is one batch; TPE's GENERATION (its
    sampler then lies constantly about the trials in flight, Optuna's ``constant_liar``)."""
    if sampler == "cmaes":
        return 4 + int(3 * math.log(max(n_params, 1)))
    return GENERATION


class _Heartbeat:
    """Records the heartbeat of the trials in flight every HEARTBEAT_S / 2 (what
    ``study.optimize`` does for one trial), so a killed process's trials go stale and are
    failed by the next process (``fail_stale_trials``)."""

    def __init__(self, storage: Any, trial_ids: list[int]) -> None:
        import threading

        self.storage, self.ids = storage, trial_ids
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while True:
            for t in self.ids:
                self.storage.record_heartbeat(t)
            if self.stop.wait(HEARTBEAT_S / 2):
                return

    def __enter__(self) -> _Heartbeat:
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join()


def run_tune(spec: str, params: Sequence[Param], objective: str | ObjectiveFn,
             trials: int, runs: int, storage: Path, overrides: Sequence[str] = (),
             seed: int | None = None, sampler: str = "tpe", holdout_runs: int | None = None,
             executor: Executor | None = None, chunk: int | None = None,
             progress: Callable[[int, int], None] | None = None,
             metric_names: Sequence[str] | None = None) -> Tune:
    """Tune ``params`` for ``trials`` trials in all (those already in ``storage`` count)."""
    optuna = require("optuna", "tune")
    from optuna.trial import TrialState

    if sampler not in SAMPLERS:
        raise ScenarioError(f"--sampler {sampler!r}: expected one of {', '.join(SAMPLERS)}")
    base = load_scenario(spec, list(overrides))
    s0 = base.seed if seed is None else seed
    hold = runs if holdout_runs is None else holdout_runs
    all_seeds = derive_seeds(s0, runs + hold)
    tune_seeds, held_seeds = all_seeds[:runs], all_seeds[runs:]
    if isinstance(objective, str):
        parsed = Objective.parse(objective,
                                 None if metric_names is None else dict.fromkeys(metric_names))
        obj: Objective | None = parsed
        fn: ObjectiveFn = parsed
        text = objective
        prices_failures = "failed" in objective
    else:
        obj, fn = None, objective
        text = getattr(objective, "__name__", "callable")
        prices_failures = True
    setup = _setup(spec, overrides, params, text, runs, s0, sampler)
    study = open_study(storage, setup, s0, sampler)
    before = _finished(study)

    def tell(trial: Any, value: float, failed: float, m: Members) -> None:
        trial.set_user_attr("failed_share", failed)
        if obj is not None and m.metrics:
            for k, v in obj.term_values(m.metrics).items():
                trial.set_user_attr(f"term {k}", v)
        if (failed > 0 and not prices_failures) or not math.isfinite(value):
            reason = f"{failed * 100:.0f} % of runs failed" if failed else "no finite value"
            trial.set_user_attr("reason", reason)
            study.tell(trial, state=TrialState.PRUNED)
        else:
            study.tell(trial, value)

    ran = max(0, trials - before)
    if ran and progress is not None:
        progress(before, trials)
    # a generation of trials at a time (ask and tell): their runs are the members of one batch
    gen = generation_size(sampler, len(params))
    while (left := trials - _finished(study)) > 0:
        asked = [study.ask() for _ in range(min(gen, left))]
        # Optuna's storage and trial ids, what its own optimize() hands its heartbeat thread
        with _Heartbeat(study._storage, [t._trial_id for t in asked]):
            valid, scns = [], []
            for trial in asked:
                vals = {p.key: trial.suggest_float(p.key, p.lo, p.hi, log=p.log)
                        for p in params}
                try:
                    scns.append(load_scenario(spec, [*overrides, *_sets(params, vals)]))
                    valid.append(trial)
                except ScenarioError as exc:
                    trial.set_user_attr("reason", str(exc))
                    study.tell(trial, state=TrialState.PRUNED)
            for trial, m in zip(valid, run_variants(scns, tune_seeds, executor, chunk)
                                if scns else [], strict=True):
                tell(trial, *score(m, fn))
        if progress is not None:
            progress(min(_finished(study), trials), trials)
    done = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    if not done:
        raise ScenarioError(f"tune {spec}: no trial completed (every trial's runs failed or "
                            "its settings were invalid); widen or move the --param ranges")
    best_t = min(done, key=lambda t: t.value)
    best = {p.key: float(best_t.params[p.key]) for p in params}
    best_scn = load_scenario(spec, [*overrides, *_sets(params, best)])
    b_tune, b_fail, b_members = evaluate(base, tune_seeds, fn, executor, chunk)
    # the scenario's own gains on the tuning seeds: runs that all repeat the first mean a
    # scenario without noise, each trial's statistic one run's value
    notes = ([identical_warning(base.name, runs, "runs of a trial")]
             if identical_runs(b_members.metrics) else [])
    b_held, bh_fail, _ = evaluate(base, held_seeds, fn, executor, chunk) if hold else (
        math.nan, math.nan, None)
    t_held, th_fail, _ = evaluate(best_scn, held_seeds, fn, executor, chunk) if hold else (
        math.nan, math.nan, None)
    try:  # PED-ANOVA: Optuna's own, no scikit-learn (fANOVA would need it)
        imp = {k: float(v) for k, v in optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator()).items()} \
            if len(done) >= 2 else {}
    except (RuntimeError, ValueError, ImportError):
        imp = {}
    rows = []
    for t in study.get_trials(deepcopy=False):
        row: dict[str, Any] = {"trial": t.number, "state": t.state.name.lower(),
                               "value": t.value if t.value is not None else math.nan}
        row.update({p.key: t.params.get(p.key, math.nan) for p in params})
        row.update({k.removeprefix("term "): v for k, v in t.user_attrs.items()
                    if k.startswith("term ")})
        row["failed_share"] = t.user_attrs.get("failed_share", math.nan)
        row["reason"] = t.user_attrs.get("reason", "")
        rows.append(row)
    terms = [f"{s}:{m}" for s, m in obj.terms] if obj is not None else []
    return Tune(spec, list(params), text, rows, best, float(best_t.value),
                {"tuning": b_tune, "tuning_failed": b_fail, "held_out": b_held,
                 "held_out_failed": bh_fail},
                {"tuning": float(best_t.value),
                 "tuning_failed": float(best_t.user_attrs.get("failed_share", math.nan)),
                 "held_out": t_held, "held_out_failed": th_fail},
                imp, best_scn, scenario_toml(spec, overrides, best), ran, before, terms, runs,
                hold, s0, sampler, notes)


def pareto_mask(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Trials no other trial beats on both (lower is better on each)."""
    ok = np.isfinite(a) & np.isfinite(b)
    mask = np.zeros(len(a), bool)
    for i in np.flatnonzero(ok):
        dominated = ok & (a <= a[i]) & (b <= b[i]) & ((a < a[i]) | (b < b[i]))
        mask[i] = not dominated.any()
    return mask


def scenario_toml(spec: str, overrides: Sequence[str], best: Mapping[str, float]) -> str:
    """The scenario file ``spec`` with the ``--set`` overrides and the best gains written in:
    TOML that ``load_scenario`` reads back to the tuned scenario."""
    from diffdrive.report.fmt import toml_like
    from diffdrive.scenario.loader import parse_value, read_scenario_data, set_key

    data, _ = read_scenario_data(spec)
    for item in overrides:
        key, raw = item.split("=", 1)
        set_key(data, key.strip(), parse_value(raw.strip()))
    for key, v in best.items():
        set_key(data, key, float(v))
    return toml_like(data) + "\n"
