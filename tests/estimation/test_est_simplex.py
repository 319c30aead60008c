"""Simplex sigma points in the batched API: FilterPy's points (oracle), the exact mean and
covariance they encode (closed form), and the batched UKF with them against FilterPy's."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import SimplexSigmaPoints as FPSimplex
from filterpy.kalman import UnscentedKalmanFilter as FPUKF

from diffdrive.estimation import SimplexSigmaPoints, UnscentedKalmanFilter, unscented_transform


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_points_and_their_moments(n):
    rng = np.random.default_rng(n)
    A = rng.normal(size=(4, n, n))
    P = A @ np.swapaxes(A, -1, -2) + np.eye(n)
    x = rng.normal(size=(4, n))
    pts = SimplexSigmaPoints(n)
    s = pts.sigma_points(x, P)
    assert s.shape == (4, n + 1, n)
    for i in range(4):
        np.testing.assert_allclose(s[i], FPSimplex(n).sigma_points(x[i], P[i]), atol=1e-12)
    m, C = unscented_transform(s, pts.Wm, pts.Wc)  # n + 1 points carry the moments exactly
    np.testing.assert_allclose(m, x, atol=1e-12)
    np.testing.assert_allclose(C, P, atol=1e-12)


def test_batched_ukf_with_simplex_points():
    def fx(s, dt):
        return np.stack([s[..., 0] + dt * s[..., 1], s[..., 1]], axis=-1)

    def hx(s):
        return np.sqrt(s[..., :1] ** 2 + 4.0)

    N = 3
    ukf = UnscentedKalmanFilter(2, 1, 0.1, hx, fx, SimplexSigmaPoints(2), batch=N)
    ukf.x = np.array([[0.1, 1.0], [0.0, 0.5], [-0.2, 1.5]])
    ukf.Q, ukf.R = np.eye(2) * 1e-3, 0.25
    ref = []
    for i in range(N):
        f = FPUKF(2, 1, 0.1, lambda x: hx(x[None])[0], lambda x, dt: fx(x[None], dt)[0],
                  FPSimplex(2))
        f.x, f.Q, f.R = ukf.x[i].copy(), ukf.Q, 0.25
        ref.append(f)
    rng = np.random.default_rng(0)
    for k in range(15):
        z = np.sqrt((0.1 * k) ** 2 + 4.0) + rng.normal(size=(N, 1)) * 0.1
        ukf.predict()
        ukf.update(z)
        for i, f in enumerate(ref):
            f.predict()
            f.update(z[i])
    for i, f in enumerate(ref):
        np.testing.assert_allclose(ukf.x[i], f.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ukf.P[i], f.P, rtol=1e-10, atol=1e-10)
