"""The loop's small dense algebra (diffdrive.estimation.loop) against numpy's LAPACK, for the
written-out sizes (n ≤ 3) and the general loops (n = 4 … 7)."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation import loop as L


def _spd(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def _pad(M: np.ndarray) -> np.ndarray:
    out = np.zeros((16, 16))
    out[: M.shape[0], : M.shape[1]] = M
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cholesky_inverse_and_nees_match_lapack(n, seed):
    S = _spd(n, seed)
    Lm, out, tmp, tmp2 = (np.zeros((16, 16)) for _ in range(4))
    assert L.cholesky(_pad(S), n, Lm)
    np.testing.assert_allclose(Lm[:n, :n], np.linalg.cholesky(S), rtol=0, atol=1e-12)
    assert np.all(np.triu(Lm[:n, :n], 1) == 0.0)
    L.inverse_from_cholesky(Lm, n, out, tmp)
    np.testing.assert_allclose(out[:n, :n], np.linalg.inv(S), rtol=1e-11, atol=1e-12)
    e = np.zeros(16)
    e[:n] = np.random.default_rng(seed + 10).normal(size=n)
    nees = L.nees(e, _pad(S), n, Lm, tmp)
    assert nees == pytest.approx(float(e[:n] @ np.linalg.solve(S, e[:n])), rel=1e-11)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_not_positive_definite_is_refused_then_repaired(n):
    S = _spd(n, 3)
    w, V = np.linalg.eigh(S)
    w[0] = -0.5  # one negative eigenvalue
    A = _pad(V @ np.diag(w) @ V.T)
    Lm = np.zeros((16, 16))
    assert not L.cholesky(A, n, Lm)
    assert L.repair(A, n, Lm) == 1
    repaired = A[:n, :n]
    assert np.linalg.eigvalsh(repaired).min() > 0.0
    # only the negative direction moved: the others keep their eigenvalues
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(repaired))[1:], np.sort(w)[1:],
                               rtol=1e-9)
    assert L.repair(_pad(np.full((n, n), np.nan)), n, Lm) == -1


def test_kernels_are_callable_from_python():
    """Every layer's kernels are plain numba functions that Python may call too (a kernel
    compiled without its CPython wrapper would crash the interpreter instead)."""
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from diffdrive.models import kernels as M\n"
            "from diffdrive.control import kernels as C\n"
            "from diffdrive.estimation import loop as L\n"
            "from diffdrive.sensors import kernels as S\n"
            "print(M.arc_step(0.0, 0.0, 0.0, 1.0, 0.0, 0.1)[0])\n"
            "print(C.shunting_step(0.0, 1.0, 5.0, 3.0, 3.0, 0.1))\n"
            "print(L.cholesky(np.eye(16), 3, np.zeros((16, 16))))\n"
            "print(S.normal_cdf(0.0))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-500:]
    lines = r.stdout.split()
    assert float(lines[0]) == pytest.approx(0.1) and lines[2] == "True"
    assert float(lines[3]) == 0.5


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("scale", [0.3, 3.0, 30.0])  # y near the mean, in the tail, far out
def test_the_contaminated_normal_s_density_and_inlier_odds_match_scipy(m, scale):
    """log[(1 − ε) N(y; 0, S) + ε N(y; 0, κ²S)] and w = (1 − ε) N / ((1 − ε) N + ε N_out) from
    the NIS and log det S alone, against scipy's two densities summed directly; without
    outliers (log ε = −inf) the Gaussian's, w = 1."""
    from scipy.stats import multivariate_normal

    S = _spd(m, m)
    y = scale * np.random.default_rng(m).normal(size=m)
    eps, kappa = 0.03, 7.0
    nis = float(y @ np.linalg.solve(S, y))
    logdet = float(np.linalg.slogdet(S)[1])
    f_in = (1 - eps) * multivariate_normal(cov=S).pdf(y)
    f_out = eps * multivariate_normal(cov=kappa ** 2 * S).pdf(y)
    got = L.contaminated_loglik(nis, logdet, m, np.log(eps), kappa ** 2)
    assert got == pytest.approx(np.log(f_in + f_out), rel=1e-12, abs=1e-12)
    w = L.inlier_probability(nis, m, np.log(eps), kappa ** 2)
    assert w == pytest.approx(f_in / (f_in + f_out), rel=1e-10, abs=1e-300)
    assert L.contaminated_loglik(nis, logdet, m, -np.inf, kappa ** 2) == pytest.approx(
        multivariate_normal(cov=S).logpdf(y), rel=1e-12)
    assert L.inlier_probability(nis, m, -np.inf, kappa ** 2) == 1.0


def test_the_collapse_of_an_update_is_the_two_hypotheses_moments():
    """collapse_update: the Gaussian with the mean and covariance of w N(x⁺, P⁺) +
    (1 − w) N(x₀, P₀), against the mixture's moments from 400 000 draws of it (numpy), and
    the angle's difference taken the short way round."""
    x0, P0 = np.array([0.1, -0.2, 3.1]), _spd(3, 4) * 0.01
    x1, P1 = np.array([0.3, -0.1, -3.1]), _spd(3, 5) * 0.005  # θ: 0.083 rad past ±π
    w = 0.7
    x, P, G, Lm = x1.copy(), _pad(P1), np.zeros((16, 16)), np.zeros((16, 16))
    L.keep_prior(x0.copy(), _pad(P0), 3, G)
    assert L.collapse_update(x, P, 3, G, w, 2, Lm) == 0
    rng = np.random.default_rng(6)
    n = 400_000
    pick = rng.random(n) < w
    x1u = x1 + np.array([0, 0, 2 * np.pi])  # the updated θ unwrapped next to the prior's
    draws = np.where(pick[:, None], rng.multivariate_normal(x1u, P1, n),
                     rng.multivariate_normal(x0, P0, n))
    mean = draws.mean(axis=0)
    np.testing.assert_allclose(x[:2], mean[:2], atol=2e-3)
    assert (x[2] - mean[2] + np.pi) % (2 * np.pi) - np.pi == pytest.approx(0.0, abs=2e-3)
    np.testing.assert_allclose(P[:3, :3], np.cov(draws.T), rtol=0.02, atol=2e-5)
