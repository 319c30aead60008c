"""The batched IMM (diffdrive.estimation.imm) against the drop-in IMM member by member and
against FilterPy's IMM; its KF kernels against numpy; closed forms of its pieces (sequential
updates are the joint one, a masked member keeps its prediction, underflow, unreachable
modes); the velocity modes' projections."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy import kalman as fpk
from scipy.stats import multivariate_normal

from diffdrive import filterpy as ddk
from diffdrive.estimation import loop as L
from diffdrive.estimation.imm import (
    IMMEstimator,
    imm_work,
    mixing_probabilities,
    mode_probabilities,
    velocity_modes,
)
from diffdrive.estimation.linalg import CovarianceError
from diffdrive.models.kinematics import body_to_wheels
from diffdrive.models.params import RobotParams

N, R, NX, NZ, STEPS = 4, 3, 3, 2, 60


def _spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.2 * np.eye(n))


@pytest.fixture(scope="module")
def problem() -> dict:
    """3 modes, 3 states, 2 readings, 2 inputs; N = 4 members with their own start, inputs
    and readings."""
    rng = np.random.default_rng(21)
    F = np.stack([np.eye(NX) + 0.1 * rng.normal(size=(NX, NX)) for _ in range(R)])
    Q = np.stack([_spd(rng, NX, s) for s in (1e-3, 0.05, 1.0)])
    B = rng.normal(size=(R, NX, 2))
    H = rng.normal(size=(R, NZ, NX))
    Rm = np.stack([_spd(rng, NZ, 0.1) for _ in range(R)])
    M = rng.uniform(0.02, 0.2, size=(R, R)) + 3.0 * np.eye(R)
    M /= M.sum(axis=1, keepdims=True)
    return dict(F=F, Q=Q, B=B, H=H, R=Rm, M=M, mu=rng.uniform(0.2, 1.0, size=(N, R)),
                x0=rng.normal(size=(N, NX)), P0=np.stack([_spd(rng, NX, 1.0) for _ in range(N)]),
                us=rng.normal(size=(STEPS, N, 2)), zs=3.0 * rng.normal(size=(STEPS, N, NZ)))


def batched(p: dict) -> IMMEstimator:
    imm = IMMEstimator(NX, NZ, p["M"], mu=p["mu"], dim_u=2, batch=N)
    imm.F, imm.Q, imm.B, imm.H, imm.R = p["F"], p["Q"], p["B"], p["H"], p["R"]
    imm.x_modes = np.repeat(p["x0"][:, None], R, axis=1)
    imm.P_modes = np.repeat(p["P0"][:, None], R, axis=1)
    return imm


def dropin(mod, p: dict, i: int):
    fs = []
    for j in range(R):
        f = mod.KalmanFilter(NX, NZ, 2)
        f.x = p["x0"][i].reshape(NX, 1).copy()
        f.P = p["P0"][i].copy()
        f.F, f.Q, f.B, f.H, f.R = p["F"][j], p["Q"][j], p["B"][j], p["H"][j], p["R"][j]
        fs.append(f)
    return mod.IMMEstimator(fs, p["mu"][i], p["M"])


def rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


def test_matches_the_dropin_and_filterpy_member_by_member(problem):
    """60 steps, N = 4: every member's modes, μ, x, P equal the drop-in IMM's (drop-in KFs:
    numpy's batched cores) and FilterPy's IMM (FilterPy's KFs) run on that member, to 1e-10.
    The batched μ after a predict is c̄ (the predicted mode probabilities)."""
    p = problem
    imm = batched(p)
    ours = [dropin(ddk, p, i) for i in range(N)]
    theirs = [dropin(fpk, p, i) for i in range(N)]
    worst = 0.0
    for k in range(STEPS):
        imm.predict(p["us"][k])
        for i in range(N):
            u = p["us"][k, i].reshape(2, 1)
            ours[i].predict(u)
            theirs[i].predict(u)
            for a in (ours[i], theirs[i]):
                worst = max(worst, rel(imm.x_modes[i], [np.ravel(f.x) for f in a.filters]),
                            rel(imm.P_modes[i], [f.P for f in a.filters]),
                            rel(imm.mu[i], a.cbar), rel(imm.cbar[i], a.cbar))
            worst = max(worst, rel(imm.x[i], np.ravel(ours[i].x_prior)),
                        rel(imm.P[i], ours[i].P_prior))
        imm.update(p["zs"][k])
        for i in range(N):
            z = p["zs"][k, i].reshape(NZ, 1)
            ours[i].update(z)
            theirs[i].update(z)
            for a in (ours[i], theirs[i]):
                worst = max(worst, rel(imm.x_modes[i], [np.ravel(f.x) for f in a.filters]),
                            rel(imm.P_modes[i], [f.P for f in a.filters]),
                            rel(imm.mu[i], a.mu), rel(imm.x[i], np.ravel(a.x)),
                            rel(imm.P[i], a.P), rel(imm.likelihood[i], a.likelihood))
            worst = max(worst, rel(imm.log_likelihood[i], ours[i].log_likelihood))
        np.testing.assert_allclose(imm.mu.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    assert worst < 1e-10
    assert imm.step == STEPS and np.all(imm.repairs == 0)


def test_sequential_updates_are_the_joint_update(problem):
    """Two readings in one step, one update each, give the modes, μ and log-likelihood of one
    update with the stacked reading (independent noises: H = [H1; H2], R = blockdiag)."""
    p = problem
    a, b = batched(p), batched(p)
    H2 = np.random.default_rng(2).normal(size=(R, 1, NX))
    R2 = np.full((R, 1, 1), 0.3)
    Hj = np.concatenate([p["H"], H2], axis=1)
    Rj = np.zeros((R, NZ + 1, NZ + 1))
    Rj[:, :NZ, :NZ], Rj[:, NZ:, NZ:] = p["R"], R2
    for k in range(10):
        z2 = p["zs"][k, :, :1] * 0.5
        for imm in (a, b):
            imm.predict(p["us"][k])
        a.update(p["zs"][k])
        a.update(z2, H=H2, R=R2)
        b.update(np.concatenate([p["zs"][k], z2], axis=1), H=Hj, R=Rj)
        for name in ("x_modes", "P_modes", "mu", "x", "P", "log_likelihood"):
            assert rel(getattr(a, name), getattr(b, name)) < 1e-10, name


def test_a_member_without_a_reading_keeps_its_prediction(problem):
    p = problem
    imm = batched(p)
    imm.predict(p["us"][0])
    x, P, mu, cbar = imm.x.copy(), imm.P.copy(), imm.mu.copy(), imm.cbar.copy()
    mask = np.array([True, False, True, False])
    z = p["zs"][0].copy()
    z[~mask] = np.nan  # not read
    imm.update(z, mask=mask)
    np.testing.assert_array_equal(imm.x[~mask], x[~mask])
    np.testing.assert_array_equal(imm.P[~mask], P[~mask])
    np.testing.assert_array_equal(imm.mu[~mask], cbar[~mask])
    assert np.all(imm.log_likelihood[~mask] == 0.0)
    assert np.all(np.abs(imm.mu[mask] - mu[mask]) > 0.0)
    imm.update(None)  # nothing
    np.testing.assert_array_equal(imm.x[~mask], x[~mask])


def test_unbatched_and_errors(problem):
    p = problem
    one = IMMEstimator(NX, NZ, p["M"], dim_u=2)
    one.F, one.Q, one.B, one.H, one.R = p["F"], p["Q"], p["B"], p["H"], p["R"]
    one.x_modes = np.tile(p["x0"][0], (R, 1))
    assert one.x.shape == (NX,) and one.mu.shape == (R,) and one.P_modes.shape == (R, NX, NX)
    one.predict(p["us"][0, 0])
    one.update(p["zs"][0, 0])
    assert one.x.shape == (NX,) and abs(one.mu.sum() - 1.0) < 1e-15
    with pytest.raises(ValueError, match="rows must sum to 1"):
        IMMEstimator(NX, NZ, np.full((R, R), 0.5))
    with pytest.raises(ValueError, match="shape"):
        one.F = np.eye(NX + 1)
    one.x_modes = np.full((R, NX), np.inf)
    x = one.x.copy()
    with pytest.raises(CovarianceError, match="prediction"):
        one.predict(p["us"][0, 0])
    np.testing.assert_array_equal(one.x, x)  # left as it was


def test_mode_probabilities_closed_forms():
    """μ ∝ w e^ll without underflow at ll ≈ −2000 (e^−2000 = 0 in floats); NaN and −inf
    likelihoods count as 0; all zero gives μ = w and −inf."""
    mu = np.empty(3)
    w = np.array([0.2, 0.3, 0.5])
    ll = np.array([-2000.0, -2001.0, -np.inf])
    out = mode_probabilities(w, ll, mu)
    expect = np.array([0.2, 0.3 * math.exp(-1.0), 0.0])
    np.testing.assert_allclose(mu, expect / expect.sum(), rtol=1e-15)
    assert out == pytest.approx(-2000.0 + math.log(0.2 + 0.3 * math.exp(-1.0)), rel=1e-15)
    assert mode_probabilities(w, np.array([np.nan, 0.0, np.nan]), mu) == pytest.approx(
        math.log(0.3))
    np.testing.assert_array_equal(mu, [0.0, 1.0, 0.0])
    assert mode_probabilities(w, np.full(3, -np.inf), mu) == -np.inf
    np.testing.assert_allclose(mu, w)


def test_an_unreachable_mode_keeps_its_own_estimate():
    """M = I and μ_2 = 0: c̄_2 = 0, ω[:, 2] = e_2 (FilterPy: 0/0, NaN)."""
    cbar, omega = np.empty(3), np.empty((3, 3))
    mixing_probabilities(np.array([0.4, 0.6, 0.0]), np.eye(3), cbar, omega)
    np.testing.assert_array_equal(cbar, [0.4, 0.6, 0.0])
    np.testing.assert_array_equal(omega, np.eye(3))
    M = np.array([[0.9, 0.1, 0.0], [0.2, 0.8, 0.0], [0.3, 0.3, 0.4]])
    mu = np.array([0.5, 0.5, 0.0])
    mixing_probabilities(mu, M, cbar, omega)
    np.testing.assert_allclose(cbar, mu @ M, rtol=1e-15)
    np.testing.assert_allclose(omega[:, :2], M[:, :2] * mu[:, None] / cbar[:2], rtol=1e-15)
    np.testing.assert_array_equal(omega[:, 2], [0.0, 0.0, 1.0])


@pytest.mark.parametrize("n,m", [(2, 1), (2, 2), (3, 2), (5, 3)])
def test_linear_predict_and_update_against_numpy(n, m):
    """The loop's KF kernels: x ← F x + b, P ← F P Fᵀ + Q; Joseph update with NIS and
    log N(y; 0, S) (scipy's density)."""
    rng = np.random.default_rng(n * 10 + m)
    F, Q, P = rng.normal(size=(n, n)), _spd(rng, n, 0.3), _spd(rng, n, 1.0)
    x, b = rng.normal(size=n), rng.normal(size=n)
    H, Rm, z = rng.normal(size=(m, n)), _spd(rng, m, 0.2), rng.normal(size=m)
    work = imm_work(1, n, m)
    xk, Pk = x.copy(), P.copy()
    assert L.linear_predict(xk, Pk, n, F, b, Q, work[0], work[1], work[2]) == 0
    xe, Pe = F @ x + b, F @ P @ F.T + Q
    np.testing.assert_allclose(xk, xe, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(Pk, Pe, rtol=1e-13, atol=1e-14)
    y = z - H @ xk
    S, SI, C, K, Lm, T, A, B = (np.zeros((2 * max(n, m) + 1, 2 * max(n, m) + 1))
                                for _ in range(8))
    rc, nis, ll = L.linear_update(xk, Pk, n, H, Rm, m, y.copy(), S, SI, C, K, Lm, T, A, B)
    Se = H @ Pe @ H.T + Rm
    Ke = Pe @ H.T @ np.linalg.inv(Se)
    IKH = np.eye(n) - Ke @ H
    assert rc == 0
    np.testing.assert_allclose(xk, xe + Ke @ y, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(Pk, IKH @ Pe @ IKH.T + Ke @ Rm @ Ke.T, rtol=1e-11, atol=1e-13)
    assert nis == pytest.approx(y @ np.linalg.solve(Se, y), rel=1e-12)
    assert ll == pytest.approx(multivariate_normal(np.zeros(m), Se).logpdf(y), rel=1e-12)


def test_velocity_modes_are_the_stuck_wheels_projections():
    """stuck_left's F = Π: Π V has a left wheel rate of 0, Π² = Π, and Π leaves a V whose
    left rate is 0 alone; B = Π Bv, Q = Π Q_V Πᵀ + floor·I; the slipping mode's gyro R grows."""
    p = RobotParams(m=10.0, I=0.1, l=0.3, r=0.05)
    Bv = np.array([[0.001, 0.001], [0.1, -0.1]])
    QV = np.diag([1e-6, 1e-4])
    md = velocity_modes(Bv, QV, p.l, p.r, slip_omega_std=0.05, stuck=("left", "right"))
    assert md.names == ("normal", "slipping", "stuck_left", "stuck_right")
    np.testing.assert_array_equal(md.F[0], np.eye(2))
    rng = np.random.default_rng(0)
    for j, wheel in ((2, 0), (3, 1)):
        Pi = md.F[j]
        V = rng.normal(size=(5, 2))
        rates = body_to_wheels(V @ Pi.T, p)
        np.testing.assert_allclose(rates[:, wheel], 0.0, atol=1e-14)
        np.testing.assert_allclose(rates[:, 1 - wheel], body_to_wheels(V, p)[:, 1 - wheel],
                                   rtol=1e-13)
        np.testing.assert_allclose(Pi @ Pi, Pi, atol=1e-14)
        np.testing.assert_allclose(md.B[j], Pi @ Bv, rtol=1e-15)
        np.testing.assert_allclose(md.Q[j], Pi @ QV @ Pi.T + 1e-9 * np.eye(2), rtol=1e-15)
    np.testing.assert_allclose(md.gyro_R(0.01)[:, 0, 0], [1e-4, 1e-4 + 0.0025, 1e-4, 1e-4])
    with pytest.raises(ValueError, match="'left' or 'right'"):
        velocity_modes(Bv, QV, p.l, p.r, stuck=("middle",))
