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
from diffdrive.estimation.loop import nees as nees_kernel
from diffdrive.logs.format import Log, LogError
from diffdrive.logs.offline import FilterRun, run_filter
from diffdrive.scenario.schema import Scenario
from diffdrive.sim import loop
from diffdrive.sim.plan import Plan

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


def smooth(run: FilterRun) -> tuple[Array, Array, Array | None, Array | None]:
    """The smoothers on what the loop's filter stored, compiled (``sim.loop.smooth_run``):
    the unscented RTS smoother (Särkkä 2008) after the UKF, the extended RTS (Särkkä 2013,
    Alg. 9.1) after the EKF, each on the filter's own motion kernel and per-step Q; in dynamic
    mode the RTS smoother of the KF on V. Returns xs (N, T+1, 3), Ps (N, T+1, 3, 3), and
    Vs (N, T+1, 2), PVs (N, T+1, 2, 2) or None."""
    assert run.plan is not None and run.inputs is not None
    plan = run.plan
    xs, Ps = np.empty_like(run.x), np.empty_like(run.P)
    dyn = run.V is not None and run.PV is not None
    V = run.V if run.V is not None else np.zeros(run.x.shape[:2] + (2,))
    PV = run.PV if run.PV is not None else np.zeros(run.x.shape[:2] + (2, 2))
    Vs, PVs = np.empty_like(V), np.empty_like(PV)
    dts = (run.dts if run.dts is not None
           else np.full(run.inputs.shape[0], plan.lp.dt))
    for i in range(run.x.shape[0]):
        lp = loop.member_params(plan.lp, plan.MP, i)
        rp = loop.replay_params_of(plan.rp, plan.RP, i)
        loop.smooth_run(lp, rp, plan.cs, run.x[i], run.P[i], run.us[i], run.Qs[i], V[i], PV[i],
                        run.inputs, dts, xs[i], Ps[i], Vs[i], PVs[i])
    return xs, Ps, (Vs if dyn else None), (PVs if dyn else None)


def _rmse(x: Array, truth: Array | None) -> float | None:
    if truth is None:
        return None
    return float(np.sqrt(np.mean(np.sum((x[:, :2] - truth[:, :2]) ** 2, axis=1))))


def _max_error(x: Array, truth: Array | None) -> float | None:
    if truth is None:
        return None
    return float(np.max(np.hypot(x[:, 0] - truth[:, 0], x[:, 1] - truth[:, 1])))


def estimate_log(log: Log, model: Scenario, noise: dict[str, Any] | None = None) -> Estimate:
    """Filter and smooth ``log`` with the model ``model`` (noise overrides as in
    :func:`~diffdrive.logs.offline.run_filter`)."""
    run = run_filter(log, model, noise, 1)
    xs, Ps, Vsm, PVsm = smooth(run)
    x, P = run.x[0], run.P[0]
    T1 = x.shape[0]
    nan = np.full(T1, np.nan)
    nees = nees_series(x, P, log.truth) if log.truth is not None else nan
    nees_s = nees_series(xs[0], Ps[0], log.truth) if log.truth is not None else nan
    V = Vs = PVs = None
    if run.V is not None and Vsm is not None and PVsm is not None:
        V, Vs, PVs = run.V[0], Vsm[0], PVsm[0]
    n_eff = effective_samples(nees) if log.truth is not None else None
    summary: dict[str, Any] = {
        "log": log.source, "model": model.name, "steps": log.steps,
        "log_likelihood": float(run.loglik[0]),
        "rmse_position_filter_m": _rmse(x, log.truth),
        "rmse_position_smoother_m": _rmse(xs[0], log.truth),
        "max_position_error_filter_m": _max_error(x, log.truth),
        "nees_mean_filter": float(np.nanmean(nees)) if log.truth is not None else None,
        "nees_mean_smoother": float(np.nanmean(nees_s)) if log.truth is not None else None,
        # the band of the time average with the series' effective sample count: one run's
        # NEES is autocorrelated, and n independent χ²₃ values would give too narrow a band
        "nees_band_95": chi2_band(3, n_eff) if n_eff is not None else None,
        "nees_effective_steps": n_eff,
        "nis": {},
        "skipped_readings": dict(log.skipped),  # column → readings not physical (docs/logs.md)
        "filter_updates": int(run.updates[0]) if run.updates is not None else None,
        "gate_rejections": int(run.rejected[0]) if run.rejected is not None else None,
        # landmark readings naming an id the model's map does not have: skipped, counted
        "unknown_landmark_readings": int(run.unknown[0]) if run.unknown is not None else None,
        "gate_recoveries": int(run.recoveries[0]) if run.recoveries is not None else None,
    }
    if run.sigma_ratio is not None and run.plan is not None:  # what the adaptive R learnt
        summary["adapted_sigma_ratio"] = adapted_summary(run.plan, run.sigma_ratio[0])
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


