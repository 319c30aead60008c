"""Can `fit` learn this setup's noise? Logs recorded with known noise, each fitted alone from
guesses off by a factor, then the fitted filter's consistency on fresh logs (the filter
fitted.toml would give: the median of :func:`~diffdrive.logs.fit.written_values`).

The study behind issue 14's "done when" (``benchmarks/fit_recovery.py`` runs it on
pset-trial-5; ``tests/logs/test_recovery.py`` checks it): for each parameter, the median of
the per-log estimates against the truth and how many 95 % intervals cover it; then the filter
with the median fit on fresh logs, its ensemble-average NEES per step against the χ² band of
that many logs (Bar-Shalom, Li, Kirubarajan 2001, §5.4; `analysis.stats.chi2_band`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.stats import chi2_band
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.fit import FitResult, fit_noise, fitted_overrides, written_values
from diffdrive.logs.offline import scenario_noise
from diffdrive.logs.record import record_log
from diffdrive.scenario.loader import set_key
from diffdrive.scenario.schema import Scenario

Array = NDArray[np.float64]


@dataclass
class Recovery:
    """truth, median (p,) σ's; covering (p,) intervals covering the truth, of ``logs``;
    open (p,) fits whose interval stayed open on a side; fits the per-log results; nees_avg
    (T+1,) the fresh logs' ensemble-average NEES per step, nees_band (T+1, 2) its 95 % band
    for the logs that reached the step."""

    names: list[str]
    truth: Array
    median: Array
    covering: NDArray[np.int64]
    open: NDArray[np.int64]
    fits: list[FitResult]
    nees_avg: Array
    nees_band: Array
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def median_rel_error(self) -> Array:
        return np.asarray(self.median / self.truth - 1.0)

    @property
    def nees_inside(self) -> float:
        """The share of steps whose ensemble-average NEES lies in its 95 % band."""
        ok = np.isfinite(self.nees_avg)
        v, b = self.nees_avg[ok], self.nees_band[ok]
        return float(np.mean((v >= b[:, 0]) & (v <= b[:, 1]))) if v.size else float("nan")

    def summary(self) -> dict[str, Any]:
        return {
            "logs": len(self.fits),
            "params": {n: {"truth": float(t), "median": float(m), "median_rel_error": float(e),
                           "intervals_covering": int(c), "intervals_open": int(o)}
                       for n, t, m, e, c, o in zip(self.names, self.truth, self.median,
                                                   self.median_rel_error, self.covering,
                                                   self.open, strict=True)},
            "median_correlation": {
                f"{a},{b}": float(np.median([f.cov[i, j] / np.sqrt(f.cov[i, i] * f.cov[j, j])
                                             for f in self.fits]))
                for i, a in enumerate(self.names) for j, b in enumerate(self.names) if i < j},
            "fresh_nees_mean": float(np.nanmean(self.nees_avg)),
            "fresh_nees_steps_inside_band": self.nees_inside,
            **self.extra,
        }


def recovery_study(scenario: Scenario, params: list[str], *, logs: int = 10,
                   fresh: int = 10, scale: float = 10.0, seed: int = 1000,
                   **fit_options: Any) -> Recovery:
    """Record ``logs`` runs of ``scenario`` (seeds ``seed`` …), fit ``params`` on each alone
    from ``scale`` × the truth, then run the filter with the median fit on ``fresh`` new logs
    (seeds ``seed + 4000`` …). ``fit_options`` go to :func:`fit_noise`."""
    truth_d = scenario_noise(scenario)
    truth = np.array([truth_d[n] for n in params])
    start = {n: truth_d[n] * scale for n in params}
    fits = [fit_noise(record_log(scenario, seed + i), scenario, params, start, **fit_options)
            for i in range(logs)]
    vals = np.array([f.value for f in fits])
    covering = np.array([sum(f.lower[j] <= truth[j] <= f.upper[j] for f in fits)
                         for j in range(len(params))])
    opened = np.array([sum(bool(f.extra.get("interval_open", [""] * len(params))[j])
                           for f in fits) for j in range(len(params))])
    median = np.median(vals, axis=0)
    # the fresh logs' filter is the one fitted.toml would give: the written values' median
    written = np.median([written_values(f, truth_d) for f in fits], axis=0)
    med = FitResult(list(params), written, written, written, np.log(written),
                    np.zeros((len(params),) * 2), 0.0, truth)
    data = scenario.model_dump()
    for k, v in fitted_overrides(med, scenario).items():
        set_key(data, k, v)
    fitted = Scenario.model_validate(data)
    T1 = scenario.steps + 1
    nees = np.full((fresh, T1), np.nan)
    for i in range(fresh):
        e = estimate_log(record_log(scenario, seed + 4000 + i), fitted).nees
        nees[i, :e.size] = e  # a log whose robot left the arena is shorter
    nees[:, 0] = np.nan  # the initial estimate is not a filter output
    count = np.sum(np.isfinite(nees), axis=0)
    avg = np.full(T1, np.nan)
    band = np.full((T1, 2), np.nan)
    for step in np.flatnonzero(count):
        avg[step] = np.nanmean(nees[:, step])
        band[step] = chi2_band(3, int(count[step]))
    return Recovery(list(params), truth, median, covering, opened, fits, avg, band)


#: pset-trial-5 with noise each of the four fitted parameters contributes to: motor 0.2 rad/s,
#: slip 10 %, heading 1°, ranges 3 % (the preset's own motor noise, 5 % of 130 rpm, swamps its
#: slip and its 0.1° heading sensor: docs/logs.md, "What a log cannot tell")
IDENTIFIABLE_PSET = (
    "robot.wheel_rate_noise_std=0.2", "estimation.wheel_rate_noise_std=0.2",
    "robot.slip_std=0.1", "estimation.slip_std=0.1",
    "sensors.heading.sigma=0.017453292519943295",
)
