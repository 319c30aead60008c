"""diffdrive.filterpy.IMMEstimator against FilterPy's (oracle), and closed forms: identical
modes are one KF, a diagonal M never mixes, a missing reading leaves μ = c̄, likelihoods that
underflow keep their ratio."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy import kalman as fpk
from filterpy.common import Saver
from fp_helpers import close, close_attrs
from scipy.stats import multivariate_normal

from diffdrive import filterpy as ddk

STEPS = 60
POST = "x P x_post P_post mu cbar omega likelihood"


def random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.2 * np.eye(n))


def random_problem(r: int, seed: int) -> dict:
    """r modes on a 3-state, 2-reading, 1-input system: F, Q, B per mode, H, R shared or not,
    M row-stochastic, and readings of a trajectory that switches modes by M."""
    rng = np.random.default_rng(seed)
    n, m = 3, 2
    F = [np.eye(n) + 0.1 * rng.normal(size=(n, n)) for _ in range(r)]
    Q = [random_spd(rng, n, s) for s in np.geomspace(1e-3, 1.0, r)]
    B = [rng.normal(size=(n, 1)) for _ in range(r)]
    H = [rng.normal(size=(m, n)) for _ in range(r)]
    R = [random_spd(rng, m, 0.1) for _ in range(r)]
    M = rng.uniform(0.02, 0.2, size=(r, r)) + np.diag(np.full(r, 3.0))
    M /= M.sum(axis=1, keepdims=True)
    us = rng.normal(size=(STEPS, 1, 1))  # columns, as FilterPy's KF wants them with column x
    x, mode, zs = rng.normal(size=n), 0, []
    for k in range(STEPS):
        mode = rng.choice(r, p=M[mode])
        x = F[mode] @ x + B[mode] @ us[k, 0] + rng.multivariate_normal(np.zeros(n), Q[mode])
        zs.append(H[mode] @ x + rng.multivariate_normal(np.zeros(m), R[mode]))
    return dict(F=F, Q=Q, B=B, H=H, R=R, M=M, mu=rng.uniform(0.2, 1.0, r), us=us,
                zs=np.array(zs), x0=rng.normal(size=n), P0=random_spd(rng, n, 1.0))


def bank(mod, p: dict, column: bool = True) -> list:
    out = []
    for F, Q, B, H, R in zip(p["F"], p["Q"], p["B"], p["H"], p["R"], strict=True):
        f = mod.KalmanFilter(dim_x=3, dim_z=2, dim_u=1)
        f.x = p["x0"].reshape(3, 1) if column else p["x0"].copy()
        f.P = p["P0"].copy()
        f.F, f.Q, f.B, f.H, f.R = F, Q, B, H, R
        out.append(f)
    return out


def filters_close(ours: ddk.IMMEstimator, theirs: fpk.IMMEstimator) -> None:
    for a, b in zip(ours.filters, theirs.filters, strict=True):
        close_attrs(a, b, "x P")


@pytest.mark.parametrize(("r", "column"), [(2, True), (3, True), (3, False)])
def test_against_filterpy(r, column):
    """A random 2- or 3-mode problem, 60 predict/update cycles with an input: every filter's
    state and covariance, and the IMM's x, P, μ, c̄, ω and likelihoods, to 1e-10. x_prior is
    the priors' combination with c̄ (FilterPy weights them with the last μ: docs/api.md)."""
    p = random_problem(r, seed=10 + r)
    ours = ddk.IMMEstimator(bank(ddk, p, column), p["mu"], p["M"])
    theirs = fpk.IMMEstimator(bank(fpk, p, column), p["mu"], p["M"])
    close_attrs(ours, theirs, POST)
    for u, z in zip(p["us"], p["zs"], strict=True):
        z, u = (z.reshape(2, 1), u) if column else (z, u[0])
        ours.predict(u)
        theirs.predict(u)
        filters_close(ours, theirs)
        X = np.array([np.ravel(f.x) for f in theirs.filters])
        Ps = np.array([f.P for f in theirs.filters])
        w = theirs.cbar
        x_prior = w @ X
        d = X - x_prior
        P_prior = np.einsum("j,jab->ab", w, Ps + d[:, :, None] * d[:, None, :])
        close(np.ravel(ours.x_prior), x_prior)
        close(ours.P_prior, P_prior)
        ours.update(z)
        theirs.update(z)
        filters_close(ours, theirs)
        close_attrs(ours, theirs, POST)
        assert abs(ours.mu.sum() - 1.0) < 1e-14
        assert np.shape(ours.x) == np.shape(theirs.x)


