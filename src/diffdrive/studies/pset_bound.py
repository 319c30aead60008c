"""The problem-set study's references: the particle filter and the PCRLB on each trial.

Both are computed on the truths the loop simulated for the UKF and the EKF (the loop is open,
so the truth does not depend on the filter), and the particle filter reads the very readings
those filters read: they are regenerated from each member's random stream (docs/step.md: row k
of member i's normals holds the noise of the readings at step k + 1) through the sensor
classes, which call the loop's sensor kernels. The comparison is therefore paired: same
truth, same readings, only the filter differs.

The PCRLB is that of the *true* system of the trial (its simulated noise; the filters assume
the full noise model in every trial). In trials 1–3 the true system leaves nothing to
estimate (noise-free readings, or a known start without process noise): the bound is 0 and an
efficiency is not defined.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.pcrlb import PoseBound, efficiency, pose_pcrlb
from diffdrive.angles import wrap_angle
from diffdrive.components import MeasurementModel
from diffdrive.estimation.loop import nees as loop_nees
from diffdrive.models.kinematics import body_to_wheels, clip
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors import kernels as sk
from diffdrive.sensors.kernels import HEADING, RANGES, RangeParams
from diffdrive.sensors.models import sensor_models
from diffdrive.sim.build import build_reference, loop_params, noise_dim, robot_params
from diffdrive.sim.noise import INITIAL_DIM, NoiseStream
from diffdrive.sim.plan import start_of

Array = NDArray[np.float64]
PF_PARTICLES = 2000
# the study's particle filter: SIR with systematic resampling at ESS < M/2, the heading
# reading's locally optimal proposal (the 0.1° heading is 10–20 times narrower than a step's
# heading noise), and progressive correction for the range readings much narrower than the
# prior (the first ones)
PF_OPTIONS: dict[str, Any] = {"tempering": True, "proposal": "heading"}


def commanded_rates(s: Scenario) -> Array:
    """(T, 2) the open-loop command's wheel rates (φ̇_L, φ̇_R) after the limit, steps k → k+1
    (docs/step.md step 7, feedforward)."""
    p = robot_params(s)
    ref = build_reference(s)(np.arange(s.steps) * s.dt)
    return clip(body_to_wheels(np.column_stack([ref.v, ref.omega]), p), p.wheel_rate_max)


def _model(s: Scenario, kind: str) -> MeasurementModel:
    """The pose filters' model of one sensor: the loop's own (diffdrive.sensors.models), with
    the filter's assumed σ's."""
    lp, cs = loop_params(s, robot_params(s), False, 1, 0)
    m = sensor_models(lp, cs)[kind]
    return MeasurementModel(kind, m.dim, m.h, m.sigma, m.angular, m.max_range)


def range_model(s: Scenario) -> MeasurementModel:
    """The range finders: the loop's ray cast from poses (a point outside the walls ranged from
    just inside), σ(ρ) = max(hypot(σ_abs, σ_rel ρ), MIN_STD)."""
    return _model(s, "ranges")


def heading_model(s: Scenario) -> MeasurementModel:
    """The heading: h = θ, the filter's assumed σ."""
    return _model(s, "heading")


def readings(s: Scenario, seeds: list[int], truth: Array) -> dict[str, Array]:
    """The readings the loop's filters used, regenerated from the loop's measurement models
    and its noise stream: {"heading": (T+1, N, 1), "ranges": (T+1, N, B)} (row 0 unused),
    "e0": (N, 8) the initial normals."""
    lp, cs = loop_params(s, robot_params(s), False, 1, 0)
    T, N = s.steps, len(seeds)
    stream = NoiseStream(seeds, noise_dim(s), T + 1)
    hs, rs = lp.sensors[HEADING], lp.sensors[RANGES]
    rp = lp.rng
    models = sensor_models(lp, cs)
    B = int(cs.beams.shape[0])
    zh = np.zeros((T + 1, N, 1))
    zr = np.zeros((T + 1, N, B))
    for k in range(T):
        row = stream.step()
        zh[k + 1] = wrap_angle(models["heading"].h(truth[k + 1])
                               + hs.sigma0 * row[:, hs.noise_col:hs.noise_col + 1])
        rho = np.ascontiguousarray(models["ranges"].h(truth[k + 1])).reshape(-1)
        eps = np.ascontiguousarray(row[:, rs.noise_col:rs.noise_col + B]).reshape(-1)
        out = np.empty_like(rho)
        sk.range_readings(rho, eps, rp.sigma_abs, rp.sigma_rel, rp.max_range, out)
        zr[k + 1] = out.reshape(N, B)
    return {"heading": zh, "ranges": zr, "e0": np.asarray(stream.initial[:, :INITIAL_DIM])}


