"""The batched smoothers: against FilterPy's (oracle), the joint-Gaussian closed form, and
their invariants (URTS = RTS on a linear model, fixed lag = RTS on the data so far)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FPKalmanFilter
from filterpy.kalman import MerweScaledSigmaPoints as FPMerwe
from filterpy.kalman import UnscentedKalmanFilter as FPUKF

from diffdrive.estimation import (
    FixedLagSmoother,
    KalmanFilter,
    MerweScaledSigmaPoints,
    SimplexSigmaPoints,
    UnscentedKalmanFilter,
    angle_residual,
    circular_mean,
    rts_smoother,
    urts_smoother,
)
from diffdrive.estimation.linalg import CovarianceError

N, T, DT = 3, 30, 0.1
F = np.array([[1.0, DT], [0.0, 1.0]])
H = np.array([[1.0, 0.0]])
Q = np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]]) * 0.5
R = np.array([[0.4]])


def data(seed=0):
    rng = np.random.default_rng(seed)
    drift = np.arange(T)[:, None, None] * 0.05 * np.arange(1, N + 1)[None, :, None]
    return rng.normal(size=(T, N, 1)) + drift


def filtered(zs, Fs=None):
    """The batched KF's posteriors (N, T, n), (N, T, n, n)."""
    kf = KalmanFilter(2, 1, batch=N)
    kf.P = 5.0
    kf.H, kf.R, kf.Q = H, R, Q
    xs, Ps = np.zeros((N, T, 2)), np.zeros((N, T, 2, 2))
    for k in range(T):
        kf.predict(F=F if Fs is None else Fs[:, k])
        kf.update(zs[k])
        xs[:, k], Ps[:, k] = kf.x, kf.P
    return xs, Ps


def test_rts_matches_filterpy_per_member():
    zs = data()
    xs, Ps = filtered(zs)
    r = rts_smoother(xs, Ps, F, Q)
    assert r.x.shape == (N, T, 2) and r.P.shape == (N, T, 2, 2) and r.repairs.shape == (N,)
    assert_is_filterpys_rts(r, xs, Ps)
    assert not r.repairs.any()


def assert_is_filterpys_rts(r, xs, Ps):
    """Member by member, FilterPy's rts_smoother (F, Q) on the same posteriors: means,
    covariances, gains and predicted covariances to 1e-10."""
    fp = FPKalmanFilter(2, 1)
    fp.F, fp.Q = F, Q
    for i in range(N):
        x, P, K, Pp = fp.rts_smoother(xs[i].copy(), Ps[i].copy())
        np.testing.assert_allclose(r.x[i], x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.P[i], P, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.K[i], K, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.P_pred[i], Pp, rtol=1e-10, atol=1e-10)


