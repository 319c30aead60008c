"""Compare variants of a scenario on the same seeds (common random numbers)."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.studies.distributed import Executor
from diffdrive.studies.montecarlo import MonteCarlo, run_montecarlo

# The metrics shown side by side (every metric is in each variant's summary.json).
TABLE_METRICS = (
    "final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd", "max_abs_torque",
    "settling_time_s", "lyapunov_max_increase",
)


@dataclass
class Variant:
    label: str
    overrides: list[str]
    scenario: Scenario


def parse_vary(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["controller.kinematic=backstepping,bioinspired"]`` → [(key, [values])]."""
    out = []
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--vary {item!r}: expected key.path=a,b[,c]")
        key, vals = item.split("=", 1)
        values = [v.strip() for v in vals.split(",") if v.strip()]
        if not key.strip() or len(values) < 2:
            raise ScenarioError(f"--vary {item!r}: expected key.path=a,b[,c] with two or more "
                                "values")
        out.append((key.strip(), values))
    return out


def build_variants(spec: str, vary: Sequence[str], overrides: Sequence[str]) -> list[Variant]:
    """Every combination of the varied values, each validated before any run starts."""
    axes = parse_vary(vary)
    variants = []
    for combo in itertools.product(*[[(k, v) for v in vals] for k, vals in axes]):
        sets = [f"{k}={v}" for k, v in combo]
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in combo)
        variants.append(Variant(label, sets, load_scenario(spec, [*overrides, *sets])))
    return variants


def run_compare(variants: Sequence[Variant], runs: int, seed: int,
                progress: Callable[[str], Callable[[int, int], None] | None] | None = None,
                executor: Executor | None = None, chunk: int | None = None
                ) -> list[tuple[Variant, MonteCarlo]]:
    """Run every variant on the same derived seeds (through the chunked runner)."""
    out = []
    for v in variants:
        cb = progress(v.label) if progress is not None else None
        out.append((v, run_montecarlo(v.scenario, runs, seed, keep=min(runs, 20), progress=cb,
                                      executor=executor, chunk=chunk)))
    return out


def table_rows(results: Sequence[tuple[Variant, MonteCarlo]],
               metrics: Sequence[str] = TABLE_METRICS) -> tuple[list[str], list[list[object]]]:
    """Header and rows: one row a variant, mean (and p95) of each metric, failures."""
    header = ["variant", "runs", "failed"]
    for m in metrics:
        header += [f"{m} mean", f"{m} p95"]
    rows: list[list[object]] = []
    for v, mc in results:
        row: list[object] = [v.label, mc.summary["runs"], mc.summary["failed"]]
        for m in metrics:
            d = mc.summary["metrics"].get(m, {})
            row += [d.get("mean", float("nan")), d.get("p95", float("nan"))]
        rows.append(row)
    return header, rows