def adapted_summary(plan: Plan, ratio: Array) -> dict[str, float]:
    """The adaptive R's learnt σ over the model's σ at the end of the log, by sensor component
    (``pose.x``, …; loop.AD_COMPONENTS), of the sensors the filters read: the factor on every
    part of that component's σ (a range's σ_abs and σ_rel alike)."""
    from diffdrive.sim.engine import adapted_slots

    pose_level = plan.scenario.estimation.pose_filter in ("ukf", "ekf")
    return {loop.AD_COMPONENTS[j]: float(ratio[j]) for j in adapted_slots(plan.lp, pose_level)}


def landmark_positions(est: Estimate) -> Array | None:
    """(L, 2) the model's landmark map, for the figures (None without the landmark sensor)."""
    plan = est.run.plan
    lm = plan.scenario.sensors.landmarks if plan is not None else None
    if lm is None or not lm.enabled or not lm.map:
        return None
    return np.array([[r[1], r[2]] for r in lm.map], dtype=np.float64)


#: the TUM trajectory files `estimate` writes beside estimates.csv when the log has truth
TUM_FILES = {"filter": "filter.tum", "smoother": "smoother.tum", "truth": "truth.tum"}


def write_tum_files(est: Estimate, log: Log, folder: Path) -> None:
    """The filter's and the smoother's estimates and the log's truth as TUM trajectory files
    (:func:`diffdrive.datasets.tum.write_tum`; ``evo_ape tum truth.tum filter.tum``), one pose
    per row of the log at its time, so that evo's APE RMSE (no alignment) over them is the
    summary's ``rmse_position_filter_m`` / ``_smoother_m``. The log must have truth; an
    estimate that is not finite throughout (a diverged filter) is not written."""
    from diffdrive.datasets.tum import write_tum

    assert log.truth is not None
    for tag, x in (("filter", est.x), ("smoother", est.xs), ("truth", log.truth)):
        if np.isfinite(x[:, :3]).all():  # a diverged estimate has no trajectory to score
            write_tum(folder / TUM_FILES[tag], log.t, x[:, 0], x[:, 1], x[:, 2])


#: the summary's numbers that must be finite (where they exist) for an estimate to be written
FINITE_KEYS = {"log_likelihood": "log-likelihood", "rmse_position_filter_m": "filter RMSE",
               "rmse_position_smoother_m": "smoother RMSE", "nees_mean_filter": "filter NEES",
               "nees_mean_smoother": "smoother NEES"}


def check_finite(est: Estimate) -> None:
    """Raise :class:`~diffdrive.logs.format.LogError` (one line) when an output of ``est`` that
    exists is not finite: an input, a truth or a model the filter cannot follow, whose numbers
    would be written as if they meant something."""
    s = est.summary
    bad = [f"{label} {s[k]!r}" for k, label in FINITE_KEYS.items()
           if s.get(k) is not None and not np.isfinite(s[k])]
    if not np.isfinite(est.x).all() or not np.isfinite(est.xs).all():
        bad.append("the estimates")
    if bad:
        raise LogError(f"{s['log']}: the estimate with the model {s['model']} is not finite "
                       f"({', '.join(bad)}): an input, truth or model σ the filter cannot follow; "
                       "expected finite outputs, nothing written")


def write_estimate(est: Estimate, log: Log, folder: Path, figures: bool = True,
                   title: str | None = None, summary: str = "summary.json") -> None:
    """estimates.csv (filtered and smoothed means and covariances, NIS, NEES), the TUM files
    (:func:`write_tum_files`, when the log has truth), summary.json, the figures and the report
    into ``folder``."""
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
    if log.truth is not None:
        write_tum_files(est, log, folder)
    # the report's findings read an estimate's summary.json by its "study" mark
    write_json(folder / summary, {"study": "estimate", **est.summary}
               if summary == "summary.json" else est.summary)
    if figures:
        from diffdrive.viz.logs import error_figure, innovation_figure, path_figure

        path_figure(log, est, folder / "path.png", landmarks=landmark_positions(est))
        if log.truth is not None:
            error_figure(log, est, folder / "errors.png")
        innovation_figure(log, est.run, folder / "innovations.png")
        from diffdrive.report import write_report

        write_report(folder, title=title or f"diffdrive estimate: {Path(log.source).name}")
