"""Seed 2's study: a UKF for a small robot in a walled arena, in five noise trials.

The robot is `ucla-pset` in the 500 mm × 750 mm arena centred on the origin. It starts at the
centre and drives an open-loop spiral: right wheel at 5 rad/s, left ramped from 0 to 4.75 rad/s
over 10 s. The filter's state is the pose (x, y, θ). Its inputs are the commanded wheel rates,
as measured. It measures the range to the wall along the body's forward and right axes, and the
IMU heading (model.md §7).

The filter assumes the full noise model in every trial, while the simulation switches sources on
and off. So only trial 5 is matched. In the others the filter assumes noise that is absent, and
its NEES falls below the χ² band: it is conservative, which the summary says.

The process noise enters non-additively: the wheel rates are (u + w_m)(1 + w_s), with motor
noise w_m and slip w_s per wheel. The UKF therefore runs on the augmented state [x; w]
(Wan & van der Merwe 2000), as the write-up's filter does. The EKF runs beside it, with the
analytic Jacobians of the arc step, and Q = G Qw Gᵀ.

Defects of the write-up's code that are not reproduced here: an element-wise square root in
place of a matrix square root; a sigma-point spread that never updates; process noise added
twice; measurements simulated from the filter's prediction; ranges scaled by 1e-3 twice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from diffdrive.control.backstepping import wrap_angle
from diffdrive.estimation import (
    CovarianceError,
    MerweScaledSigmaPoints,
    angle_residual,
    aukf_predict,
    circular_mean,
    ekf_predict,
    ekf_update,
    inv_spd,
    ukf_update,
)
from diffdrive.models import arc_jacobians, arc_step, get_preset, wheels_to_body
from diffdrive.sensors import HeadingSensor, RangeFinders, WallMap
from diffdrive.sim.noise import derive_seeds

Array = NDArray[np.float64]

TRIALS: dict[int, tuple[str, bool, bool, bool]] = {
    # trial: (description, initial uncertainty, process noise, sensor noise)
    1: ("initial-state uncertainty only", True, False, False),
    2: ("process noise only (motor 5 % of 130 rpm, 5 % slip)", False, True, False),
    3: ("sensor noise only", False, False, True),
    4: ("initial uncertainty and sensor noise", True, False, True),
    5: ("all three", True, True, True),
}


@dataclass(frozen=True)
class PsetConfig:
    """The study's numbers; the defaults are the write-up's where it gives them."""

    dt: float = 0.1  # the write-up's step
    duration: float = 10.0
    right_rate: float = 5.0  # rad/s
    left_final: float = 4.75  # rad/s, reached at t = duration
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # write-up trial 1: Σ0 = diag(0.001, 0.001, 0.001)
    initial_var: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    motor_std: float = 0.05 * 130.0 * 2.0 * math.pi / 60.0  # 5 % of top speed ≈ 0.68 rad/s
    slip_std: float = 0.05
    range_sigma_rel: float = 0.03  # "3–12 % per datasheet": the low end
    range_sigma_abs: float = 0.001
    heading_sigma: float = math.radians(0.1)
    width: float = 0.5
    height: float = 0.75
    alpha: float = 1e-3
    beta: float = 2.0
    kappa: float = 0.0
    headline_after_s: float = 1.0
    headline_m: float = 0.020

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))


@dataclass
class FilterTrace:
    """One filter over one trial: estimates and covariances, (T+1, N, 3) and (T+1, N, 3, 3)."""

    x: Array
    P: Array
    repairs: NDArray[np.int64]


@dataclass
class TrialResult:
    trial: int
    truth: Array  # (T+1, N, 3)
    t: Array  # (T+1,)
    filters: dict[str, FilterTrace]
    left_arena: NDArray[np.bool_]  # (N,) runs whose robot left the arena
    alive: NDArray[np.bool_]  # (T+1, N) still inside at step k
    ranges: Array  # (T+1, N, 2) measured
    extras: dict[str, Any] = field(default_factory=dict)


def wheel_commands(cfg: PsetConfig) -> Array:
    """(T, 2) wheel rates (left, right) held over each step."""
    t = np.arange(cfg.steps) * cfg.dt
    return np.column_stack([cfg.left_final * t / cfg.duration, np.full_like(t, cfg.right_rate)])


def _rates(u: Array, w: Array) -> Array:
    """Effective wheel rates (..., 2) from commands u and noise w = (m_L, m_R, s_L, s_R)."""
    return (u + w[..., 0:2]) * (1.0 + w[..., 2:4])


def _arc_points(sig: Array, dt: float, w: Array, u: Array, r: float, l: float) -> Array:
    """The augmented UKF's process model on sigma points (N, S, 3) with noise (N, S, 4)."""
    rates = _rates(u[:, None, :], w)
    v = r * (rates[..., 1] + rates[..., 0]) / 2.0
    om = r * (rates[..., 1] - rates[..., 0]) / (2.0 * l)
    shp = sig.shape
    out = arc_step(sig.reshape(-1, 3), v.reshape(-1), om.reshape(-1), dt)
    return out.reshape(shp)