def test_log_likelihood_is_the_mixture_density():
    p = random_problem(2, seed=4)
    ours = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    for u, z in zip(p["us"][:10], p["zs"][:10], strict=True):
        ours.predict(u)
        cbar = ours.cbar.copy()
        dens = [multivariate_normal(np.ravel(f.H @ f.x), f.H @ f.P @ f.H.T + f.R).pdf(z)
                for f in ours.filters]
        ours.update(z)
        assert abs(ours.log_likelihood - np.log(cbar @ dens)) < 1e-10


def test_identical_modes_are_one_kalman_filter():
    """With every mode the same model the IMM is that model's KF, and μ follows the Markov
    chain alone: μ_k = μ_0 Mᵏ."""
    p = random_problem(3, seed=7)
    for key in ("F", "Q", "B", "H", "R"):
        p[key] = [p[key][0]] * 3
    imm = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    kf = bank(fpk, p)[0]
    mu = p["mu"] / p["mu"].sum()
    for u, z in zip(p["us"], p["zs"], strict=True):
        imm.predict(u)
        kf.predict(u)
        imm.update(z)
        kf.update(z)
        mu = mu @ p["M"]
        close(imm.x, kf.x)
        close(imm.P, kf.P)
        close(imm.mu, mu)


def test_diagonal_M_never_mixes():
    """M = I: each filter runs as an independent KF from its own start, and μ_j ∝ μ0_j Π_k Λ_j,k
    with Λ the independent KFs' likelihoods (scipy's density)."""
    p = random_problem(3, seed=8)
    p["M"] = np.eye(3)
    imm = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    alone = bank(fpk, p)
    logw = np.log(p["mu"] / p["mu"].sum())
    for u, z in zip(p["us"], p["zs"], strict=True):
        imm.predict(u)
        for j, f in enumerate(alone):
            f.predict(u)
            S = f.H @ f.P @ f.H.T + f.R
            logw[j] += multivariate_normal(np.ravel(f.H @ f.x), S).logpdf(z)
            f.update(z)
        imm.update(z)
        for a, b in zip(imm.filters, alone, strict=True):
            close_attrs(a, b, "x P")
        mu = np.exp(logw - logw.max())
        close(imm.mu, mu / mu.sum(), 1e-9)


def test_missing_reading_leaves_the_predicted_mode_probabilities():
    """update(None): the filters keep their priors, μ = c̄ = μ M (FilterPy would reweight the
    modes by N(0; 0, S_j) of their last S), and the next cycle goes on from there."""
    p = random_problem(2, seed=9)
    ours = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    theirs = fpk.IMMEstimator(bank(fpk, p), p["mu"], p["M"])
    for k, (u, z) in enumerate(zip(p["us"][:20], p["zs"][:20], strict=True)):
        ours.predict(u)
        theirs.predict(u)
        if k % 4 == 3:
            mu = ours.mu @ p["M"]
            ours.update(None)
            for f in theirs.filters:
                f.update(None)
            theirs.mu = mu  # what a missing reading should give
            theirs._compute_mixing_probabilities()
            theirs._compute_state_estimate()
            close(ours.mu, mu)
            np.testing.assert_array_equal(ours.likelihood, 1.0)
        else:
            ours.update(z)
            theirs.update(z)
        filters_close(ours, theirs)
        close_attrs(ours, theirs, "x P mu cbar omega")