def test_rts_equals_the_joint_gaussian_posterior():
    """Stack the whole trajectory X = A x₀ + G w as one Gaussian and condition it on all the
    measurements: per-member, time-varying F (given as (N, T, n, n)), closed form."""
    rng = np.random.default_rng(4)
    Fs = np.tile(F, (N, T, 1, 1))
    Fs[:, :, 0, 1] = rng.uniform(0.05, 0.3, (N, T))
    zs = data(1)
    xs, Ps = filtered(zs, Fs)
    r = rts_smoother(xs, Ps, Fs, Q)
    for i in range(N):
        # x_k = F_k x_{k-1} + w_k from x_{-1} ~ N(0, 5 I): loadings of x_k on [x_{-1}, w_0 …]
        n = 2
        L = np.zeros((T * n, (T + 1) * n))
        prev = np.zeros((n, (T + 1) * n))
        prev[:, :n] = np.eye(n)
        for k in range(T):
            cur = Fs[i, k] @ prev
            cur[:, (k + 1) * n : (k + 2) * n] += np.eye(n)
            L[k * n : (k + 1) * n] = prev = cur
        var = np.kron(np.eye(T + 1), np.eye(n))
        var[:n, :n] = 5.0 * np.eye(n)
        for k in range(T):
            var[(k + 1) * n : (k + 2) * n, (k + 1) * n : (k + 2) * n] = Q
        C = L @ var @ L.T  # prior covariance of the stacked states (zero prior mean)
        Hs = np.kron(np.eye(T), H)
        S = Hs @ C @ Hs.T + np.kron(np.eye(T), R)
        G = C @ Hs.T @ np.linalg.inv(S)
        mean = G @ zs[:, i, 0]
        cov = C - G @ Hs @ C
        np.testing.assert_allclose(r.x[i].ravel(), mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(
            r.P[i], np.array([cov[k * n : (k + 1) * n, k * n : (k + 1) * n] for k in range(T)]),
            rtol=1e-9, atol=1e-9,
        )


def test_controls_enter_the_prediction():
    B = np.array([[0.5 * DT**2], [DT]])
    us = np.random.default_rng(2).normal(size=(N, T, 1))
    zs = data()
    kf = KalmanFilter(2, 1, dim_u=1, batch=N)
    kf.P, kf.F, kf.H, kf.R, kf.Q, kf.B = 5.0, F, H, R, Q, B
    xs, Ps = np.zeros((N, T, 2)), np.zeros((N, T, 2, 2))
    for k in range(T):
        kf.predict(u=us[:, k])
        kf.update(zs[k])
        xs[:, k], Ps[:, k] = kf.x, kf.P
    r = rts_smoother(xs, Ps, F, Q, Bs=B, us=us)
    assert np.abs(r.x - rts_smoother(xs, Ps, F, Q).x).max() > 1e-3  # the controls matter
    fp = FPKalmanFilter(2, 1, dim_u=1)
    fp.F, fp.Q = F, Q
    # FilterPy's smoother has no B u; the model is linear, so x − x_u, with x_u the controls'
    # deterministic response, follows the model without controls: smooth that with FilterPy
    for i in range(N):
        xu = np.zeros((T, 2))
        for k in range(1, T):
            xu[k] = F @ xu[k - 1] + (B @ us[i, k])
        x, P, _, _ = fp.rts_smoother(xs[i] - xu, Ps[i].copy())
        np.testing.assert_allclose(r.x[i] - xu, x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.P[i], P, rtol=1e-10, atol=1e-10)


def fx_lin(s, dt):
    return np.stack([s[..., 0] + dt * s[..., 1], s[..., 1]], axis=-1)


@pytest.mark.parametrize("points", [MerweScaledSigmaPoints(2, 0.3, 2.0, 0.0),
                                    SimplexSigmaPoints(2)])
def test_urts_equals_rts_on_a_linear_model(points):
    zs = data(3)
    xs, Ps = filtered(zs)
    a = rts_smoother(xs, Ps, F, Q)
    b = urts_smoother(xs, Ps, fx_lin, points, DT, Q)
    for u, v in ((a.x, b.x), (a.P, b.P), (a.K, b.K), (a.P_pred, b.P_pred)):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-10)