def run_trial(trial: int, runs: int, seed: int, cfg: PsetConfig = PsetConfig()) -> TrialResult:
    """One trial, N Monte Carlo runs at once, both filters on the same data."""
    _, init_on, proc_on, sens_on = TRIALS[trial]
    p = get_preset("ucla-pset")
    walls = WallMap.rectangle(cfg.width, cfg.height)
    rf = RangeFinders((0.0, -math.pi / 2), walls, sigma_abs=cfg.range_sigma_abs,
                      sigma_rel=cfg.range_sigma_rel)
    head = HeadingSensor(cfg.heading_sigma)
    T, dt, N = cfg.steps, cfg.dt, runs
    seeds = derive_seeds(seed * 10 + trial, runs)
    gens = [np.random.default_rng(s) for s in seeds]
    # per run: 3 initial normals, then per step 4 process and 3 sensor normals
    draws = np.stack([g.standard_normal(3 + T * 7) for g in gens])
    e0 = draws[:, :3]
    per = draws[:, 3:].reshape(N, T, 7)
    U = wheel_commands(cfg)

    x0 = np.tile(np.asarray(cfg.initial_pose), (N, 1))
    P0 = np.diag(cfg.initial_var)
    truth = np.zeros((T + 1, N, 3))
    truth[0] = x0 + (e0 * np.sqrt(cfg.initial_var) if init_on else 0.0)
    Qw = np.diag([cfg.motor_std**2] * 2 + [cfg.slip_std**2] * 2)
    w_std = np.sqrt(np.diag(Qw))
    Rh = head.R(np.zeros((1, 3)))[0]
    points = MerweScaledSigmaPoints(7, cfg.alpha, cfg.beta, cfg.kappa)
    res_x = angle_residual(2)
    mean_x = circular_mean(2)
    res_z = angle_residual(2)
    mean_z = circular_mean(2)

    inner = np.array([cfg.width / 2.0, cfg.height / 2.0]) * (1.0 - 1e-9)

    def inside(sig: Array) -> Array:
        # a point beyond a wall is ranged from the nearest point inside: the range model has
        # no answer out there, and the filter needs one
        q = sig.copy()
        q[..., :2] = np.clip(q[..., :2], -inner, inner)
        return q

    def hx(sig: Array) -> Array:
        return np.concatenate([rf.h(inside(sig)), sig[..., 2:3]], axis=-1)

    est = {"ukf": (x0.copy(), np.tile(P0, (N, 1, 1))), "ekf": (x0.copy(), np.tile(P0, (N, 1, 1)))}
    traces = {k: FilterTrace(np.zeros((T + 1, N, 3)), np.zeros((T + 1, N, 3, 3)),
                             np.zeros(N, dtype=np.int64)) for k in est}
    for key, (x, P) in est.items():
        traces[key].x[0], traces[key].P[0] = x, P
    ranges = np.zeros((T + 1, N, 2))
    left = np.zeros(N, dtype=bool)
    alive_log = np.ones((T + 1, N), dtype=bool)

    for k in range(T):
        u = np.tile(U[k], (N, 1))
        w = per[:, k, :4] * w_std if proc_on else np.zeros((N, 4))
        rates = _rates(u, w)
        V = wheels_to_body(rates, p)
        truth[k + 1] = arc_step(truth[k], V[:, 0], V[:, 1], dt)
        truth[k + 1] = np.where(left[:, None], truth[k], truth[k + 1])  # a crashed robot stays
        left |= ~walls.contains(truth[k + 1, :, :2])
        alive = ~left
        # measurements of the new true pose
        eps = per[:, k, 4:] if sens_on else np.zeros((N, 3))
        zr = rf.measure(truth[k + 1], eps[:, :2])
        zh = wrap_angle(truth[k + 1, :, 2:3] + eps[:, 2:3] * math.sqrt(Rh[0, 0]))
        z = np.concatenate([zr, zh], axis=1)
        z = np.where(alive[:, None], z, hx(truth[k + 1][:, None, :])[:, 0, :])  # never read
        ranges[k + 1] = zr
        alive_log[k + 1] = alive
        for name in ("ukf", "ekf"):
            x, P = est[name]
            up: Any
            try:
                if name == "ukf":
                    pr = aukf_predict(x, P, Qw, _arc_points, points, dt,
                                      fx_args={"u": u, "r": p.r, "l": p.l}, x_mean_fn=mean_x,
                                      residual_x=res_x, step=k + 1)
                    xp, Pp, rep = pr.x, pr.P, pr.repaired
                    R = _measurement_cov(rf, Rh, hx(xp[:, None, :])[:, 0, :2])
                    up = ukf_update(xp, Pp, z, hx, points, R, z_mean_fn=mean_z,
                                    residual_x=res_x, residual_z=res_z, sigmas=pr.sigmas_f,
                                    step=k + 1)
                else:
                    Vn = wheels_to_body(u, p)
                    F, Gv = arc_jacobians(x, Vn[:, 0], Vn[:, 1], dt)
                    Gw = Gv @ _body_jacobian(p.r, p.l) @ _noise_jacobian(u)
                    Q = Gw @ Qw @ np.swapaxes(Gw, 1, 2)
                    pr_e = ekf_predict(x, P, _ekf_f, _ekf_F, Q,
                                       fx_args={"V": Vn, "dt": dt, "F": F}, step=k + 1)
                    xp, Pp, rep = pr_e.x, pr_e.P, pr_e.repaired
                    R = _measurement_cov(rf, Rh, rf.h(inside(xp)))
                    up = ekf_update(xp, Pp, z, lambda xx: hx(xx[:, None, :])[:, 0, :],
                                    lambda xx: _range_heading_jacobian(rf, inside(xx)), R,
                                    residual_z=res_z, step=k + 1)
            except CovarianceError as exc:
                raise CovarianceError(f"pset trial {trial}, {name}: {exc}", exc.step,
                                      exc.member) from exc
            # a run ends when its robot leaves the arena; its filter stops with it
            xn = np.where(alive[:, None], up.x, x)
            Pn = np.where(alive[:, None, None], up.P, P)
            est[name] = (xn, Pn)
            traces[name].x[k + 1], traces[name].P[k + 1] = xn, Pn
            traces[name].repairs += (rep | up.repaired) & alive
    t: Array = np.arange(T + 1, dtype=np.float64) * dt
    return TrialResult(trial, truth, t, traces, left, alive_log, ranges,
                       {"walls": walls.vertices})


