"""The one chunked batch runner: every study's members go through :func:`run_batches`.

A study is a list of :class:`BatchSpec` s (one scenario, its members' seeds). Each batch is cut
into chunks of members; a chunk carries its own seeds, so a member's numbers do not depend on
which chunk, worker or process ran it (docs/architecture.md, "Randomness"), and the gathered
per-run metrics are bit-identical to a single ``simulate`` call whatever the chunking.

Statistics over steps (the error envelope, the run-averaged NEES/NIS) and the kept
trajectories cannot be merged across chunks without depending on the chunking, so they come
from a *head* chunk: runs 0 … H−1 of a batch (H = max(keep, min(runs, HEAD_RUNS))) always run
as one chunk when a batch asks for them.

Executors run chunks: :class:`InProcess` (this process, the default) or :class:`DaskExecutor`
(a ``distributed.Client``: ``--workers N`` or ``--cluster tcp://…``). Both retry a failing
chunk once; a chunk that fails twice is reported by its run indices and its runs are marked
``"error"``, the rest completes.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from diffdrive._extras import MissingExtra, require
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import Result, simulate
from diffdrive.sim.plan import batchable

# Runs of a batch's head chunk (envelope, consistency, kept trajectories) when it has that many.
HEAD_RUNS = 1000
# Members per chunk when none is given: large enough that the Dask overhead per chunk
# (a few ms) is small against the chunk's work, small enough to spread and retry.
DEFAULT_CHUNK = 2000
# Chunks in flight per worker thread: bounds the client's and the workers' memory.
INFLIGHT_PER_THREAD = 2
WINDOW_REFRESH_S = 2.0  # how often the window follows the cluster's size
ERROR = "error"  # status of the runs of a chunk that failed twice

__all__ = ["BatchSpec", "ChunkFailure", "DaskExecutor", "InProcess", "Members",
           "distributed_executor", "run_batches", "run_members", "MissingExtra"]


@dataclass(frozen=True)
class BatchSpec:
    """What to run, not the running batch (that is :class:`diffdrive.sim.engine.Batch`): the
    members of one scenario by their seeds, and what the head chunk records."""

    scenario: Scenario
    seeds: Sequence[int]
    keep: int = 0
    envelope: bool = False
    #: each member's own scenario (variants of ``scenario`` in numbers only: a sweep's points
    #: as the members of one batch, :func:`diffdrive.sim.plan.make_plan`), or None
    scenarios: Sequence[Scenario] | None = None

    @property
    def head(self) -> int:
        """Runs of the head chunk (0: no head, every chunk is alike)."""
        n = len(self.seeds)
        wants = self.envelope or self.keep > 0
        return min(n, max(self.keep, HEAD_RUNS)) if wants else 0




@dataclass(frozen=True)
class Chunk:
    """What a worker needs: the scenario, the chunk's first run index and its seeds."""

    batch: int
    index: int
    start: int
    seeds: tuple[int, ...]
    keep: int
    envelope: bool
    head: bool  # runs 0 … H−1 of a batch that records per-step statistics
    scenarios: tuple[Scenario, ...] | None = None  # the chunk's members' own, if any

    @property
    def label(self) -> str:
        return f"chunk {self.index} (runs {self.start}–{self.start + len(self.seeds) - 1})"


@dataclass
class ChunkOut:
    """A chunk's per-run results, small: metrics, statuses, reasons, stop steps (and the head's
    whole :class:`Result`)."""

    metrics: dict[str, NDArray[Any]]
    status: NDArray[np.object_]
    reasons: list[str]
    end_step: NDArray[np.int64]
    head: Result | None = None
    engine: str = "compiled"  #: the loop that ran (:attr:`Result.engine`)
    engine_reason: str = ""


@dataclass(frozen=True)
class ChunkFailure:
    batch: int
    label: str
    error: str

    def line(self, names: Sequence[str] | None = None) -> str:
        where = f"{names[self.batch]}: " if names else ""
        return f"{where}{self.label} failed twice: {self.error}"


