"""The problem set's study: a UKF for a small robot in a walled arena, in five noise trials.

Each trial is a shipped scenario, ``pset-trial-1`` … ``pset-trial-5`` (docs/presets.md): the
`ucla-pset` robot drives the open-loop spiral (right wheel 5 rad/s, left ramped from 0 to
4.75 rad/s over 10 s) in the 500 mm × 750 mm arena, and a UKF on the pose uses two range
finders (forward and right) and the IMU heading, with the commanded wheel rates as its input.
The process noise enters through the wheel rates, (u + w_m)(1 + w_s), so the UKF is the
augmented one (Wan & van der Merwe 2000). The EKF runs beside it on the same seeds, hence the
same truth and the same measurements (the loop is open, and every random column is drawn
whatever the filter).

The filter assumes the full noise model in every trial while the simulation switches sources
on and off, so only trial 5 is matched; in the others the NEES falls below the χ² band (the
filter is conservative), which the summary says.

This module is a thin layer over :func:`diffdrive.sim.engine.simulate`: it runs the presets
and turns their trajectories into the study's tables.

Defects of the write-up's code that are not reproduced here: an element-wise square root in
place of a matrix square root; a sigma-point spread that never updates; process noise added
twice; measurements simulated from the filter's prediction; ranges scaled by 1e-3 twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.stats import chi2_band
from diffdrive.angles import wrap_angle
from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.build import build_arena
from diffdrive.sim.engine import Result, simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies.pset_bound import (
    PF_OPTIONS,
    PF_PARTICLES,
    reference_summary,
    run_pf,
    trial_bound,
)

Array = NDArray[np.float64]

TRIALS: dict[int, str] = {
    1: "initial-state uncertainty only",
    2: "process noise only (motor 5 % of 130 rpm, 5 % slip)",
    3: "sensor noise only",
    4: "initial uncertainty and sensor noise",
    5: "all three",
}
FILTERS = ("ukf", "ekf")
# the write-up's headline: every position error under 20 mm once the filter has settled
HEADLINE_AFTER_S = 1.0
HEADLINE_M = 0.020


@dataclass
class FilterTrace:
    """One filter over one trial: estimates and covariances, (T+1, N, 3) and (T+1, N, 3, 3)."""

    x: Array
    P: Array
    repairs: NDArray[np.int64]
    nees: Array  # (T+1, N)


@dataclass
class TrialResult:
    trial: int
    scenario: Scenario
    truth: Array  # (T+1, N, 3)
    t: Array  # (T+1,)
    filters: dict[str, FilterTrace]
    left_arena: NDArray[np.bool_]  # (N,) runs whose robot left the arena
    alive: NDArray[np.bool_]  # (T+1, N) still inside at step k
    results: dict[str, Result] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)


def trial_scenario(trial: int, overrides: Sequence[str] = ()) -> Scenario:
    """The preset of a trial, with overrides."""
    return load_scenario(f"pset-trial-{trial}", list(overrides))


def _trace(res: Result) -> FilterTrace:
    tr = res.trajectories
    N = res.n
    P = np.zeros((tr["P_xx"].shape[0], N, 3, 3))
    for (a, b), ch in {(0, 0): "P_xx", (1, 1): "P_yy", (2, 2): "P_thth", (0, 1): "P_xy",
                       (0, 2): "P_xtheta", (1, 2): "P_ytheta"}.items():
        P[:, :, a, b] = tr[ch]
        P[:, :, b, a] = tr[ch]
    x = np.stack([tr["x_hat"], tr["y_hat"], tr["theta_hat"]], axis=-1)
    return FilterTrace(x, P, res.metrics["covariance_repairs"].astype(np.int64), tr["nees"])


def run_trial(trial: int, runs: int, seed: int | None = None,
              overrides: Sequence[str] = (), particles: int = PF_PARTICLES) -> TrialResult:
    """One trial: N Monte Carlo runs of the preset, once per filter, on the same seeds; then
    the references on the same truths and readings (studies.pset_bound): the particle filter
    with ``particles`` per run (0: none) as ``filters["pf"]``, and the PCRLB as
    ``extras["bound"]`` (None where the trial's true system leaves nothing to estimate)."""
    s = trial_scenario(trial, overrides)
    seeds = derive_seeds(s.seed if seed is None else seed, runs)
    results = {f: simulate(s.model_copy(update={"estimation": s.estimation.model_copy(
        update={"pose_filter": f})}), seeds=seeds, keep=runs) for f in FILTERS}
    first = results[FILTERS[0]]
    tr = first.trajectories
    truth = np.stack([tr["x"], tr["y"], tr["theta"]], axis=-1)
    T = s.steps
    k = np.arange(T + 1)[:, None]
    end = first.end_step[None, :]
    alive = (end < 0) | (k < end)
    left = first.status == "left_arena"
    arena = build_arena(s)
    assert arena is not None
    traces = {f: _trace(r) for f, r in results.items()}
    extras: dict[str, Any] = {"walls": arena.vertices, "bound": trial_bound(s, truth)}
    if particles > 0:
        pf = run_pf(s, seeds, truth, particles, **PF_OPTIONS)
        traces["pf"] = FilterTrace(pf["x"], pf["P"], np.zeros(runs, np.int64), pf["nees"])
        extras["pf"] = {"particles": particles, "seconds": pf["seconds"], **PF_OPTIONS,
                        **{c: int(pf[c].sum()) for c in ("resamples", "collapses",
                                                          "zero_weights")}}
    return TrialResult(trial, s, truth, tr["t"][:, 0], traces, left.astype(bool), alive,
                       results, extras)


def nees_bounds(dof: int, runs: int, p: float = 0.95) -> tuple[float, float]:
    """The χ² band of a run-averaged NEES (:func:`diffdrive.analysis.stats.chi2_band`)."""
    return chi2_band(dof, runs, p)


def filter_summary(tr: TrialResult, name: str) -> dict[str, Any]:
    """Per component: RMSE, max |error|, mean NEES and its bounds; and the pose NEES."""
    f = tr.filters[name]
    err = f.x - tr.truth
    err[..., 2] = wrap_angle(err[..., 2])
    # steps after the first update, while the robot is inside the arena
    a = tr.alive[1:]
    N = int(a[-1].sum()) if a[-1].any() else 1
    k1 = (tr.t >= HEADLINE_AFTER_S)[:, None] & tr.alive
    out: dict[str, Any] = {}
    lo1, hi1 = nees_bounds(1, N)
    for i, comp in enumerate(("x", "y", "theta")):
        e = err[1:, :, i][a]
        var = f.P[1:, :, i, i][a]
        out[comp] = {"rmse": float(np.sqrt(np.mean(e**2))), "max_abs": float(np.abs(e).max()),
                     "nees_mean": float(np.mean(e**2 / var)), "nees_bounds_95": [lo1, hi1]}
    nees3 = f.nees[1:]
    lo3, hi3 = nees_bounds(3, N)
    avg = np.where(a, nees3, 0.0).sum(axis=1) / np.maximum(a.sum(axis=1), 1)
    mean3 = float(nees3[a].mean())
    pos = np.hypot(err[..., 0], err[..., 1])
    out["pose"] = {
        "nees_mean": mean3, "nees_bounds_95": [lo3, hi3],
        "steps_inside_bounds": float(np.mean((avg >= lo3) & (avg <= hi3))),
        "verdict": _verdict(mean3, lo3, hi3),
    }
    out["max_position_error_after_1s_m"] = float(pos[k1].max())
    out["rmse_position_m"] = float(np.sqrt(np.mean(pos[1:][a] ** 2)))
    out["covariance_repairs"] = int(f.repairs.sum())
    return out


def _verdict(mean: float, lo: float, hi: float) -> str:
    if mean < lo:
        return "conservative (NEES below the band: the filter assumes more noise than is there)"
    if mean > hi:
        return "optimistic (NEES above the band: the filter trusts itself too much)"
    return "consistent (NEES inside the band)"


def run_study(runs: int = 50, seed: int | None = None, trials: Sequence[int] = (1, 2, 3, 4, 5),
              overrides: Sequence[str] = (), particles: int = PF_PARTICLES
              ) -> tuple[dict[str, Any], dict[int, TrialResult]]:
    """All trials; returns (summary keyed by trial, raw results)."""
    results = {t: run_trial(t, runs, seed, overrides, particles) for t in trials}
    summary: dict[str, Any] = {"study": "pset-trials", "runs": runs, "seed": seed, "scenarios": {
        str(t): f"pset-trial-{t}" for t in trials}, "trials": {}}
    for t, tr in results.items():
        summary["trials"][str(t)] = {
            "description": TRIALS[t],
            "left_arena": int(tr.left_arena.sum()),
            **{f: filter_summary(tr, f) for f in tr.filters},
            "reference": {**reference_summary(
                tr.scenario, tr.truth, tr.alive, {f: v.x for f, v in tr.filters.items()},
                tr.extras["bound"]), "pf": tr.extras.get("pf")},
        }
    ukf_max = max(v["ukf"]["max_position_error_after_1s_m"] for v in summary["trials"].values())
    summary["headline"] = {
        "ukf_max_position_error_after_1s_m": ukf_max,
        "below_20mm_in_every_run": bool(ukf_max < HEADLINE_M),
        "claim_m": HEADLINE_M, "after_s": HEADLINE_AFTER_S,
    }
    return summary, results
