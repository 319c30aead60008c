"""Compare variants of a scenario on the same seeds (common random numbers), and say by how
much they differ: per-metric paired differences against a baseline variant."""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from diffdrive.analysis.stats import PAIRED_CI, PAIRED_TEST, paired_difference
from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.studies.montecarlo import MonteCarlo, run_montecarlo

# The metrics shown side by side and paired (every metric is in each variant's summary.json).
# All are lower-is-better, which is what a paired "win" means.
TABLE_METRICS = (
    "final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd", "max_abs_torque",
    "settling_time_s", "lyapunov_max_increase",
)


@dataclass
class Variant:
    label: str            # what a reader sees: "bioinspired", "KF+UKF feedback", "C3 = 2"
    overrides: list[str]  # what was set: ["controller.kinematic=bioinspired"]
    scenario: Scenario

    @property
    def slug(self) -> str:
        """A folder name: ``kinematic-bioinspired``."""
        parts = [s.split(".")[-1] for s in self.overrides]
        return re.sub(r"[^A-Za-z0-9_.-]+", "-", "_".join(parts)).strip("-").lower() or "base"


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


def feedback_label(scn: Scenario) -> str:
    """What the controller was fed: the truth or the filters' estimates."""
    if not scn.estimation.enabled:
        return "true-state feedback"
    return f"KF+{scn.estimation.pose_filter.upper()} feedback"


def value_label(key: str, value: str, scn: Scenario) -> str:
    """A varied value as a reader would name it (never ``key=value``)."""
    if key == "controller.kinematic":
        return value
    if key == "estimation.enabled":
        return feedback_label(scn)
    if key == "estimation.pose_filter":
        return value.upper()
    return f"{key.split('.')[-1]} = {value}"


def disturbances(scn: Scenario) -> str:
    """The plant's noise that is on, in words ("torque noise σ 0.5 N m, slip σ 2 %")."""
    r = scn.robot
    on = []
    if r.torque_noise_std > 0 and r.mode == "dynamic":
        on.append(f"torque noise σ {r.torque_noise_std:g} N m")
    if r.slip_std > 0:
        on.append(f"slip σ {r.slip_std * 100:g} %")
    if r.wheel_rate_noise_std > 0 and r.mode == "kinematic":
        on.append(f"motor noise σ {r.wheel_rate_noise_std:g} rad/s")
    return ", ".join(on) if on else "no plant noise"


def build_variants(spec: str, vary: Sequence[str], overrides: Sequence[str]) -> list[Variant]:
    """Every combination of the varied values, each validated before any run starts."""
    axes = parse_vary(vary)
    variants = []
    for combo in itertools.product(*[[(k, v) for v in vals] for k, vals in axes]):
        sets = [f"{k}={v}" for k, v in combo]
        scn = load_scenario(spec, [*overrides, *sets])
        label = ", ".join(value_label(k, v, scn) for k, v in combo)
        variants.append(Variant(label, sets, scn))
    labels = [v.label for v in variants]
    for v in variants:  # two values that read the same (true, True): say what was set
        if labels.count(v.label) > 1:
            v.label = " ".join(s.replace("=", " = ") for s in v.overrides)
    return variants


def pick_baseline(variants: Sequence[Variant], name: str | None) -> int:
    """The index of the baseline variant: the first by default, else the one ``name`` names
    by its label, its setting (``controller.kinematic=backstepping`` or
    ``kinematic=backstepping``) or its value alone (``backstepping``)."""
    if name is None:
        return 0
    want = name.strip().lower()
    hits = []
    for i, v in enumerate(variants):
        names = {v.label.lower(), ",".join(v.overrides).lower(),
                 ",".join(s.split(".")[-1] for s in v.overrides).lower(),
                 ",".join(s.split("=", 1)[1] for s in v.overrides).lower()}
        if want in names:
            hits.append(i)
    if len(hits) != 1:
        known = "; ".join(v.label for v in variants)
        why = "no such variant" if not hits else "names more than one variant"
        raise ScenarioError(f"--baseline {name!r}: {why} (variants: {known})")
    return hits[0]


def run_compare(variants: Sequence[Variant], runs: int, seed: int,
                progress: Callable[[str], Callable[[int], None] | None] | None = None
                ) -> list[tuple[Variant, MonteCarlo]]:
    """Run every variant on the same derived seeds."""
    out = []
    for v in variants:
        cb = progress(v.label) if progress is not None else None
        out.append((v, run_montecarlo(v.scenario, runs, seed, keep=min(runs, 20), progress=cb)))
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


def paired_table(results: Sequence[tuple[Variant, MonteCarlo]], baseline: int = 0,
                 metrics: Sequence[str] = TABLE_METRICS) -> dict[str, Any]:
    """Each other variant minus the baseline, run by run on the shared seeds, per metric.

    Returns {"baseline", "ci", "test", "difference", "rows": [{"variant", "metric", **stats}]}
    with the statistics of :func:`diffdrive.analysis.stats.paired_difference`.
    """
    base_v, base_mc = results[baseline]
    rows = []
    for i, (v, mc) in enumerate(results):
        if i == baseline:
            continue
        if list(mc.result.seeds) != list(base_mc.result.seeds):
            raise ValueError(f"{v.label} and {base_v.label} did not run on the same seeds")
        for m in metrics:
            if m in mc.result.metrics and m in base_mc.result.metrics:
                rows.append({"variant": v.label, "metric": m,
                             **paired_difference(mc.result.metrics[m],
                                                 base_mc.result.metrics[m])})
    return {"baseline": base_v.label, "ci": PAIRED_CI, "test": PAIRED_TEST,
            "difference": "variant − baseline, run by run on the same seeds; lower is better, "
                          "a win is a run where the variant is lower",
            "rows": rows}