def _measurement_cov(rf: RangeFinders, Rh: Array, ranges: Array) -> Array:
    """blockdiag(R_range(ρ̂), R_heading), (N, 3, 3); range noise evaluated at ρ̂."""
    N = ranges.shape[0]
    R = np.zeros((N, 3, 3))
    R[:, :2, :2] = rf.R(ranges=ranges)
    R[:, 2, 2] = Rh[0, 0]
    return R


def _body_jacobian(r: float, l: float) -> Array:
    """∂(v, ω)/∂(φ̇_L, φ̇_R)."""
    return np.array([[r / 2.0, r / 2.0], [-r / (2.0 * l), r / (2.0 * l)]])


def _noise_jacobian(u: Array) -> Array:
    """∂rates/∂(m_L, m_R, s_L, s_R) at w = 0: [I, diag(u)], (N, 2, 4)."""
    N = u.shape[0]
    J = np.zeros((N, 2, 4))
    J[:, 0, 0] = J[:, 1, 1] = 1.0
    J[:, 0, 2] = u[:, 0]
    J[:, 1, 3] = u[:, 1]
    return J


def _ekf_f(x: Array, V: Array, dt: float, F: Array) -> Array:
    return arc_step(x, V[:, 0], V[:, 1], dt)


def _ekf_F(x: Array, V: Array, dt: float, F: Array) -> Array:
    return F  # computed with the noise Jacobian, from the same posterior