def initial_estimate(s: Scenario, e0: Array) -> tuple[Array, Array]:
    """(x̂0 (N, 3), P0 (3, 3)) as the loop sets them (docs/step.md, initial conditions)."""
    pn, err, P0 = start_of(s)
    return pn + e0[:, 3:6] * err, P0


def run_pf(s: Scenario, seeds: list[int], truth: Array, particles: int = PF_PARTICLES,
           **options: Any) -> dict[str, Any]:
    """The pose particle filter over a trial: the loop's own compiled stage
    (``estimation.pose_filter = "pf"``, docs/step.md), run by :func:`simulate` on the same
    seeds, so on the same truths and readings as the Kalman filters.

    ``options``: ``tempering`` (bool), ``proposal`` ("heading" or "bootstrap"),
    ``ess_threshold``, ``regularise`` (bool), as ``estimation.params``.
    Returns {"x": (T+1, N, 3), "P": (T+1, N, 3, 3), "nees": (T+1, N) against ``truth``,
    "seconds": wall time of the run, "resamples", "collapses", "zero_weights": (N,) counts}.
    """
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.plan import with_values

    if s.robot.mode != "kinematic":
        raise ValueError("the problem set's particle filter runs in kinematic mode")
    opts = dict(options)
    proposal = opts.pop("proposal", "bootstrap")
    params = {k: float(v) for k, v in opts.items()}
    params["proposal"] = 1.0 if proposal == "heading" else 0.0
    params.setdefault("tempering", 0.0)
    sp = with_values(s, {"estimation.pose_filter": "pf", "estimation.particles": int(particles),
                         "estimation.params": params})
    N = len(seeds)
    t0 = time.perf_counter()
    r = simulate(sp, seeds, keep=N)
    seconds = time.perf_counter() - t0
    tr = r.trajectories
    X = np.stack([tr["x_hat"], tr["y_hat"], tr["theta_hat"]], axis=-1)
    P = np.zeros(X.shape + (3,))
    for (a, b), c in zip([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)],
                         ["P_xx", "P_yy", "P_thth", "P_xy", "P_xtheta", "P_ytheta"],
                         strict=True):
        P[..., a, b] = P[..., b, a] = tr[c]
    e = X - truth
    e[..., 2] = wrap_angle(e[..., 2])
    T = X.shape[0] - 1
    L, tmp = np.zeros((3, 3)), np.zeros((1, 3))
    nees = np.array([[loop_nees(np.ascontiguousarray(e[k, i]), np.ascontiguousarray(P[k, i]),
                                3, L, tmp) for i in range(N)] for k in range(T + 1)])
    pf = r.extras["pf"]
    return {"x": X, "P": P, "nees": nees, "seconds": seconds, "resamples": pf["resamples"],
            "collapses": pf["collapses"], "zero_weights": pf["zero_weights"],
            "particles": particles}


def true_noise(s: Scenario) -> dict[str, Any]:
    """The true system's noise of a trial: P0, Q_w, heading σ, range σ (simulated values)."""
    lp, _ = loop_params(s, robot_params(s), False, 1, 0)
    r = s.robot
    return {"P0": np.diag(np.asarray(r.initial_pose_std, float) ** 2),
            "Q_w": np.diag([r.wheel_rate_noise_std**2] * 2 + [r.slip_std**2] * 2),
            "heading": lp.sensors[HEADING].sigma0 if lp.sensors[HEADING].enabled else None,
            "ranges": (lp.rng.sigma_abs, lp.rng.sigma_rel) if lp.sensors[RANGES].enabled
            else None}


def degenerate(s: Scenario) -> str | None:
    """Why the true system's bound is 0 (nothing to estimate), or None."""
    n = true_noise(s)
    if (n["heading"] is not None and n["heading"] == 0.0) or (
            n["ranges"] is not None and n["ranges"] == (0.0, 0.0)):
        return "noise-free readings determine the pose"
    if not np.any(np.diag(n["P0"]) > 0) and not np.any(np.diag(n["Q_w"]) > 0):
        return "a known start without process noise: the truth is deterministic"
    return None