def run_chunk(scenario: Scenario, chunk: Chunk, threads: int | None = None) -> ChunkOut:
    """Simulate one chunk (on a worker or here). ``threads`` caps numba's threads for it."""
    if threads is not None:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.get_num_threads())))
    res = simulate(scenario, seeds=list(chunk.seeds), keep=chunk.keep, envelope=chunk.envelope,
                   scenarios=chunk.scenarios)
    return ChunkOut(res.metrics, res.status, res.reasons, res.end_step,
                    res if chunk.head else None, res.engine, res.engine_reason)


@dataclass
class Members:
    """A batch's gathered results: per-run metrics of every run, the head's extras."""

    scenario: Scenario
    seeds: list[int]
    metrics: dict[str, NDArray[Any]]
    status: NDArray[np.object_]
    reasons: list[str]
    end_step: NDArray[np.int64]
    head: Result | None
    failures: list[ChunkFailure] = field(default_factory=list)
    engine: str = "compiled"  #: the loop its chunks ran on, and why not the compiled one
    engine_reason: str = ""

    @property
    def n(self) -> int:
        return len(self.seeds)

    def as_result(self) -> Result:
        """A :class:`Result` over every run; trajectories and extras are the head chunk's."""
        h = self.head
        return Result(self.scenario, self.seeds, self.metrics, self.status, self.reasons,
                      h.trajectories if h is not None else {},
                      h.kept if h is not None else np.zeros(0, np.int64),
                      extras=dict(h.extras) if h is not None else {}, end_step=self.end_step,
                      engine=self.engine, engine_reason=self.engine_reason)


def split_members(m: Members, scenarios: Sequence[Scenario], runs: int) -> list[Members]:
    """The gathered runs of one batch whose members are ``runs`` seeds of each of
    ``scenarios`` in turn (the variants' runs as the members of one batch), back into one
    :class:`Members` per variant. A chunk's failure goes to the variants whose runs it held."""
    out = []
    for j, scn in enumerate(scenarios):
        sl = slice(j * runs, (j + 1) * runs)
        status = m.status[sl]
        failures = list(m.failures) if np.any(status == ERROR) else []
        out.append(Members(scn, m.seeds[sl], {k: v[sl] for k, v in m.metrics.items()}, status,
                           m.reasons[sl], m.end_step[sl], None, failures, m.engine,
                           m.engine_reason))
    return out


