"""`diffdrive estimate`: the offline filter over a log, then the smoother (URTS after the pose
UKF, extended RTS after the EKF, each on the filter's own model), with NIS per sensor, NEES
where the log has truth, figures and a report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.stats import chi2_band, effective_samples
from diffdrive.angles import wrap_angle
from diffdrive.estimation import (
    angle_residual,
    circular_mean,
    erts_smoother,
    rts_smoother,
    urts_smoother,
)
from diffdrive.estimation.loop import nees as nees_kernel
from diffdrive.logs.format import Log
from diffdrive.logs.offline import FilterRun, ekf_model, fx_arc, fx_euler, run_filter
from diffdrive.scenario.schema import Scenario

Array = NDArray[np.float64]


@dataclass
class Estimate:
    """x, P (T+1, 3[, 3]) filtered; xs, Ps smoothed; nees, nees_s (T+1,) (NaN without truth);
    run: the :class:`FilterRun` (NIS per sensor, innovations); summary: the numbers."""

    x: Array
    P: Array
    xs: Array
    Ps: Array
    nees: Array
    nees_s: Array
    run: FilterRun
    summary: dict[str, Any]
    V: Array | None = None  #: (T+1, 2) the velocity KF's estimate (dynamic mode)
    Vs: Array | None = None  #: (T+1, 2) its RTS smoothing
    PVs: Array | None = None  #: (T+1, 2, 2)


def nees_series(x: Array, P: Array, truth: Array) -> Array:
    """eᵀP⁻¹e per row, e = (x̂ − x, ŷ − y, wrap(θ̂ − θ)), by the loop's NEES kernel."""
    L, tmp = np.zeros((3, 3)), np.zeros((3, 3))
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        e = np.ascontiguousarray(x[k] - truth[k, :3])
        e[2] = wrap_angle(e[2])
        out[k] = nees_kernel(e, np.ascontiguousarray(P[k]), 3, L, tmp)
    return out


def smooth(run: FilterRun) -> tuple[Array, Array]:
    """The pose smoother on the filter's own per-step model: the URTS smoother (Särkkä 2008)
    after the UKF, the extended RTS (Särkkä 2013, Alg. 9.1) after the EKF.
    Returns (N, T+1, 3), (N, T+1, 3, 3)."""
    if run.ekf:
        f, F = ekf_model(run.kinematic, run.dt)
        r = erts_smoother(run.x, run.P, f, F, run.Qs, run.us, residual_x=angle_residual(2))
    else:
        r = urts_smoother(run.x, run.P, fx_arc if run.kinematic else fx_euler, run.points,
                          run.dt, run.Qs, run.us, x_mean_fn=circular_mean(2),
                          residual_x=angle_residual(2))
    return r.x, r.P


def _rmse(x: Array, truth: Array | None) -> float | None:
    if truth is None:
        return None
    return float(np.sqrt(np.mean(np.sum((x[:, :2] - truth[:, :2]) ** 2, axis=1))))


def estimate_log(log: Log, model: Scenario, noise: dict[str, Any] | None = None) -> Estimate:
    """Filter and smooth ``log`` with the model ``model`` (noise overrides as in
    :func:`~diffdrive.logs.offline.run_filter`)."""
    run = run_filter(log, model, noise, 1)
    xs, Ps = smooth(run)
    x, P = run.x[0], run.P[0]
    T1 = x.shape[0]
    nan = np.full(T1, np.nan)
    nees = nees_series(x, P, log.truth) if log.truth is not None else nan
    nees_s = nees_series(xs[0], Ps[0], log.truth) if log.truth is not None else nan
    V = Vs = PVs = None
    if run.V is not None and run.PV is not None:
        # RTS (1965) on the velocity KF: V' = V + BV τ_k, so Fs = I, Bs = BV, us[k] = τ_{k−1}
        us = np.vstack([np.zeros((1, 2)), np.nan_to_num(log.inputs[:-1])])
        rv = rts_smoother(run.V[0], run.PV[0], np.eye(2), run.QV[0] if run.QV is not None
                          else 0.0, run.BV, us)
        V, Vs, PVs = run.V[0], rv.x, rv.P
    n_eff = effective_samples(nees) if log.truth is not None else None
    summary: dict[str, Any] = {
        "log": log.source, "model": model.name, "steps": log.steps,
        "log_likelihood": float(run.loglik[0]),
        "rmse_position_filter_m": _rmse(x, log.truth),
        "rmse_position_smoother_m": _rmse(xs[0], log.truth),
        "nees_mean_filter": float(np.nanmean(nees)) if log.truth is not None else None,
        "nees_mean_smoother": float(np.nanmean(nees_s)) if log.truth is not None else None,
        # the band of the time average with the series' effective sample count: one run's
        # NEES is autocorrelated, and n independent χ²₃ values would give too narrow a band
        "nees_band_95": chi2_band(3, n_eff) if n_eff is not None else None,
        "nees_effective_steps": n_eff,
        "nis": {},
    }
    if V is not None and Vs is not None and log.truth is not None:
        for tag, a in (("filter", V), ("smoother", Vs)):
            summary[f"rmse_v_{tag}_mps"] = float(np.sqrt(np.mean((a[:, 0] - log.truth[:, 3])
                                                                  ** 2)))
    for kind, v in run.nis.items():
        ok = np.isfinite(v[0])
        dof = int(run.dof[kind][0][ok].mean()) if ok.any() else 0
        summary["nis"][kind] = {"updates": int(ok.sum()),
                                "mean": float(v[0][ok].mean()) if ok.any() else None,
                                "mean_dof": float(run.dof[kind][0][ok].mean()) if ok.any()
                                else None,
                                "band_95": chi2_band(max(dof, 1),
                                                     effective_samples(v[0][ok]))}
    return Estimate(x, P, xs[0], Ps[0], nees, nees_s, run, summary, V, Vs, PVs)


def write_estimate(est: Estimate, log: Log, folder: Path, figures: bool = True,
                   title: str | None = None, summary: str = "summary.json") -> None:
    """estimates.csv (filtered and smoothed means and covariances, NIS, NEES), summary.json,
    the figures and the report into ``folder``."""
    from diffdrive.sim.output import write_csv, write_json

    cols: dict[str, Any] = {"t": log.t}
    for tag, x, P in (("filter", est.x, est.P), ("smoother", est.xs, est.Ps)):
        for j, n in enumerate(("x", "y", "theta")):
            cols[f"{tag}.{n}"] = x[:, j]
        for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
            cols[f"{tag}.P{a}{b}"] = P[:, a, b]
    if est.V is not None and est.Vs is not None:
        for tag, vel in (("filter", est.V), ("smoother", est.Vs)):
            cols[f"{tag}.v"], cols[f"{tag}.omega"] = vel[:, 0], vel[:, 1]
    for kind, v in est.run.nis.items():
        cols[f"nis.{kind}"] = v[0]
    if log.truth is not None:
        cols["nees.filter"], cols["nees.smoother"] = est.nees, est.nees_s
    write_csv(folder / "estimates.csv", cols)
    # the report's findings read an estimate's summary.json by its "study" mark
    write_json(folder / summary, {"study": "estimate", **est.summary}
               if summary == "summary.json" else est.summary)
    if figures:
        from diffdrive.viz.logs import innovation_figure, path_figure

        path_figure(log, est, folder / "path.png")
        innovation_figure(log, est.run, folder / "innovations.png")
        from diffdrive.report import write_report

        write_report(folder, title=title or f"diffdrive estimate: {Path(log.source).name}")
