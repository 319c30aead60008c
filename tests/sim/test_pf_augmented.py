"""Augmented MCL in the particle filter's compiled stage (``[estimation.pf]``): the kidnapped
robot of pset-trial-5 found again, no harm without a kidnap, a member the same alone and in a
batch, and the stage's pieces (the averages, the injection's count and draws, the gated
predictive likelihood) against numpy and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from diffdrive.scenario.loader import load_scenario
from diffdrive.sensors.kernels import HEADING, N_SENSORS, POSE, RANGES, READING_WIDTH
from diffdrive.sim import loop
from diffdrive.sim.build import loop_params, pf_params, robot_params
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies import pset_bound as pb

PF = ["estimation.pose_filter=pf"]
MCL = ["estimation.pf.alpha_slow=0.01", "estimation.pf.alpha_fast=0.3"]
# near the largest jump pset-trial-5's 500 × 750 mm arena holds for 3 s after t = 5 s in all
# 20 runs (their spirals span x ∈ [−0.20, 0.10] m, y ∈ [−0.21, 0.07] m then, so dx ≤ 0.15,
# dy ≤ 0.30): 0.27 m, 5 cm from the walls; 1 m does not fit in it (its diagonal is 0.90 m)
KIDNAP = "robot.faults.kidnap=[{t=5.0, dx=0.1, dy=0.25}]"


def _position_error(r) -> np.ndarray:
    tr = r.trajectories
    return np.hypot(tr["x_hat"] - tr["x"], tr["y_hat"] - tr["y"])


def test_the_kidnapped_robot_is_found_again_within_3_s() -> None:
    """pset-trial-5 with the particle filter, the robot kidnapped by 0.27 m at t = 5 s: with
    augmented MCL the estimate is within 2 cm of the truth 3 s later, and over the window's last
    0.5 s, in at least 19 of 20 runs (measured: 20 and 20; the first step under 2 cm 0.4 s
    after the jump at the median, 2.2 s at the latest); without it, in none."""
    seeds = derive_seeds(5, 20)
    s = load_scenario("pset-trial-5", PF + MCL + ["duration=8", KIDNAP])
    r = simulate(s, seeds, keep=20)
    assert np.all(r.status == "ok")
    e = _position_error(r)
    assert np.all(e[49] < 0.02) and np.all(e[50] > 0.2)  # localised, then kidnapped at t_50
    assert int(np.sum(e[80] < 0.02)) >= 19, e[80]
    assert int(np.sum(e[75:81].max(axis=0) < 0.02)) >= 19, e[75:81].max(axis=0)
    assert np.all(r.metrics["pf_injections"] > 0)
    off = simulate(load_scenario("pset-trial-5", PF + ["duration=8", KIDNAP]), seeds, keep=20)
    assert int(np.sum(_position_error(off)[80] < 0.02)) == 0  # lost for good
    assert np.all(off.metrics["pf_injections"] == 0)


def test_without_a_kidnap_it_injects_nothing_and_changes_nothing() -> None:
    """pset-trial-5's 20 runs as shipped: augmented MCL on injects no particle (at most 0.1 %
    of the particle-steps allowed) and the RMSE of the estimate is within 2 % of the filter
    without it (measured: no injection, so the same estimates to the bit)."""
    seeds = derive_seeds(5, 20)
    on = simulate(load_scenario("pset-trial-5", PF + MCL), seeds, keep=0)
    off = simulate(load_scenario("pset-trial-5", PF), seeds, keep=0)
    inj = on.metrics["pf_injections"]
    steps = on.metrics["steps_run"]
    assert inj.sum() <= 1e-3 * 2000 * steps.sum(), inj
    a, b = (r.metrics["rmse_estimation_position_m"].mean() for r in (on, off))
    assert abs(a - b) <= 0.02 * b, (a, b)


def test_a_member_is_the_same_alone_and_in_a_batch() -> None:
    """With injections (the kidnap), member 2 of four gives the same bits alone, on one
    thread, as in the batch, on the threads the engine spreads it over."""
    s = load_scenario("pset-trial-5", PF + MCL + ["duration=7", "estimation.particles=500",
                                                  KIDNAP])
    seeds = derive_seeds(5, 4)
    batch = simulate(s, seeds, keep=4)
    alone = simulate(s, [seeds[2]], keep=1)
    assert batch.metrics["pf_injections"][2] > 0
    assert batch.metrics["pf_injections"][2] == alone.metrics["pf_injections"][0]
    for c in ("x_hat", "y_hat", "theta_hat", "P_xx", "P_xy", "P_thth"):
        assert np.array_equal(batch.trajectories[c][:, 2], alone.trajectories[c][:, 0]), c


# ---------------------------------------------------------------- the stage's pieces


def _stage(name: str, sets: list[str], M: int) -> tuple:
    s = load_scenario(name, PF + MCL + sets)
    lp, cs = loop_params(s, robot_params(s), False, 1, 0)
    pw = loop._pf_scratch(M, 4 if lp.est.wheel_input else 2, int(cs.beams.shape[0]))
    return s, lp, cs, pf_params(s), pw


def _augment(lp, cs, pp, pw, X, mcl, lk, Zm, code, step=7):
    counts = np.zeros((1, 4), dtype=np.int64)
    logw = np.full(X.shape[0], -math.log(X.shape[0]))
    pw.lk[0], pw.lk[1] = lk, 1.0
    loop._pf_augment(0, step, lp, cs, X, logw, np.uint64(12345), counts, mcl, Zm, code, pp, pw)
    return counts


def test_the_averages_and_the_count_of_one_step() -> None:
    """One call: w_slow, w_fast move toward the step's w_avg at their rates (closed form), and
    the particles replaced are Binomial(M, 1 − w_fast/w_slow); without range readings the new
    ones are uniform over the 0.5 × 0.75 m walls with θ ~ N(z, σ_h²)."""
    M = 20000
    s, lp, cs, pp, pw = _stage("pset-trial-5", [], M)
    X = np.tile([0.01, 0.02, 0.3], (M, 1))
    mcl = np.array([0.8, 0.6])
    Zm = np.zeros((N_SENSORS, READING_WIDTH))
    code = np.zeros(N_SENSORS, dtype=np.int64)
    code[HEADING] = loop.READING
    Zm[HEADING, 0] = 1.0
    w_avg = 0.5
    counts = _augment(lp, cs, pp, pw, X, mcl, math.log(w_avg), Zm, code)
    ws, wf = 0.8 + 0.01 * (w_avg - 0.8), 0.6 + 0.3 * (w_avg - 0.6)
    assert np.allclose(mcl, [ws, wf], rtol=0, atol=1e-15)
    p = 1.0 - wf / ws
    n = int(counts[0, 3])
    assert abs(n - M * p) < 5 * math.sqrt(M * p * (1 - p)), (n, M * p)
    new = X[np.any(X != [0.01, 0.02, 0.3], axis=1)]
    assert new.shape[0] == n and counts[0, 0] == 1  # one resampling, then the injection
    w, h = s.arena.width, s.arena.height
    assert np.all(np.abs(new[:, 0]) <= w / 2) and np.all(np.abs(new[:, 1]) <= h / 2)
    for a, side in ((0, w), (1, h)):  # the uniform's mean 0 and variance side²/12
        assert abs(new[:, a].mean()) < 5 * side / math.sqrt(12 * n)
        assert abs(new[:, a].var() / (side ** 2 / 12) - 1) < 0.05
    sig = lp.sensors[HEADING].R0
    assert abs(new[:, 2].mean() - 1.0) < 5 * sig / math.sqrt(n)
    assert abs(new[:, 2].std() / sig - 1) < 0.05
    mcl2 = np.array([0.5, 0.9])  # w_fast above w_slow: nothing happens to the particles
    before = X.copy()
    c2 = _augment(lp, cs, pp, pw, X, mcl2, math.log(w_avg), Zm, code)
    assert np.array_equal(X, before) and c2.sum() == 0


def test_with_range_readings_the_new_particles_explain_them() -> None:
    """The candidates are drawn ∝ the range readings' likelihood: the injected particles fall
    within 3 cm of the pose that gave the (noise-free) readings at many times the rate of a
    uniform draw (π 3² / (50 × 75) = 0.75 %); with a pose reading they are N(z, R)."""
    M = 4000
    s, lp, cs, pp, pw = _stage("pset-trial-5", [], M)
    truth = np.array([[0.05, -0.1, 0.7]])
    Zm = np.zeros((N_SENSORS, READING_WIDTH))
    code = np.zeros(N_SENSORS, dtype=np.int64)
    code[HEADING] = code[RANGES] = loop.READING
    Zm[HEADING, 0] = truth[0, 2]
    B = int(cs.beams.shape[0])
    Zm[RANGES, :B] = np.asarray(pb.range_model(s).h(truth))[0]
    X = np.tile([0.2, 0.3, 0.7], (M, 1))
    counts = _augment(lp, cs, pp, pw, X, np.array([1.0, 1e-9]), -1e3, Zm, code)
    assert counts[0, 3] > 0.99 * M
    near = np.hypot(X[:, 0] - truth[0, 0], X[:, 1] - truth[0, 1]) < 0.03
    assert near.mean() > 10 * 0.0075, near.mean()

    s2, lp2, cs2, pp2, pw2 = _stage("paper-straight-ukf", [], M)
    code2 = np.zeros(N_SENSORS, dtype=np.int64)
    code2[POSE] = loop.READING
    Z2 = np.zeros((N_SENSORS, READING_WIDTH))
    Z2[POSE, :3] = (1.0, 2.0, -0.5)
    X2 = np.zeros((M, 3))
    _augment(lp2, cs2, pp2, pw2, X2, np.array([1.0, 1e-9]), -1e3, Z2, code2)
    sd = [lp2.sensors[POSE].R0, lp2.sensors[POSE].R1, lp2.sensors[POSE].R2]
    for a in range(3):
        assert abs(X2[:, a].mean() - Z2[POSE, a]) < 5 * sd[a] / math.sqrt(M)
        assert abs(X2[:, a].std() / sd[a] - 1) < 0.05


def test_the_wilson_hilferty_quantile_is_within_3_percent() -> None:
    for m in range(1, 17):
        got = loop.chi2_quantile_wh(m, loop.MCL_GATE_Z)
        assert abs(got / chi2.ppf(loop.MCL_GATE_PROB, m) - 1) < 0.031, m


@pytest.mark.parametrize("offset", [0.0, 0.05])
def test_a_readings_share_is_the_gated_predictive_likelihood(offset: float) -> None:
    """pw.lk gains −½ max(0, NIS − g) of a range reading: NIS of the particles' predictive
    moments (ẑ = Σ w h(x_j), S = Σ w (h − ẑ)(h − ẑ)ᵀ + diag σ(ẑ)²) and g the χ²(2) point of
    the gate, written out here in numpy; 0 for a reading the particles explain."""
    M = 500
    s, lp, cs, pp, pw = _stage("pset-trial-5", [], M)
    rng = np.random.default_rng(4)
    X = np.column_stack([0.02 + 0.004 * rng.standard_normal(M),
                         -0.05 + 0.004 * rng.standard_normal(M),
                         0.6 + 0.01 * rng.standard_normal(M)])
    lw = rng.standard_normal(M)
    logw = lw - np.log(np.exp(lw).sum())
    h = np.asarray(pb.range_model(s).h(X))
    z = np.asarray(pb.range_model(s).h(np.array([[0.02 + offset, -0.05, 0.6]])))[0]
    zr = np.zeros(READING_WIDTH)
    zr[:z.size] = z
    sp = lp.sensors[RANGES]
    loop._pf_loglik(RANGES, lp, sp, X, zr, 0.0, 0.0, cs, pw)
    ws = loop.new_scratch()
    pw.lk[:] = 0.0
    loop._pf_explained(RANGES, lp, sp, cs, X, logw, zr, 0.0, 0.0, False, math.nan, -1, pw, ws)
    w = np.exp(logw)
    zh = w @ h
    d = h - zh
    sig = np.hypot(lp.rng.R_abs, lp.rng.R_rel * zh)
    S = (w[:, None] * d).T @ d + np.diag(sig ** 2)
    y = z - zh
    nis = float(y @ np.linalg.solve(S, y))
    c = 2.0 / 18.0
    g = 2 * (1 - c + 3.090232306167813 * math.sqrt(c)) ** 3
    want = -0.5 * max(0.0, nis - g)
    assert pw.lk[1] == 1.0
    assert abs(pw.lk[0] - want) <= 1e-9 * max(1.0, abs(want)), (pw.lk[0], want, nis)
    assert (want == 0.0) == (offset == 0.0)
