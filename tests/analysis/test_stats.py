"""analysis.stats: the effective sample count of a series, and the NEES band it gives one log."""

import numpy as np
import pytest


def test_effective_samples_of_an_ar1_series_is_its_closed_form() -> None:
    """AR(1) with coefficient ρ: τ = (1 + ρ)/(1 − ρ), so n_eff = n (1 − ρ)/(1 + ρ); white
    noise: n."""
    from diffdrive.analysis.stats import effective_samples

    g = np.random.default_rng(11)
    n = 40_000
    for rho in (0.0, 0.5, 0.8):
        e = g.standard_normal(n)
        x = np.empty(n)
        x[0] = e[0]
        for k in range(1, n):
            x[k] = rho * x[k - 1] + np.sqrt(1 - rho ** 2) * e[k]
        want = n * (1 - rho) / (1 + rho)
        assert abs(effective_samples(x) / want - 1) < 0.12, (rho, effective_samples(x), want)


@pytest.mark.slow
def test_the_nees_band_of_one_log_covers_a_consistent_filter() -> None:
    """The filter with the logs' true noise: over 20 pset-trial-5 logs, its time-averaged NEES
    lies in the effective-sample band of its own log in 14 (30 of 40 on other seeds), where
    the band with the steps counted as independent holds 5 (17 of 40). Still short of the
    nominal 95 %: τ estimated from 100 autocorrelated steps is biased low."""
    from diffdrive.analysis.stats import chi2_band
    from diffdrive.logs.estimate import estimate_log
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    s = load_scenario("pset-trial-5")
    inside = naive = 0
    for seed in range(40, 60):
        e = estimate_log(record_log(s, seed), s)
        m, (lo, hi) = e.summary["nees_mean_filter"], e.summary["nees_band_95"]
        inside += lo <= m <= hi
        a, b = chi2_band(3, e.nees.size)
        naive += a <= m <= b
    assert inside >= 13, (inside, naive)
    assert naive + 5 <= inside