def test_likelihoods_that_underflow_keep_their_ratio():
    """A reading 1e3 σ off: every mode's likelihood underflows; FilterPy floors them all at
    the smallest float (μ ← c̄), the drop-in keeps exp(ll_1 − ll_2) from the log-likelihoods."""
    p = random_problem(2, seed=11)
    ours = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    theirs = fpk.IMMEstimator(bank(fpk, p), p["mu"], p["M"])
    for imm in (ours, theirs):
        imm.predict(p["us"][0])
    cbar = ours.cbar.copy()
    z = np.array([[1e3], [-1e3]])
    ours.update(z)
    theirs.update(z)
    close(theirs.mu, cbar)  # FilterPy's: no information left
    ll = np.array([f.log_likelihood for f in ours.filters])
    assert np.all(ll < -1000.0)
    w = cbar * np.exp(ll - ll.max())
    close(ours.mu, w / w.sum())
    assert ours.mu.max() > 0.99  # one mode explains the reading far better


def test_with_filterpys_filters_and_unscented_filters():
    """The drop-in IMM runs FilterPy's own filters (the same numbers as with the drop-in's),
    and UKF modes: the drop-in's UKFs in the drop-in IMM equal FilterPy's in FilterPy's."""
    p = random_problem(2, seed=12)
    a = ddk.IMMEstimator(bank(fpk, p), p["mu"], p["M"])
    b = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    for u, z in zip(p["us"][:20], p["zs"][:20], strict=True):
        for imm in (a, b):
            imm.predict(u)
            imm.update(z.reshape(2, 1))
        close_attrs(a, b, POST)

    def ukfs(mod):
        out = []
        for q in (1e-3, 0.3):
            f = mod.UnscentedKalmanFilter(
                2, 1, 0.1, lambda x: np.array([np.hypot(x[0] - 5.0, x[1])]),
                lambda x, dt: np.array([x[0] + dt * x[1], x[1]]),
                mod.MerweScaledSigmaPoints(2, 0.3, 2.0, 0.0))
            f.x = np.array([0.0, 1.0])
            f.Q = q * np.eye(2)
            f.R = np.array([[0.01]])
            out.append(f)
        return out

    M = np.array([[0.95, 0.05], [0.1, 0.9]])
    ours = ddk.IMMEstimator(ukfs(ddk), [0.5, 0.5], M)
    theirs = fpk.IMMEstimator(ukfs(fpk), [0.5, 0.5], M)
    rng = np.random.default_rng(3)
    for k in range(30):
        z = np.array([abs(5.0 - 0.1 * k) + 0.1 * rng.normal()])
        for imm in (ours, theirs):
            imm.predict()
            imm.update(z)
        filters_close(ours, theirs)
        close_attrs(ours, theirs, POST)


def test_saver_and_repr():
    p = random_problem(2, seed=13)
    imm = ddk.IMMEstimator(bank(ddk, p), p["mu"], p["M"])
    s = Saver(imm)
    for u, z in zip(p["us"][:5], p["zs"][:5], strict=True):
        imm.predict(u)
        imm.update(z)
        s.save()
    s.to_array()
    assert s.mu.shape == (5, 2) and s.x.shape == (5, 3, 1)
    assert "IMMEstimator object" in repr(imm)


def test_bad_banks():
    ca, cv = ddk.KalmanFilter(3, 1), ddk.KalmanFilter(2, 1)
    M = np.array([[0.97, 0.03], [0.03, 0.97]])
    with pytest.raises(ValueError, match="same state dimension"):
        ddk.IMMEstimator([ca, cv], (0.5, 0.5), M)
    with pytest.raises(ValueError, match="at least two"):
        ddk.IMMEstimator([ca], (1.0,), M)
    with pytest.raises(ValueError, match=r"\(2, 2\) matrix"):
        ddk.IMMEstimator([ca, ddk.KalmanFilter(3, 1)], (0.5, 0.5), np.eye(3))
    with pytest.raises(ValueError, match="mu must be"):
        ddk.IMMEstimator([ca, ddk.KalmanFilter(3, 1)], (0.5, -0.5), M)