def trial_bound(s: Scenario, truth: Array) -> PoseBound | None:
    """The PCRLB of the trial's true system on its true trajectories, None if degenerate."""
    if degenerate(s) is not None:
        return None
    lp, cs = loop_params(s, robot_params(s), False, 1, 0)
    n = true_noise(s)
    rng = None
    if n["ranges"] is not None:
        rp = lp.rng
        rng = (cs.beams, cs.starts, cs.ends, cs.lengths, cs.normals,
               RangeParams(rp.sigma_abs, rp.sigma_rel, rp.R_abs, rp.R_rel, rp.max_range,
                           rp.tol, rp.cx, rp.cy))
    return pose_pcrlb(truth, commanded_rates(s), s.dt, robot_params(s), n["P0"], n["Q_w"],
                      heading_sigma=n["heading"], ranges=rng)


def paired_rmse(err_a: Array, err_b: Array, alive: NDArray[np.bool_]) -> dict[str, float]:
    """Position RMSE of A and B over runs and steps k ≥ 1, and the Monte Carlo error of their
    difference from the per-run mean squared errors (paired: same truths and readings)."""
    a = alive[1:]
    msa = np.where(a, err_a[1:] ** 2, 0.0).sum(axis=0) / np.maximum(a.sum(axis=0), 1)
    msb = np.where(a, err_b[1:] ** 2, 0.0).sum(axis=0) / np.maximum(a.sum(axis=0), 1)
    ra, rb = math.sqrt(msa.mean()), math.sqrt(msb.mean())
    d = msa - msb
    # δ-method: se(√m̄_a − √m̄_b) ≈ se(mean d) / (√m̄_a + √m̄_b)
    se = float(d.std(ddof=1) / math.sqrt(d.size)) / (ra + rb) if d.size > 1 else math.nan
    return {"rmse_a": ra, "rmse_b": rb, "difference": ra - rb, "mc_error": se}


def position_errors(x: Array, truth: Array) -> Array:
    return np.hypot(x[..., 0] - truth[..., 0], x[..., 1] - truth[..., 1])


def reference_summary(s: Scenario, truth: Array, alive: NDArray[np.bool_],
                      estimates: dict[str, Array], bound: PoseBound | None
                      ) -> dict[str, Any]:
    """Per filter its efficiency (RMSE/√PCRLB, time-averaged, 1 = the best possible), and the
    findings: does "UKF beats EKF" hold, does the PF reach the others, how far each is."""
    out: dict[str, Any] = {"bound": None if bound is None else {
        "form": bound.form,
        "position_rmse_m_mean": float(bound.position[1:].mean()),
        "theta_rmse_rad_mean": float(bound.std[1:, 2].mean())}}
    why = degenerate(s)
    out["efficiency"] = {f: (None if bound is None else efficiency(x, truth, bound, alive))
                         for f, x in estimates.items()}
    err = {f: position_errors(x, truth) for f, x in estimates.items()}
    ue = paired_rmse(err["ukf"], err["ekf"], alive)
    holds = ue["difference"] < -2 * ue["mc_error"]
    findings = [
        f"UKF beats EKF: {'holds' if holds else 'does not hold'} at 2 MC errors (position RMSE "
        f"{ue['rmse_a'] * 1e3:.3f} vs {ue['rmse_b'] * 1e3:.3f} mm, UKF − EKF "
        f"{100 * ue['difference'] / ue['rmse_b']:+.3f} % ± "
        f"{200 * ue['mc_error'] / ue['rmse_b']:.3f} %)"]
    out["ukf_vs_ekf"] = {**ue, "ukf_better": bool(holds)}
    if "pf" in err:
        out["pf_vs"] = {}
        for f in ("ukf", "ekf"):
            c = paired_rmse(err["pf"], err[f], alive)
            c["pf_not_worse"] = bool(c["difference"] <= 2 * c["mc_error"])
            out["pf_vs"][f] = c
            findings.append(
                f"PF vs {f.upper()}: {c['rmse_a'] * 1e3:.3f} vs {c['rmse_b'] * 1e3:.3f} mm "
                f"({100 * c['difference'] / c['rmse_b']:+.1f} % ± "
                f"{200 * c['mc_error'] / c['rmse_b']:.1f} %): "
                f"{'not worse' if c['pf_not_worse'] else 'worse'} at 2 MC errors")
    if bound is None:
        findings.append(f"PCRLB 0 ({why}): efficiency not defined; every filter here assumes "
                        "noise the trial does not have")
    else:
        eff = ", ".join(f"{f.upper()} {v['position']:.3f}" for f, v in out["efficiency"].items()
                        if v is not None)
        findings.append(f"position efficiency RMSE/√PCRLB (1 = best possible): {eff}")
    out["findings"] = findings
    return out