def test_urts_matches_filterpy_with_angle_hooks():
    """A unicycle with heading near ±π, range-bearing updates, per-member data."""
    lm = np.array([3.0, 2.0])

    def fx_v(s, dt):
        return np.stack([s[..., 0] + dt * np.cos(s[..., 2]), s[..., 1] + dt * np.sin(s[..., 2]),
                         s[..., 2] + 0.3 * dt], axis=-1)

    def hx_v(s):
        d = lm - s[..., :2]
        return np.stack([np.hypot(d[..., 0], d[..., 1]),
                         np.arctan2(d[..., 1], d[..., 0]) - s[..., 2]], axis=-1)

    def fx_p(x, dt):
        return fx_v(x[None], dt)[0]

    def hx_p(x):
        return hx_v(x[None])[0]

    pts = MerweScaledSigmaPoints(3, 0.5, 2.0, 0.0)
    ukf = UnscentedKalmanFilter(3, 2, DT, hx_v, fx_v, pts, x_mean_fn=circular_mean(2),
                                z_mean_fn=circular_mean(1), residual_x=angle_residual(2),
                                residual_z=angle_residual(1), batch=2)
    ukf.x = np.array([[0.0, 0.0, 3.0], [0.1, -0.1, -3.0]])
    ukf.P = np.diag([0.05, 0.05, 0.02])
    ukf.Q = np.diag([1e-4, 1e-4, 1e-3])
    ukf.R = np.diag([0.01, 0.003])
    rng = np.random.default_rng(8)
    Tn = 25
    xs, Ps = np.zeros((2, Tn, 3)), np.zeros((2, Tn, 3, 3))
    truth = ukf.x.copy()
    for k in range(Tn):
        truth = fx_v(truth[:, None], DT)[:, 0]
        ukf.predict()
        ukf.update(hx_v(truth[:, None])[:, 0] + rng.normal(size=(2, 2)) * [0.1, 0.05])
        xs[:, k], Ps[:, k] = ukf.x, ukf.P
    r = urts_smoother(xs, Ps, fx_v, pts, DT, ukf.Q, x_mean_fn=circular_mean(2),
                      residual_x=angle_residual(2))
    for i in range(2):
        fp = FPUKF(3, 2, DT, hx_p, fx_p, FPMerwe(3, 0.5, 2.0, 0.0),
                   x_mean_fn=circular_mean(2), residual_x=angle_residual(2))
        fp.Q = ukf.Q
        x, P, K = fp.rts_smoother(xs[i].copy(), Ps[i].copy())
        np.testing.assert_allclose(r.x[i], x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.P[i], P, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r.K[i], K, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("lag", [0, 1, 4])
def test_fixed_lag_is_rts_on_the_data_so_far(lag):
    zs = data(5)
    fl = FixedLagSmoother(2, 1, lag, batch=N)
    fl.P, fl.F, fl.H, fl.R, fl.Q = 5.0, F, H, R, Q
    masks = np.ones((T, N), dtype=bool)
    masks[7:9, 1] = False  # member 1 misses two measurements
    zs[7:9, 1] = np.nan  # not read
    lagged, filt = fl.smooth_batch(zs, masks=masks)
    kf = KalmanFilter(2, 1, batch=N)
    kf.P, kf.F, kf.H, kf.R, kf.Q = 5.0, F, H, R, Q
    xs, Ps = np.zeros((N, T, 2)), np.zeros((N, T, 2, 2))
    for k in range(T):
        kf.predict()
        kf.update(zs[k], mask=masks[k])
        xs[:, k], Ps[:, k] = kf.x, kf.P
    np.testing.assert_allclose(filt, xs, rtol=1e-12, atol=1e-12)
    for j in range(T):
        k = min(j + lag, T - 1)
        ref = rts_smoother(xs[:, : k + 1], Ps[:, : k + 1], F, Q)
        np.testing.assert_allclose(lagged[:, j], ref.x[:, j], rtol=1e-10, atol=1e-10)
    assert fl.x_smooth.shape == (N, lag + 1, 2)
    np.testing.assert_allclose(fl.x_smooth[:, -1], fl.x)  # the newest is the filter's
    np.testing.assert_allclose(fl.x_lag, lagged[:, T - 1 - lag])


def test_unbatched_and_repairs():
    xs, Ps = filtered(data())
    r = rts_smoother(xs[0], Ps[0], F, Q)
    assert r.x.shape == (T, 2) and r.repairs.shape == (1,)
    # a singular predicted covariance (Q = 0, exact start): repaired and counted, finite
    Ps0 = Ps[0].copy()
    Ps0[0] = 0.0
    r0 = rts_smoother(xs[0], Ps0, F, np.zeros((2, 2)))
    assert r0.repairs[0] >= 1 and np.isfinite(r0.x).all()
    bad = Ps[0].copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(CovarianceError):
        rts_smoother(xs[0], bad, F, Q)


def test_erts_on_a_linear_model_is_filterpys_rts():
    """The extended RTS with f(x) = F x and ∂f/∂x = F is FilterPy's rts_smoother."""
    from diffdrive.estimation import erts_smoother

    xs, Ps = filtered(data(2))
    r = erts_smoother(xs, Ps, lambda x, u: x @ F.T,
                      lambda x, u: np.broadcast_to(F, (x.shape[0], 2, 2)), Q)
    assert_is_filterpys_rts(r, xs, Ps)


def test_erts_linearises_at_the_filtered_mean():
    """A nonlinear f: one backward step by hand (Särkkä 2013, Alg. 9.1) equals the smoother's
    step T−2, with the control passed as u."""
    from diffdrive.estimation import erts_smoother

    rng = np.random.default_rng(7)
    n, T2 = 2, 3
    xs = rng.normal(size=(T2, n))
    A = rng.normal(size=(T2, n, n))
    Ps = A @ A.transpose(0, 2, 1) + np.eye(n)
    us = rng.normal(size=(T2, 1))
    Qn = np.diag([0.3, 0.2])

    def f(x, u):
        return np.stack([x[:, 0] + 0.1 * np.sin(x[:, 1]) + u[:, 0], 0.9 * x[:, 1]], -1)

    def J(x, u):
        out = np.zeros((x.shape[0], 2, 2))
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 1] = 1.0, 0.1 * np.cos(x[:, 1]), 0.9
        return out

    r = erts_smoother(xs, Ps, f, J, Qn, us)
    k = T2 - 2
    Fk = J(xs[k][None], us[k + 1][None])[0]
    xp = f(xs[k][None], us[k + 1][None])[0]
    Pp = Fk @ Ps[k] @ Fk.T + Qn
    G = Ps[k] @ Fk.T @ np.linalg.inv(Pp)
    np.testing.assert_allclose(r.x[k], xs[k] + G @ (xs[k + 1] - xp), rtol=1e-12)
    np.testing.assert_allclose(r.P[k], Ps[k] + G @ (Ps[k + 1] - Pp) @ G.T, rtol=1e-10)
