"""Summaries of per-run metrics across a Monte Carlo batch."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from numpy.typing import NDArray


def describe(values: NDArray[Any]) -> dict[str, float]:
    """mean, std, p5, p50, p95, max of the finite values (NaN where there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {k: float("nan") for k in ("mean", "std", "p5", "p50", "p95", "max")}
    p5, p50, p95 = np.percentile(v, [5.0, 50.0, 95.0])
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "p5": float(p5), "p50": float(p50), "p95": float(p95), "max": float(v.max())}


def summarize(metrics: dict[str, NDArray[Any]], status: NDArray[Any]) -> dict[str, Any]:
    """The ``summary.json`` of a batch: per metric statistics, run count, failures, statuses."""
    counts = Counter(str(s) for s in status)
    out: dict[str, Any] = {
        "runs": int(len(status)),
        "failed": int(len(status) - counts.get("ok", 0)),
        "status_counts": dict(sorted(counts.items())),
    }
    out["metrics"] = {k: describe(v) for k, v in metrics.items()}
    return out


def chi2_band(dof: int, runs: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided band of a run-averaged χ²(dof) statistic over ``runs`` runs:
    χ²(runs·dof) quantiles divided by runs (Bar-Shalom, Li, Kirubarajan 2001, §5.4)."""
    from scipy.stats import chi2

    a = (1.0 - p) / 2.0
    return (float(chi2.ppf(a, runs * dof) / runs), float(chi2.ppf(1.0 - a, runs * dof) / runs))


def consistency_summary(c: dict[str, Any]) -> dict[str, Any]:
    """Mean NEES and NIS, their 95 % bands, and the share of steps inside them."""
    out: dict[str, Any] = {"runs": c["runs"]}
    for key, dof in (("nees", c["nees_dof"]), ("nis", c["nis_dof"])):
        v = np.asarray(c[f"{key}_avg"], dtype=float)
        v = v[np.isfinite(v)]
        lo, hi = chi2_band(dof, max(c["runs"], 1))
        out[key] = {"dof": dof, "mean": float(v.mean()) if v.size else float("nan"),
                    "band_95": [lo, hi],
                    "steps_inside": float(np.mean((v >= lo) & (v <= hi))) if v.size else 0.0}
    return out
