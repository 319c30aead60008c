"""Monte Carlo: N runs of one scenario through the batched loop at once.

Run i uses seed ``derive_seeds(S, N)[i]``, so ``diffdrive run SCENARIO --set seed=<that>``
reproduces it alone. Metrics are accumulated online for every run. Full trajectories are kept
for a sample only, so memory stays bounded whatever N is. The runs go through the chunked
runner (:mod:`diffdrive.studies.distributed`), in this process or on a Dask cluster, with the
same per-run results either way; the envelope and NEES/NIS averages are over the head chunk
(the first ``HEAD_RUNS`` runs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffdrive.analysis.stats import consistency_summary, identical_runs, summarize
from diffdrive.estimation.detect import CATEGORIES
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import Result
from diffdrive.sim.frames import metric_columns
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies.distributed import ChunkFailure, Executor, run_members


@dataclass
class MonteCarlo:
    """A Monte Carlo batch and its summary."""

    result: Result
    seed: int
    summary: dict[str, Any]
    failures: list[ChunkFailure] = field(default_factory=list)

    def runs_table(self) -> dict[str, Any]:
        """Columns of ``runs.csv``: one row a run."""
        return {"run": np.arange(self.result.n), **metric_columns(self.result)}


def run_montecarlo(scenario: Scenario, runs: int, seed: int | None = None, keep: int = 50,
                   progress: Callable[[int, int], None] | None = None,
                   executor: Executor | None = None, chunk: int | None = None) -> MonteCarlo:
    """Run ``runs`` members with seeds derived from ``seed`` (default the scenario's).

    ``progress(done, total)`` counts chunks of ``chunk`` members run on ``executor``.
    """
    base = scenario.seed if seed is None else seed
    seeds = derive_seeds(base, runs)
    members = run_members(scenario, seeds, chunk, executor, keep=min(keep, runs), envelope=True,
                          progress=progress)
    res = members.as_result()
    summary = summarize(res.metrics, res.status, CATEGORIES)
    summary["seed"] = base
    summary["scenario"] = scenario.name
    summary["engine"] = res.engine
    if res.engine_reason:
        summary["engine_reason"] = res.engine_reason
    if "consistency" in res.extras:
        summary["consistency"] = consistency_summary(res.extras["consistency"])
    if identical_runs(res.metrics):
        summary["warnings"] = [identical_warning(scenario.name, runs)]
    return MonteCarlo(res, base, summary, members.failures)


#: how to give a noise-free scenario a spread (the start's spread: any scenario has one)
SPREAD_HINT = ("use a preset with noise (paper-straight-ukf, paper-circle-ukf, pset-trial-5) "
               "or give this one some, e.g. --set 'robot.initial_pose_std=[0.05, 0.05, 0.05]'")


def identical_warning(name: str, runs: int, what: str = "runs") -> str:
    """The line that says a batch's runs all came out the same, and what to do about it."""
    return (f"all {runs} {what} are identical: {name} has no noise that reaches them (plant, "
            f"sensors or initial state), so each repeats the first; for a spread, "
            f"{SPREAD_HINT}")
