"""The oracle checked on its own, against theory (docs/model.md) and FilterPy.

These tests do not run the engine: they are what makes the oracle worth comparing against.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffdrive.scenario import load_scenario
from oracle.loop import (
    Arena,
    arc,
    kf_update,
    merwe_weights,
    rk4_unicycle,
    run_oracle,
    sinc_half,
    ukf_predict,
    ukf_update,
    wrap,
)


def test_wrap_convention():
    """wrap maps to (−π, π] with wrap(π) = wrap(−π) = π (docs/step.md, notation)."""
    assert wrap(math.pi) == math.pi
    assert wrap(-math.pi) == math.pi
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(-7.0) == pytest.approx(-7.0 + 2 * math.pi)
    for a in np.linspace(-20, 20, 101):
        w = wrap(float(a))
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)


def test_paper_straight_converges_at_the_slowest_mode():
    """Noise-free paper-straight: final error ≈ 1.2 mm at 10 s, and the error decays at the
    longitudinal mode s = (−A + √(A² − 4B))/2 = −0.697 (model.md, slowest mode)."""
    s = load_scenario("paper-straight", [])
    out = run_oracle(s, 0)
    assert out["status"] == "ok"
    final = out["metrics"]["final_position_error_m"]
    assert 1.15e-3 < final < 1.30e-3
    pe, t = out["traj"]["position_error"], out["traj"]["t"]
    rate = math.log(pe[-1] / pe[-201]) / (t[-1] - t[-201])
    A, B = s.controller.A, s.controller.B
    assert rate == pytest.approx((-A + math.sqrt(A * A - 4 * B)) / 2, abs=3e-3)
    assert out["metrics"]["steps_run"] == s.steps + 1
    # the error is large at first and settles below 5 cm before the end
    assert 0.0 < out["metrics"]["settling_time_s"] < 10.0


@pytest.mark.parametrize("start", [(10.0, 0.0), (-10.0, 0.0), (0.0, 6.0)])
def test_shunting_bound_holds_on_every_step(start):
    """v_s stays in [−D, B] whatever the initial error (model.md §4, exact neuron step), and
    v_cmd in [−D − v_d, B + v_d]."""
    s = load_scenario("speed-jump", ["duration=4", f"reference.start=[{start[0]}, {start[1]}]"])
    out = run_oracle(s, 0)
    vs = out["traj"]["v_s"]
    c = s.controller
    assert np.all(vs >= -c.D) and np.all(vs <= c.B)
    assert np.max(np.abs(vs)) > 0.5 * min(c.B, c.D)  # the bound is actually approached
    v_d = s.reference.speed
    assert np.all(np.abs(out["traj"]["v_cmd"]) <= max(c.B, c.D) + v_d)


@pytest.mark.parametrize("law", ["bioinspired", "backstepping"])
def test_kinematic_v1_does_not_rise_beyond_second_order(law):
    """Kinematic mode (v = v_r, ω = ω_r): V1 rises by at most O(dt²) per step, over random
    initial errors with |e_θ| < π/2 (model.md, discretisation): bound 10 dt²; and it falls."""
    rng = np.random.default_rng(11)
    dt = 0.02
    for _ in range(4):
        dx, dy = rng.uniform(-1.0, 1.0, 2)
        dth = rng.uniform(-1.4, 1.4)
        pose = f"[{4.0 + dx}, {dy}, {math.pi / 2 + dth}]"
        s = load_scenario("paper-circle", [
            "duration=3", f"dt={dt}", "robot.mode=kinematic", "controller.dynamic=none",
            f"controller.kinematic={law}", f"robot.initial_pose={pose}"])
        out = run_oracle(s, 0)
        assert out["metrics"]["lyapunov_max_increase"] <= 10 * dt * dt
        V1 = out["traj"]["V1"]
        assert V1[-1] < 0.5 * V1[0]


def test_arc_and_rk4_agree_for_a_constant_velocity():
    """For V constant over the step the exact arc is exact, and RK4 matches it to O(dt⁵)."""
    a = arc(0.1, -0.2, 0.3, 1.5, 0.8, 0.01)
    b = rk4_unicycle(0.1, -0.2, 0.3, (1.5, 0.8), (1.5, 0.8), 0.01)
    assert np.allclose(a, b, rtol=0, atol=1e-13)
    # the series branch at tiny ω is continuous with sin h / h
    for h in (0.49e-4, 0.51e-4, 1e-7, 0.0):
        assert sinc_half(h) == pytest.approx(math.sin(h) / h if h else 1.0, rel=1e-15)


def test_merwe_weights_match_filterpy():
    """The oracle's Merwe weights equal FilterPy's (an independent source)."""
    from filterpy.kalman import MerweScaledSigmaPoints

    for n, alpha, beta, kappa in [(3, 1e-3, 2.0, 0.0), (7, 1e-3, 2.0, 0.0), (5, 0.5, 2.0, 1.0)]:
        lam, wm, wc = merwe_weights(n, alpha, beta, kappa)
        ref = MerweScaledSigmaPoints(n, alpha, beta, kappa)
        assert np.allclose(wm, ref.Wm, rtol=1e-14, atol=0)
        assert np.allclose(wc, ref.Wc, rtol=1e-14, atol=0)
        assert math.isclose(wm.sum(), 1.0, rel_tol=1e-9)


@pytest.mark.parametrize("alpha", [1e-3, 0.3, 1.0])
def test_ukf_on_a_linear_problem_is_a_kalman_filter(alpha):
    """Linear motion and an identity measurement: the UKF predict is x + b, F P Fᵀ + Q and the
    update is the KF's, to rounding magnified by the weights: at α = 1e-3, W_i ≈ 1.7e5 turns
    the last bit of X_s into ~5e-12 of the mean (atol 1e-10) and ~6e-12 of P (rtol 1e-8)."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 3))
    P = A @ A.T * 1e-2 + 1e-3 * np.eye(3)
    x = np.array([0.3, -1.2, 0.2])
    F = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.05], [0.02, 0.0, 1.0]])
    b = np.array([0.01, 0.02, -0.03])
    Q = np.diag([1e-4, 2e-4, 3e-4])

    def fx(X, w):
        return F @ X + b + np.array([w[0], w[1], 0.0])

    xp, Pp = ukf_predict(x, P, fx, 0, None, Q, alpha, 2.0, 0.0)
    assert np.allclose(xp, F @ x + b, rtol=0, atol=1e-10)
    assert np.allclose(Pp, F @ P @ F.T + Q, rtol=1e-8, atol=1e-14)

    # augmented with additive noise entering linearly: the same as additive
    Qw = np.diag([1e-4, 2e-4])
    xa, Pa = ukf_predict(x, P, fx, 2, Qw, np.zeros((3, 3)), alpha, 2.0, 0.0)
    Qfull = np.diag([1e-4, 2e-4, 0.0])
    assert np.allclose(xa, F @ x + b, rtol=0, atol=1e-10)
    assert np.allclose(Pa, F @ P @ F.T + Qfull, rtol=1e-8, atol=1e-14)

    z = np.array([0.35, -1.1, 0.25])
    R = np.diag([0.05**2, 0.05**2, 0.02**2])
    xu, Pu, nis_u = ukf_update(x, P, z, lambda X: np.array(X), (2,), lambda zh: R,
                               alpha, 2.0, 0.0)
    xk, Pk, nis_k = kf_update(x, P, z, np.eye(3), R)
    assert np.allclose(xu, xk, rtol=0, atol=1e-10)
    assert np.allclose(Pu, Pk, rtol=1e-8, atol=1e-14)
    assert nis_u == pytest.approx(nis_k, rel=1e-8)


