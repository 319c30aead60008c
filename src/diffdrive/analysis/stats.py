"""Summaries of per-run metrics across a Monte Carlo batch."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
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


def summarize(metrics: dict[str, NDArray[Any]], status: NDArray[Any],
              categories: Mapping[str, Sequence[str]] | None = None) -> dict[str, Any]:
    """The ``summary.json`` of a batch: per metric statistics, run count, failures, statuses.
    A metric of ``categories`` (name → the label of each code) is counted by label instead,
    under ``categories``."""
    counts = Counter(str(s) for s in status)
    out: dict[str, Any] = {
        "runs": int(len(status)),
        "failed": int(len(status) - counts.get("ok", 0)),
        "status_counts": dict(sorted(counts.items())),
    }
    cats = categories or {}
    out["metrics"] = {k: describe(v) for k, v in metrics.items() if k not in cats}
    found = {k: dict(sorted(Counter(cats[k][int(c)] for c in v).items()))
             for k, v in metrics.items() if k in cats}
    if found:
        out["categories"] = found
    return out


def chi2_band(dof: int, runs: float, p: float = 0.95) -> tuple[float, float]:
    """Two-sided band of a run-averaged χ²(dof) statistic over ``runs`` runs:
    χ²(runs·dof) quantiles divided by runs (Bar-Shalom, Li, Kirubarajan 2001, §5.4).
    ``runs`` may be an effective count (:func:`effective_samples`) for a time average."""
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


def identical_runs(metrics: Mapping[str, NDArray[Any]]) -> bool:
    """Two or more runs, and every metric the same in all of them (NaN equal to NaN): a batch
    that no randomness reaches, whose further runs repeat the first."""
    cols = [np.asarray(v, dtype=float) for v in metrics.values()]
    if not cols or len(cols[0]) < 2:
        return False
    return all(np.array_equal(c, np.full_like(c, c[0]), equal_nan=True) for c in cols)


PAIRED_CI = "t interval on the paired differences, 95 %"
PAIRED_TEST = "Wilcoxon signed-rank, two-sided (zero differences dropped)"


def _t_interval(mean: float, se: float, dof: float) -> tuple[float, float]:
    from scipy.stats import t

    if not (dof > 0 and math.isfinite(se)):
        return (float("nan"), float("nan"))
    h = float(t.ppf(0.975, dof)) * se
    return (mean - h, mean + h)


def paired_difference(variant: NDArray[Any], baseline: NDArray[Any]) -> dict[str, Any]:
    """Run-by-run difference ``variant − baseline`` of one metric on shared seeds.

    Pairs where either value is not finite (a run that never settled) are left out and counted
    in ``n_dropped``. Every metric compared is lower-is-better, so a *win* is a run where the
    variant is lower than the baseline. Keys: n, n_dropped, mean_diff, ci95 (paired t),
    relative (mean_diff over the baseline's mean), wins, losses, ties, p_value (Wilcoxon
    signed-rank), and ci95_unpaired (Welch's t on the two samples as if independent), which
    shows what the pairing gains.
    """
    from scipy.stats import wilcoxon

    a = np.asarray(variant, dtype=float)
    b = np.asarray(baseline, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    d = a - b
    n = int(d.size)
    nan = float("nan")
    out: dict[str, Any] = {"n": n, "n_dropped": int(ok.size - n), "mean_diff": nan,
                           "ci95": [nan, nan], "relative": nan, "wins": int(np.sum(d < 0)),
                           "losses": int(np.sum(d > 0)), "ties": int(np.sum(d == 0)),
                           "p_value": nan, "ci95_unpaired": [nan, nan]}
    if n == 0:
        return out
    mean = float(d.mean())
    out["mean_diff"] = mean
    base_mean = float(b.mean())
    out["relative"] = mean / base_mean if base_mean != 0 else nan
    if n > 1:
        out["ci95"] = list(_t_interval(mean, float(d.std(ddof=1)) / math.sqrt(n), n - 1))
        va, vb = float(a.var(ddof=1)) / n, float(b.var(ddof=1)) / n
        se = math.sqrt(va + vb)
        # Welch–Satterthwaite degrees of freedom
        dof = (va + vb) ** 2 / (va**2 / (n - 1) + vb**2 / (n - 1)) if va + vb > 0 else 0.0
        out["ci95_unpaired"] = list(_t_interval(mean, se, dof))
    if np.any(d != 0):
        out["p_value"] = float(wilcoxon(d[d != 0]).pvalue)  # exact for small n without ties
    else:
        out["p_value"] = 1.0  # identical in every run: no evidence of a difference
    return out


def effective_samples(x: NDArray[Any]) -> float:
    """The effective number of independent samples in a series' mean, n / τ with τ the
    integrated autocorrelation time by Geyer's initial positive sequence (Geyer 1992, §3.3):
    τ = −1 + 2 Σ_m (ρ_2m + ρ_2m+1), summed while the pairs stay positive. A filter's NEES over
    the steps of one run is autocorrelated (errors persist), so its time average has a wider
    spread than that of n independent χ² values. x (n,); the finite values are used."""
    v = np.asarray(x, dtype=float)
    v = v[np.isfinite(v)]
    n = v.size
    if n < 4:
        return float(max(n, 1))
    d = v - v.mean()
    var = float(d @ d) / n
    if var <= 0.0:
        return float(n)
    f = np.fft.rfft(d, 2 * n)  # autocovariances by FFT, zero-padded: no wrap-around
    acov = np.fft.irfft(f * np.conj(f))[:n] / n
    rho = acov / var
    tau = -1.0
    for m in range(n // 2):
        pair = rho[2 * m] + rho[2 * m + 1]
        if pair <= 0.0:
            break
        tau += 2.0 * pair
    return float(min(max(n / max(tau, 1e-12), 1.0), n))
