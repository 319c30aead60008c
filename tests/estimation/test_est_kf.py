"""Linear Kalman filter against FilterPy; UKF and augmented UKF against the KF on linear models."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FKF

from diffdrive.estimation import (
    AugmentedUnscentedKalmanFilter,
    JulierSigmaPoints,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    aukf_predict,
    kf_predict,
    kf_update,
    ukf_update,
)

DT = 0.1
# constant-velocity model in 2-D with an acceleration input: state (x, y, vx, vy)
F = np.array([[1, 0, DT, 0], [0, 1, 0, DT], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
B = np.array([[0.5 * DT**2, 0], [0, 0.5 * DT**2], [DT, 0], [0, DT]])
H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]])
Q = np.diag([1e-4, 2e-4, 1e-3, 3e-3])
R = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])
P0 = np.diag([1.0, 2.0, 0.5, 0.5])


def _filterpy(i: int) -> FKF:
    f = FKF(dim_x=4, dim_z=3, dim_u=2)
    f.x = np.array([[i], [-i], [1.0], [0.5]], dtype=float)
    f.F, f.B, f.H, f.Q, f.R, f.P = F.copy(), B.copy(), H.copy(), Q.copy(), R.copy(), P0.copy()
    return f


def _data(N: int, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    u = rng.normal(0, 1.0, (steps, N, 2))
    z = rng.normal(0, 1.0, (steps, N, 3)) + np.arange(steps)[:, None, None] * 0.1
    return u, z


def test_kf_equals_filterpy_batched():
    N, steps = 5, 60
    refs = [_filterpy(i) for i in range(N)]
    kf = KalmanFilter(4, 3, dim_u=2, batch=N)
    kf.x = np.array([f.x[:, 0] for f in refs])
    kf.F, kf.B, kf.H, kf.Q, kf.R, kf.P = F, B, H, Q, R, P0
    u, z = _data(N, steps)
    for k in range(steps):
        kf.predict(u=u[k])
        for i, f in enumerate(refs):
            f.predict(u=u[k, i][:, None])
            np.testing.assert_allclose(kf.x[i], f.x[:, 0], rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.P[i], f.P, rtol=0, atol=1e-10)
        kf.update(z[k])
        for i, f in enumerate(refs):
            f.update(z[k, i])
            np.testing.assert_allclose(kf.x[i], f.x[:, 0], rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.P[i], f.P, rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.K[i], f.K, rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.y[i], f.y[:, 0], rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.S[i], f.S, rtol=0, atol=1e-10)
            assert kf.log_likelihood[i] == pytest.approx(f.log_likelihood, abs=1e-9)
    assert (kf.repairs == 0).all()


def test_kf_unbatched_and_per_member_matrices():
    """Per-member F (N, n, n) and R (N, m, m) against separate FilterPy filters."""
    N, steps = 3, 30
    rng = np.random.default_rng(1)
    Fs = np.stack([F * (1 + 0.01 * i) for i in range(N)])
    Rs = np.stack([R * (1 + i) for i in range(N)])
    refs = [_filterpy(i) for i in range(N)]
    for i, f in enumerate(refs):
        f.F, f.R = Fs[i].copy(), Rs[i].copy()
    kf = KalmanFilter(4, 3, dim_u=2, batch=N)
    kf.x = np.array([f.x[:, 0] for f in refs])
    kf.F, kf.B, kf.H, kf.Q, kf.R, kf.P = Fs, B, H, Q, Rs, P0
    single = KalmanFilter(4, 3, dim_u=2)
    single.x, single.F, single.B, single.H, single.Q, single.R, single.P = (
        refs[0].x.copy(), Fs[0], B, H, Q, Rs[0], P0)
    for _ in range(steps):
        u = rng.normal(size=(N, 2))
        z = rng.normal(size=(N, 3))
        kf.predict(u=u)
        kf.update(z)
        single.predict(u=u[0])
        single.update(z[0])
        for i, f in enumerate(refs):
            f.predict(u=u[i][:, None])
            f.update(z[i])
            np.testing.assert_allclose(kf.x[i], f.x[:, 0], rtol=0, atol=1e-10)
            np.testing.assert_allclose(kf.P[i], f.P, rtol=0, atol=1e-10)
    assert single.x.shape == (4,)
    np.testing.assert_allclose(single.x, refs[0].x[:, 0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(single.P, refs[0].P, rtol=0, atol=1e-10)


def test_kf_pure_functions_equal_filterpy():
    f = _filterpy(0)
    x, P = f.x[:, 0].copy(), P0.copy()
    rng = np.random.default_rng(2)
    for _ in range(20):
        u, z = rng.normal(size=2), rng.normal(size=3)
        p = kf_predict(x, P, F, Q, B, u)
        up = kf_update(p.x, p.P, z, H, R)
        x, P = up.x, up.P
        f.predict(u=u[:, None])
        f.update(z)
        np.testing.assert_allclose(x, f.x[:, 0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(P, f.P, rtol=0, atol=1e-10)
        assert up.nis == pytest.approx(float(f.y[:, 0] @ f.SI @ f.y[:, 0]), abs=1e-9)


def _linear_fx(s, dt, u):
    return s @ F.T + (u @ B.T)[:, None, :]


def _linear_hx(s):
    return s @ H.T


@pytest.mark.parametrize(
    "points", [MerweScaledSigmaPoints(4, 0.5, 2.0, 0.0), MerweScaledSigmaPoints(4, 1e-2, 2.0, 0.0),
               JulierSigmaPoints(4, -1.0)],
)
def test_ukf_on_linear_gaussian_model_equals_kf(points):
    N, steps = 4, 50
    ukf = UnscentedKalmanFilter(4, 3, DT, _linear_hx, _linear_fx, points, batch=N)
    kf = KalmanFilter(4, 3, dim_u=2, batch=N)
    x0 = np.arange(4 * N, dtype=float).reshape(N, 4) * 0.1
    for f in (ukf, kf):
        f.x, f.P, f.Q, f.R = x0, P0, Q, R
    kf.F, kf.B, kf.H = F, B, H
    u, z = _data(N, steps, seed=3)
    scale = 1e-10 if points.Wm[0] > -1e3 else 1e-8
    for k in range(steps):
        ukf.predict(u=u[k])
        kf.predict(u=u[k])
        np.testing.assert_allclose(ukf.P_prior, kf.P_prior, rtol=0, atol=scale)
        ukf.update(z[k])
        kf.update(z[k])
        np.testing.assert_allclose(ukf.x, kf.x, rtol=0, atol=scale)
        np.testing.assert_allclose(ukf.P, kf.P, rtol=0, atol=scale)
        np.testing.assert_allclose(ukf.K, kf.K, rtol=0, atol=scale)


G = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]) * DT  # noise enters velocity
QW = np.array([[0.3, 0.05], [0.05, 0.2]])


def _aug_fx(s, dt, w, u):
    return s @ F.T + (u @ B.T)[:, None, :] + w @ G.T


def test_augmented_ukf_on_linear_model_equals_kf():
    """Noise through fx(x, w) = F x + B u + G w: equal to the KF with Q = G Qw Gᵀ."""
    N, steps = 3, 50
    aug = AugmentedUnscentedKalmanFilter(4, 3, 2, DT, _linear_hx, _aug_fx,
                                         MerweScaledSigmaPoints(6, 0.6, 2.0, 0.0), batch=N)
    kf = KalmanFilter(4, 3, dim_u=2, batch=N)
    x0 = np.ones((N, 4))
    aug.x, aug.P, aug.Q, aug.R = x0, P0, QW, R
    kf.x, kf.P, kf.Q, kf.R, kf.F, kf.B, kf.H = x0, P0, G @ QW @ G.T, R, F, B, H
    u, z = _data(N, steps, seed=4)
    for k in range(steps):
        aug.predict(u=u[k])
        kf.predict(u=u[k])
        np.testing.assert_allclose(aug.P_prior, kf.P_prior, rtol=0, atol=1e-10)
        aug.update(z[k])
        kf.update(z[k])
        np.testing.assert_allclose(aug.x, kf.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(aug.P, kf.P, rtol=0, atol=1e-10)
    # the Q block of the augmented covariance is singular here (G Qw Gᵀ has rank 2): no repair
    assert (aug.repairs == 0).all()


def test_augmented_ukf_with_measurement_noise_equals_kf():
    """Both noises augmented, hx(x, v) = H x + v, with a singular Qw."""
    N, steps = 2, 40
    qw = np.array([[0.2, 0.0], [0.0, 0.0]])  # second noise channel off: PSD, not PD

    def hx(s, v):
        return s @ H.T + v

    aug = AugmentedUnscentedKalmanFilter(4, 3, 2, DT, hx, _aug_fx,
                                         JulierSigmaPoints(9, 0.5), dim_v=3, batch=N)
    kf = KalmanFilter(4, 3, dim_u=2, batch=N)
    aug.x, aug.P, aug.Q, aug.R = np.zeros((N, 4)), P0, qw, R
    kf.x, kf.P, kf.Q, kf.R, kf.F, kf.B, kf.H = np.zeros((N, 4)), P0, G @ qw @ G.T, R, F, B, H
    u, z = _data(N, steps, seed=5)
    for k in range(steps):
        aug.predict(u=u[k])
        kf.predict(u=u[k])
        aug.update(z[k])
        kf.update(z[k])
        np.testing.assert_allclose(aug.x, kf.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(aug.P, kf.P, rtol=0, atol=1e-10)


def test_augmented_pure_functions_equal_kf():
    x, P = np.zeros(4), P0.copy()
    pts = MerweScaledSigmaPoints(6, 0.8, 2.0, 0.0)
    kx, kP = x.copy(), P0.copy()
    rng = np.random.default_rng(6)
    for _ in range(20):
        u, z = rng.normal(size=2), rng.normal(size=3)
        pr = aukf_predict(x, P, QW, _aug_fx, pts, DT, fx_args={"u": u[None]})
        up = ukf_update(pr.x, pr.P, z, _linear_hx, pts, R, sigmas=pr.sigmas_f)
        x, P = up.x, up.P
        kp = kf_predict(kx, kP, F, G @ QW @ G.T, B, u)
        ku = kf_update(kp.x, kp.P, z, H, R)
        kx, kP = ku.x, ku.P
        np.testing.assert_allclose(x, kx, rtol=0, atol=1e-10)
        np.testing.assert_allclose(P, kP, rtol=0, atol=1e-10)


def test_additive_and_augmented_differ_on_nonlinear_model_but_agree_closely():
    """Not identical (different point sets), but both track the same posterior."""
    def fx_add(s, dt):
        return np.stack([s[..., 0] + dt * np.sin(s[..., 1]), s[..., 1]], -1)

    def fx_aug(s, dt, w):
        return fx_add(s, dt) + w

    def hx(s):
        return s[..., :1] ** 2 / 10 + s[..., :1]

    q = np.diag([1e-3, 1e-3])
    add = UnscentedKalmanFilter(2, 1, DT, hx, fx_add, MerweScaledSigmaPoints(2, 0.5, 2, 0))
    aug = AugmentedUnscentedKalmanFilter(2, 1, 2, DT, hx, fx_aug,
                                         MerweScaledSigmaPoints(4, 0.5, 2, 0))
    for f in (add, aug):
        f.x, f.P, f.Q, f.R = np.array([0.5, 1.0]), np.eye(2) * 0.1, q, np.eye(1) * 0.01
    for k in range(30):
        add.predict()
        aug.predict()
        z = np.array([0.6 + 0.01 * k])
        add.update(z)
        aug.update(z)
    assert np.abs(add.x - aug.x).max() > 1e-12
    np.testing.assert_allclose(add.x, aug.x, atol=1e-2)