def test_ranging_from_inside_and_outside_a_polygon():
    """Ray distances to the walls, and a point outside ranged from the nudged boundary point."""

    class Cfg:
        kind = "polygon"
        vertices = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 2.0), (0.0, 1.0)]

    ar = Arena(Cfg())
    assert ar.inside(1.0, 0.5) and not ar.inside(2.5, 0.5)
    assert ar.ray(1.0, 0.5, 0.0)[0] == pytest.approx(1.0)
    assert ar.ray(1.0, 0.5, math.pi / 2)[0] == pytest.approx(1.5)
    assert ar.ray(0.5, 1.0, math.pi / 4)[0] == pytest.approx(1.5 / math.sqrt(2))
    assert ar.outside_by(2.5, 0.5) == pytest.approx(0.5)
    assert ar.outside_by(1.0, 0.5) == 0.0
    qx, qy = ar.ranging_point(2.5, 0.5)
    assert ar.inside(qx, qy) and qx == pytest.approx(2.0, abs=2e-9)


def test_pset_trial_5_nees_is_consistent():
    """pset-trial-5 (matched noise model, augmented UKF): the pose NEES averaged over 50 seeds
    sits near its χ²(3) mean of 3 (docs/presets.md). Band [2.6, 3.5]: 50 runs × 100 correlated
    steps; the oracle gives about 3.06."""
    s = load_scenario("pset-trial-5", [])
    outs = [run_oracle(s, seed) for seed in range(50)]
    nees = np.mean([o["metrics"]["nees_mean"] for o in outs])
    assert 2.6 < nees < 3.5
    # the spiral's motor noise sends a few robots into a wall; they stop there
    left = [o for o in outs if o["status"] == "left_arena"]
    assert 0 < len(left) < 15
    for o in left:
        e = o["end_step"]
        assert o["metrics"]["steps_run"] == e + 1
        assert np.all(np.isnan(o["traj"]["x"][e + 1:])) and np.isfinite(o["traj"]["x"][e])


def test_estimated_straight_line_is_consistent():
    """paper-straight-ukf: the UKF's NEES over 20 seeds × 4 s near 3 (the preset was tuned for
    it, docs/presets.md); band [2.2, 4.0]."""
    s = load_scenario("paper-straight-ukf", ["duration=4"])
    nees = np.mean([run_oracle(s, seed)["metrics"]["nees_mean"] for seed in range(20)])
    assert 2.2 < nees < 4.0
