"""Monte Carlo: N runs of one scenario through the batched loop at once.

Run i uses seed ``derive_seeds(S, N)[i]``, so ``diffdrive run SCENARIO --set seed=<that>``
reproduces it alone. Metrics are accumulated online for every run. Full trajectories are kept
for a sample only, so memory stays bounded whatever N is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from diffdrive.analysis.stats import consistency_summary, summarize
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import Result, simulate
from diffdrive.sim.frames import metric_columns
from diffdrive.sim.noise import derive_seeds


@dataclass
class MonteCarlo:
    """A Monte Carlo batch and its summary."""

    result: Result
    seed: int
    summary: dict[str, Any]

    def runs_table(self) -> dict[str, Any]:
        """Columns of ``runs.csv``: one row a run."""
        return {"run": np.arange(self.result.n), **metric_columns(self.result)}


def run_montecarlo(scenario: Scenario, runs: int, seed: int | None = None, keep: int = 50,
                   progress: Callable[[int], None] | None = None) -> MonteCarlo:
    """Run ``runs`` members with seeds derived from ``seed`` (default the scenario's)."""
    base = scenario.seed if seed is None else seed
    seeds = derive_seeds(base, runs)
    res = simulate(scenario, seeds=seeds, keep=min(keep, runs), progress=progress,
                   envelope=True)
    summary = summarize(res.metrics, res.status)
    summary["seed"] = base
    summary["scenario"] = scenario.name
    summary["engine"] = res.engine
    if res.engine_reason:
        summary["engine_reason"] = res.engine_reason
    if "consistency" in res.extras:
        summary["consistency"] = consistency_summary(res.extras["consistency"])
    return MonteCarlo(res, base, summary)
