"""paired_difference against scipy and against hand arithmetic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from diffdrive.analysis.stats import paired_difference


def test_paired_difference_matches_scipy_and_hand_arithmetic():
    rng = np.random.default_rng(3)
    base = rng.normal(1.0, 0.3, 40)
    var = base + rng.normal(-0.05, 0.02, 40)  # shares base's spread: a paired design
    var[5] = base[5]                          # one tie
    var[7] = np.nan                           # one run that never settled
    out = paired_difference(var, base)
    ok = np.isfinite(var)
    d = var[ok] - base[ok]
    n = d.size
    assert out["n"] == n == 39 and out["n_dropped"] == 1
    assert out["mean_diff"] == pytest.approx(d.sum() / n, rel=1e-12)
    half = stats.t.ppf(0.975, n - 1) * math.sqrt(((d - d.mean()) ** 2).sum() / (n - 1) / n)
    assert out["ci95"] == pytest.approx([d.mean() - half, d.mean() + half], rel=1e-12)
    lo, hi = stats.ttest_rel(var[ok], base[ok]).confidence_interval(0.95)
    assert out["ci95"] == pytest.approx([lo, hi], rel=1e-9)
    assert (out["wins"], out["losses"], out["ties"]) == (int((d < 0).sum()), int((d > 0).sum()), 1)
    assert out["wins"] + out["losses"] + out["ties"] == n
    assert out["p_value"] == pytest.approx(stats.wilcoxon(d[d != 0]).pvalue, rel=1e-12)
    welch = stats.ttest_ind(var[ok], base[ok], equal_var=False).confidence_interval(0.95)
    assert out["ci95_unpaired"] == pytest.approx([welch.low, welch.high], rel=1e-9)
    # pairing removes the shared spread: the paired interval is far narrower
    assert out["ci95"][1] - out["ci95"][0] < 0.2 * (welch.high - welch.low)
    assert out["relative"] == pytest.approx(d.mean() / base[ok].mean())


def test_identical_and_empty_samples():
    same = paired_difference(np.ones(5), np.ones(5))
    assert same["mean_diff"] == 0 and same["ties"] == 5 and same["p_value"] == 1.0
    empty = paired_difference(np.array([np.nan]), np.array([1.0]))
    assert empty["n"] == 0 and math.isnan(empty["mean_diff"])
