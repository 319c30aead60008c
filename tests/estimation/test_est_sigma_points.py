"""Sigma points and weights against FilterPy's."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import JulierSigmaPoints as FJulier
from filterpy.kalman import MerweScaledSigmaPoints as FMerwe

from diffdrive.estimation import JulierSigmaPoints, MerweScaledSigmaPoints, angle_residual


def _random_spd(rng: np.random.Generator, n: int, N: int) -> np.ndarray:
    A = rng.standard_normal((N, n, n))
    return A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
@pytest.mark.parametrize("params", [(1e-3, 2.0, 0.0), (0.5, 2.0, 1.0), (1.0, 0.0, 3.0)])
def test_merwe_matches_filterpy(n, params):
    rng = np.random.default_rng(n)
    alpha, beta, kappa = params
    ours = MerweScaledSigmaPoints(n, alpha, beta, kappa)
    ref = FMerwe(n, alpha, beta, kappa)
    np.testing.assert_allclose(ours.Wm, ref.Wm, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ours.Wc, ref.Wc, rtol=1e-12, atol=1e-12)
    assert ours.num_sigmas() == ref.num_sigmas() == 2 * n + 1
    N = 5
    x = rng.standard_normal((N, n))
    P = _random_spd(rng, n, N)
    batch = ours.sigma_points(x, P)
    assert batch.shape == (N, 2 * n + 1, n)
    for i in range(N):
        expected = ref.sigma_points(x[i], P[i])
        np.testing.assert_allclose(batch[i], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours.sigma_points(x[i], P[i]), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("n", "kappa"), [(1, 0.0), (1, 2.0), (3, 0.0), (3, 1.0), (3, -1.0), (5, 0.0), (5, -2.0)]
)
def test_julier_matches_filterpy(n, kappa):
    rng = np.random.default_rng(10 + n)
    ours = JulierSigmaPoints(n, kappa)
    ref = FJulier(n, kappa)
    np.testing.assert_allclose(ours.Wm, ref.Wm, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ours.Wc, ref.Wc, rtol=1e-12, atol=1e-12)
    x = rng.standard_normal((3, n))
    P = _random_spd(rng, n, 3)
    got = ours.sigma_points(x, P)
    for i in range(3):
        np.testing.assert_allclose(got[i], ref.sigma_points(x[i], P[i]), rtol=0, atol=1e-12)


def test_weights_sum_and_moments():
    """The points reproduce mean and covariance exactly (an identity, independent of FilterPy)."""
    rng = np.random.default_rng(3)
    pts = MerweScaledSigmaPoints(4, 0.3, 2.0, 0.5)
    assert pts.Wm.sum() == pytest.approx(1.0, abs=1e-12)
    x = rng.standard_normal((6, 4))
    P = _random_spd(rng, 4, 6)
    s = pts.sigma_points(x, P)
    mean = np.einsum("s,nsi->ni", pts.Wm, s)
    d = s - x[:, None]
    # Wc differs from Wm only at the centre point, whose residual is zero.
    cov = np.einsum("s,nsi,nsj->nij", pts.Wc, d, d)
    np.testing.assert_allclose(mean, x, atol=1e-12)
    np.testing.assert_allclose(cov, P, atol=1e-10)


def test_subtract_hook_and_scalar_inputs_match_filterpy():
    res = angle_residual(0)
    ours = MerweScaledSigmaPoints(1, 1.0, 2.0, 2.0, subtract=res)
    ref = FMerwe(1, 1.0, 2.0, 2.0, subtract=res)
    np.testing.assert_allclose(ours.sigma_points(3.0, 4.0), ref.sigma_points(3.0, 4.0), atol=1e-12)


def test_custom_sqrt_method_rows_are_offsets():
    rng = np.random.default_rng(4)
    P = _random_spd(rng, 3, 2)
    x = np.zeros((2, 3))

    def sym_sqrt(C: np.ndarray) -> np.ndarray:  # batched symmetric square root
        w, V = np.linalg.eigh(C)
        return V @ (np.sqrt(w)[..., None] * np.swapaxes(V, 1, 2))

    pts = MerweScaledSigmaPoints(3, 0.7, 2.0, 0.0, sqrt_method=sym_sqrt)
    s = pts.sigma_points(x, P)
    c = pts.scale
    for i in range(2):
        root = sym_sqrt(c * P[i : i + 1])[0]
        np.testing.assert_allclose(s[i, 1:4], root, atol=1e-12)
        np.testing.assert_allclose(s[i, 4:], -root, atol=1e-12)