def run_variants(scenarios: Sequence[Scenario], seeds: Sequence[int],
                 executor: Executor | None = None, chunk: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> list[Members]:
    """Every variant on the same ``seeds``. Variants that differ in numbers only run as the
    members of one batch (:func:`diffdrive.sim.plan.batchable`), so G variants of R runs cost
    what one batch of G·R runs costs; others run one batch each."""
    scns = list(scenarios)
    if len(scns) > 1 and batchable(scns[0], scns):
        spec = BatchSpec(scns[0], list(seeds) * len(scns),
                         scenarios=[s for s in scns for _ in seeds])
        (m,) = run_batches([spec], executor, chunk, progress)
        return split_members(m, scns, len(seeds))
    return run_batches([BatchSpec(s, seeds) for s in scns], executor, chunk, progress)


# ----------------------------------------------------------------------------------- executors

Task = tuple[Scenario, Chunk]
Outcome = tuple[int, "ChunkOut | BaseException"]


class Executor(Protocol):
    """Runs chunks and yields (task index, output or the exception of its second failure)."""

    threads: int

    def imap(self, tasks: Sequence[Task]) -> Iterator[Outcome]: ...


class InProcess:
    """Chunks one after the other in this process (numba spreads each over its threads)."""

    threads = 1

    def imap(self, tasks: Sequence[Task]) -> Iterator[Outcome]:
        for i, (scn, chunk) in enumerate(tasks):
            try:
                yield i, run_chunk(scn, chunk)
            except Exception:  # retried once, as a Dask worker's chunk is
                try:
                    yield i, run_chunk(scn, chunk)
                except Exception as exc:
                    yield i, exc


class DaskExecutor:
    """Chunks as futures on a ``distributed.Client``, a bounded number in flight.

    A chunk is retried once (``retries=1``); a worker lost mid-chunk has its chunk rescheduled
    by the scheduler. Leaving the iterator early (Ctrl-C included) cancels every pending future.
    """

    def __init__(self, client: Any) -> None:
        self.client = client
        self.threads = self._threads()

    def _threads(self) -> int:
        """Worker threads on the cluster now (at least 1, so that work starts)."""
        self.threads = max(1, sum(self.client.nthreads().values()))
        return self.threads

    def imap(self, tasks: Sequence[Task]) -> Iterator[Outcome]:
        from distributed import as_completed

        pending = list(range(len(tasks)))[::-1]
        # keys unique to this call: a key seen before would be answered from the scheduler's
        # memory of it, i.e. with another batch's results
        token = uuid.uuid4().hex
        index: dict[Any, int] = {}
        window, seen = INFLIGHT_PER_THREAD * self.threads, time.monotonic()

        def submit(ac: Any) -> None:
            i = pending.pop()
            scn, chunk = tasks[i]
            # the scenario (a few kB) travels with each chunk: data scattered to one worker
            # would be lost with it, and its chunks with it
            fut = self.client.submit(run_chunk, scn, chunk, 1, retries=1, pure=False,
                                     key=f"diffdrive-{chunk.batch}-{chunk.index}-{token}")
            index[fut.key] = i
            ac.add(fut)

        ac = as_completed()
        try:
            while pending and len(ac.futures) < window:
                submit(ac)
            for fut in ac:
                i = index.pop(fut.key)
                if fut.status == "finished":
                    out: ChunkOut | BaseException = fut.result()
                elif fut.status == "cancelled":
                    out = RuntimeError("cancelled by the scheduler")
                else:
                    exc = fut.exception()
                    out = exc if isinstance(exc, BaseException) else RuntimeError(str(exc))
                fut.release()
                if time.monotonic() - seen > WINDOW_REFRESH_S:  # a cluster that scaled up
                    window, seen = INFLIGHT_PER_THREAD * self._threads(), time.monotonic()
                while pending and len(ac.futures) < window:
                    submit(ac)
                yield i, out
        finally:
            live = list(ac.futures)
            if live:
                self.client.cancel(live)
            ac.clear()
            index.clear()


@contextmanager
def distributed_executor(workers: int | None = None, cluster: str | None = None
                         ) -> Iterator[InProcess | DaskExecutor]:
    """The executor of ``--workers N`` (a LocalCluster) / ``--cluster ADDRESS``, or in-process.

    A LocalCluster's workers are processes with one thread each (numba then runs one thread
    per chunk), started here and shut down on the way out.
    """
    if workers is None and cluster is None:
        yield InProcess()
        return
    distributed = require("distributed", "dask")
    if cluster is not None:
        with distributed.Client(cluster, timeout="20s") as client:
            yield DaskExecutor(client)
        return
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as lc, \
            distributed.Client(lc) as client:
        yield DaskExecutor(client)


# -------------------------------------------------------------------------------------- runner

def _chunks(b: int, batch: BatchSpec, size: int) -> list[Chunk]:
    seeds = [int(s) for s in batch.seeds]
    head = batch.head
    bounds = ([0, head] if head else [0]) + list(range(head + size if head else size,
                                                       len(seeds), size)) + [len(seeds)]
    bounds = sorted(set(bounds))
    out = []
    for j, (a, z) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        is_head = head > 0 and a == 0
        own = tuple(batch.scenarios[a:z]) if batch.scenarios is not None else None
        out.append(Chunk(b, j, a, tuple(seeds[a:z]), batch.keep if is_head else 0,
                         batch.envelope and is_head, is_head, own))
    return out


def run_batches(batches: Sequence[BatchSpec], executor: Executor | None = None,
                chunk: int | None = None, progress: Callable[[int, int], None] | None = None,
                on_batch: Callable[[int, Members], None] | None = None) -> list[Members]:
    """Run every batch's members in chunks of ``chunk`` on ``executor``.

    ``progress(done, total)`` counts chunks. ``on_batch(b, members)`` is called as soon as
    batch b is complete (in completion order), so a caller can reduce and drop it: the returned
    list then holds only what the caller did not drop (pass ``on_batch`` to keep memory to the
    batches in flight).
    """
    ex = executor if executor is not None else InProcess()
    size = max(1, int(chunk) if chunk else DEFAULT_CHUNK)
    tasks: list[Task] = []
    left: list[int] = []
    for b, batch in enumerate(batches):
        cs = _chunks(b, batch, size) if len(batch.seeds) else []
        tasks += [(batch.scenario, c) for c in cs]
        left.append(len(cs))
    gathers = [_Gather(batch, b) for b, batch in enumerate(batches)]
    out: list[Members | None] = [None] * len(batches)
    for b, g in enumerate(gathers):
        if not left[b]:
            out[b] = g.members()
    done = 0
    if progress is not None:
        progress(0, len(tasks))
    for i, res in ex.imap(tasks):
        b = tasks[i][1].batch
        gathers[b].add(tasks[i][1], res)
        done += 1
        if progress is not None:
            progress(done, len(tasks))
        left[b] -= 1
        if not left[b]:
            members = gathers[b].members()
            gathers[b] = _Gather(batches[b], b)  # drop the filled arrays here
            if on_batch is not None:
                on_batch(b, members)
            else:
                out[b] = members
    return [m for m in out if m is not None]


def run_members(scenario: Scenario, seeds: Sequence[int], chunk: int | None = None,
                executor: Executor | None = None, keep: int = 0, envelope: bool = False,
                progress: Callable[[int, int], None] | None = None) -> Members:
    """One batch through :func:`run_batches`."""
    return run_batches([BatchSpec(scenario, seeds, keep, envelope)], executor, chunk,
                       progress)[0]


class _Gather:
    """A batch's per-run arrays, filled in run order as its chunks arrive (any order); the
    runs of a chunk that failed twice keep NaN metrics and status ``"error"``."""

    def __init__(self, batch: BatchSpec, b: int) -> None:
        n = len(batch.seeds)
        self.batch, self.b = batch, b
        self.metrics: dict[str, NDArray[Any]] = {}
        self.status = np.full(n, ERROR, dtype=object)
        self.reasons = [""] * n
        self.end = np.full(n, -1, np.int64)
        self.head: Result | None = None
        self.failures: list[tuple[int, ChunkFailure]] = []
        self.dtypes: dict[str, np.dtype[Any]] = {}
        self.engine, self.engine_reason = "compiled", ""  # every chunk of a batch runs alike

    def _column(self, k: str, v: NDArray[Any]) -> NDArray[Any]:
        if k not in self.metrics:  # NaN-able from the start: a later chunk may fail
            self.dtypes[k] = v.dtype
            dt = np.result_type(v.dtype, np.float64) if v.dtype.kind in "iub" else v.dtype
            self.metrics[k] = np.full(len(self.status), np.nan, dt)
        return self.metrics[k]

    def add(self, c: Chunk, p: ChunkOut | BaseException) -> None:
        sl = slice(c.start, c.start + len(c.seeds))
        if not isinstance(p, ChunkOut):
            self.failures.append((c.start, ChunkFailure(
                self.b, c.label, f"{type(p).__name__}: {p}".splitlines()[0])))
            self.reasons[sl] = [f"{c.label} failed twice"] * len(c.seeds)
            return
        for k, v in p.metrics.items():
            self._column(k, v)[sl] = v
        self.status[sl] = p.status
        self.reasons[sl] = p.reasons
        self.end[sl] = p.end_step
        if p.head is not None:
            self.head = p.head
        self.engine, self.engine_reason = p.engine, p.engine_reason

    def members(self) -> Members:
        metrics = self.metrics
        if not self.failures:  # integer metrics back to integers when every run is there
            metrics = {k: v.astype(self.dtypes[k], copy=False) for k, v in metrics.items()}
        return Members(self.batch.scenario, [int(s) for s in self.batch.seeds], metrics,
                       self.status, self.reasons, self.end, self.head,
                       [f for _, f in sorted(self.failures, key=lambda x: x[0])], self.engine,
                       self.engine_reason)
