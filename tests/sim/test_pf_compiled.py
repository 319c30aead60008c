"""The particle filter as a compiled stage of the loop (``estimation.pose_filter = "pf"``).

Checked against the Python :class:`~diffdrive.estimation.particle.PoseParticleFilter` given the
same random numbers (the stage's counter-based streams) and the run's readings, against the
replay of the run's log (bit for bit), and statistically (NEES in its χ² band).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from diffdrive.estimation.particle import (
    PURPOSE_MOTION,
    PURPOSE_POSE_NOISE,
    PURPOSE_RESAMPLE,
    PoseParticleFilter,
    member_key,
    pf_stream_normals,
    pf_stream_uniforms,
)
from diffdrive.scenario.loader import load_scenario
from diffdrive.sim.build import loop_params, robot_params
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies import pset_bound as pb

Array = np.ndarray


class StreamPF(PoseParticleFilter):
    """The Python particle filter drawing the compiled stage's numbers: member i's stream
    (key_i, step, purpose), the step set by ``at``."""

    def __init__(self, particles: int, seeds: list[int], kinematic: bool, l: float, r: float,
                 tempering: bool) -> None:
        super().__init__(particles, seeds, kinematic, l, r, tempering=tempering)
        self.keys = [member_key(s) for s in seeds]
        self.step = 0
        self.ev = np.zeros(self.N, np.int64)
        self.nw = 4 if self.kinematic else 2

    def at(self, step: int) -> None:
        self.step = step
        self.ev[:] = 0

    def normals(self, d: int) -> Array:
        purpose = PURPOSE_POSE_NOISE if (self.step > 0 and d != self.nw) else PURPOSE_MOTION
        out = np.zeros((self.N, self.M, d))
        for i, k in enumerate(self.keys):
            pf_stream_normals(k, self.step, purpose, out[i])
        return out

    def resample_draws(self, i: int, jitter: bool) -> tuple[Array, Array | None]:
        purpose = PURPOSE_RESAMPLE + 2 * int(self.ev[i])
        self.ev[i] += 1
        u = np.zeros(self.M)
        pf_stream_uniforms(self.keys[i], self.step, purpose, u)
        if not jitter:
            return u, None
        e = np.zeros((self.M, self.n))
        pf_stream_normals(self.keys[i], self.step, purpose + 1, e)
        return u, e


def _estimates(r: object, n: int) -> tuple[Array, Array]:
    tr = r.trajectories  # type: ignore[attr-defined]
    x = np.stack([tr["x_hat"], tr["y_hat"], tr["theta_hat"]], -1)[:n]
    P = np.stack([tr["P_xx"], tr["P_yy"], tr["P_thth"], tr["P_xy"], tr["P_xtheta"],
                  tr["P_ytheta"]], -1)[:n]
    return x, P


def test_pf_runs_compiled_and_draws_per_member() -> None:
    s = load_scenario("pset-trial-5", ["estimation.pose_filter=pf", "estimation.particles=300",
                                       "duration=2"])
    seeds = derive_seeds(5, 4)
    r = simulate(s, seeds, keep=4)
    assert r.engine == "compiled" and r.engine_reason == ""
    alone = simulate(s, [seeds[2]], keep=1)  # member 2 alone: the same numbers
    for c in ("x_hat", "theta_hat", "P_xx", "P_thth"):
        assert np.array_equal(r.trajectories[c][:, 2], alone.trajectories[c][:, 0])
    assert np.all(np.isfinite(r.metrics["nis_mean"]))  # the ranges' predictive NIS


@pytest.mark.parametrize("extra", [[], ["estimation.params.tempering=0"],
                                   ["estimation.params.proposal=0"]])
def test_the_stage_is_the_python_filter_on_the_same_numbers(extra: list[str]) -> None:
    """The compiled stage and PoseParticleFilter (the study's proposal and tempering), given
    the same random numbers and the run's readings, give the same x̂ and P."""
    s = load_scenario("pset-trial-5", ["estimation.pose_filter=pf", "estimation.particles=400",
                                       "duration=3"] + extra)
    seeds = derive_seeds(5, 2)
    r = simulate(s, seeds, keep=2)
    tr = r.trajectories
    truth = np.stack([tr["x"], tr["y"], tr["theta"]], -1)
    z = pb.readings(s, seeds, truth)
    lp, _ = loop_params(s, robot_params(s), False, 1, 0)
    p = robot_params(s)
    e = lp.est
    Qu = np.diag([e.qw0, e.qw1, e.qw2, e.qw3])
    ranges = pb.range_model(s)
    heading = pb.heading_model(s)
    tempering = "estimation.params.tempering=0" not in extra
    proposal = "estimation.params.proposal=0" not in extra
    pf = StreamPF(400, seeds, True, p.l, p.r, tempering=tempering)
    x0 = np.stack([tr["x_hat"][0], tr["y_hat"][0], tr["theta_hat"][0]], -1)
    pf.reset(x0, np.broadcast_to(np.diag([tr["P_xx"][0, 0], tr["P_yy"][0, 0],
                                          tr["P_thth"][0, 0]]), (2, 3, 3)))
    u = pb.commanded_rates(s)
    ok = np.ones(2, bool)
    xs, Ps = _estimates(r, s.steps + 1)
    worst_x = worst_P = 0.0
    for k in range(s.steps):
        pf.at(k + 1)
        uk = np.broadcast_to(u[k], (2, 2))
        if proposal:
            pf.predict_with_heading(k + 1, uk, Qu, s.dt, z["heading"][k + 1],
                                    lp.sensors[4].R0, ok)
        else:
            pf.predict(k + 1, uk, Qu, s.dt)
            pf.update(k + 1, z["heading"][k + 1], ok, heading)
        pf.update(k + 1, z["ranges"][k + 1], ok, ranges)
        x, P = pf.x, pf.P
        worst_x = max(worst_x, float(np.abs(x - xs[k + 1]).max()))
        Pv = np.stack([P[:, 0, 0], P[:, 1, 1], P[:, 2, 2], P[:, 0, 1], P[:, 0, 2], P[:, 1, 2]],
                      -1)
        worst_P = max(worst_P, float(np.abs(Pv - Ps[k + 1]).max()))
    assert worst_x < 1e-12 and worst_P < 1e-12, (worst_x, worst_P)
    assert pf.resamples.sum() > 0  # the resamplings' numbers were compared too


@pytest.mark.parametrize("extra", [[], ["estimation.params.regularise=1"], [
    "estimation.pf.alpha_slow=0.01", "estimation.pf.alpha_fast=0.3",
    "robot.faults.kidnap=[{t=1.5, dx=0.1, dy=0.2}]"]], ids=["plain", "regularised", "mcl"])
def test_a_recorded_run_replays_to_its_estimates_bit_for_bit(extra: list[str]) -> None:
    from diffdrive.logs.estimate import estimate_log
    from diffdrive.logs.record import record_log

    s = load_scenario("pset-trial-5", ["duration=3", "seed=7",
                                       "estimation.initial_error_std=[0,0,0]",
                                       "estimation.pose_filter=pf", "estimation.particles=300"]
                      + extra)
    log = record_log(s, 7, ros=False)
    r = simulate(s, [7], keep=1)
    est = estimate_log(log, s)
    n = log.t.size
    tr = r.trajectories
    X = np.stack([tr["x_hat"][:n, 0], tr["y_hat"][:n, 0], tr["theta_hat"][:n, 0]], 1)
    Pd = np.stack([tr["P_xx"][:n, 0], tr["P_yy"][:n, 0], tr["P_thth"][:n, 0],
                   tr["P_xy"][:n, 0]], 1)
    Pe = np.stack([est.P[:, 0, 0], est.P[:, 1, 1], est.P[:, 2, 2], est.P[:, 0, 1]], 1)
    assert np.array_equal(X, est.x)
    assert np.array_equal(Pd, Pe)
    if "estimation.pf.alpha_fast=0.3" in extra:  # the replay injected as the run did
        assert r.metrics["pf_injections"][0] > 0


def test_the_pf_nees_is_in_its_chi2_band() -> None:
    """Over 20 runs of the study's filter (2000 particles), the run-averaged NEES of a step
    lies in the two-sided 95 % band of χ²(3·20)/20 at most steps, and its time average inside
    the band. Measured: mean 3.55, 75 % of the steps inside, 3 % below (the UKF on the same
    runs: 3.23, 85 %; the PF with 8000 particles: 3.25, 85 %, the Monte Carlo error of 2000
    particles' covariance the rest)."""
    runs = 20
    s = load_scenario("pset-trial-5", ["estimation.pose_filter=pf"])
    r = simulate(s, derive_seeds(s.seed, runs), keep=0)
    assert r.engine == "compiled"
    nees = r.extras["consistency"]["nees_avg"][1:]
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    inside = float(np.mean((nees >= lo) & (nees <= hi)))
    assert inside >= 0.7, (inside, float(nees.mean()))
    assert float(np.mean(nees < lo)) <= 0.1  # not underconfident either
    assert lo <= float(nees.mean()) <= hi
    assert math.isfinite(float(np.nanmean(r.metrics["nis_mean"])))


@pytest.mark.parametrize("name", ["pset-trial-5", "paper-straight-ukf"])
def test_the_step_by_step_loop_runs_the_same_stage(name: str) -> None:
    """Batch.python_step (the loop of users' Python components) calls the same particle
    filter stage: the same bits as run_chunk, kinematic and dynamic mode."""
    from diffdrive.sim.engine import Batch

    s = load_scenario(name, ["estimation.pose_filter=pf", "estimation.particles=200",
                             "duration=1", "estimation.enabled=true"])
    seeds = derive_seeds(3, 2)
    ref = simulate(s, seeds, keep=2)
    b = Batch(s, seeds, keep=2)
    for k0 in range(0, b.T + 1, b.chunk):
        size = b.load_chunk(k0)
        for kk in range(size):
            b.python_step(kk)
        b.close_chunk()
    r = b.result()
    for c in ("x_hat", "y_hat", "theta_hat", "P_xx", "P_thth", "nees"):
        assert np.array_equal(r.trajectories[c], ref.trajectories[c]), c
    assert np.all(np.isfinite(ref.metrics["nees_mean"]))