def _range_heading_jacobian(rf: RangeFinders, x: Array) -> Array:
    H = np.zeros((x.shape[0], 3, 3))
    H[:, :2, :] = rf.jacobian(x)
    H[:, 2, 2] = 1.0
    return H


# ------------------------------------------------------------------------------ summary


def nees_bounds(dof: int, runs: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the run-averaged NEES: χ²(runs·dof) quantiles divided by runs."""
    a = (1.0 - p) / 2.0
    return (float(chi2.ppf(a, runs * dof) / runs), float(chi2.ppf(1.0 - a, runs * dof) / runs))


def filter_summary(tr: TrialResult, name: str, cfg: PsetConfig) -> dict[str, Any]:
    """Per component: RMSE, max |error|, mean NEES and its bounds; and the pose NEES."""
    f = tr.filters[name]
    err = f.x - tr.truth
    err[..., 2] = wrap_angle(err[..., 2])
    # steps after the first update, while the robot is inside the arena
    a = tr.alive[1:]
    N = int(a[-1].sum()) if a[-1].any() else 1
    k1 = (tr.t >= cfg.headline_after_s)[:, None] & tr.alive
    out: dict[str, Any] = {}
    lo1, hi1 = nees_bounds(1, N)
    for i, comp in enumerate(("x", "y", "theta")):
        e = err[1:, :, i][a]
        var = f.P[1:, :, i, i][a]
        out[comp] = {"rmse": float(np.sqrt(np.mean(e**2))), "max_abs": float(np.abs(e).max()),
                     "nees_mean": float(np.mean(e**2 / var)), "nees_bounds_95": [lo1, hi1]}
    nees3 = np.einsum("tni,tnij,tnj->tn", err[1:], inv_spd(f.P[1:].reshape(-1, 3, 3)).reshape(
        f.P[1:].shape), err[1:])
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


def run_study(runs: int = 50, seed: int = 0, trials: Sequence[int] = (1, 2, 3, 4, 5),
              cfg: PsetConfig = PsetConfig()) -> tuple[dict[str, Any], dict[int, TrialResult]]:
    """All trials; returns (summary keyed by trial, raw results)."""
    results = {t: run_trial(t, runs, seed, cfg) for t in trials}
    summary: dict[str, Any] = {"runs": runs, "seed": seed, "config": cfg.__dict__, "trials": {}}
    for t, tr in results.items():
        summary["trials"][str(t)] = {
            "description": TRIALS[t][0],
            "left_arena": int(tr.left_arena.sum()),
            "ukf": filter_summary(tr, "ukf", cfg),
            "ekf": filter_summary(tr, "ekf", cfg),
        }
    ukf_max = max(v["ukf"]["max_position_error_after_1s_m"] for v in summary["trials"].values())
    summary["headline"] = {
        "ukf_max_position_error_after_1s_m": ukf_max,
        "below_20mm_in_every_run": bool(ukf_max < cfg.headline_m),
    }
    return summary, results
