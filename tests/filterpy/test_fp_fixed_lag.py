"""diffdrive.filterpy.FixedLagSmoother: FilterPy's API, the exact fixed-lag estimates."""

from __future__ import annotations

import numpy as np
from filterpy import kalman as fpk

from diffdrive import filterpy as ddk
from diffdrive.estimation import rts_smoother

F = np.array([[1.0, 1.0], [0.0, 1.0]])
H = np.array([[1.0, 0.0]])
Q = np.array([[0.25, 0.5], [0.5, 1.0]]) * 0.01
LAG = 4


def make(mod, N=None):
    f = mod.FixedLagSmoother(dim_x=2, dim_z=1, N=N)
    f.x = np.array([[0.0], [0.5]])
    f.F, f.H, f.Q = F, H, Q
    f.P *= 200.0
    f.R *= 5.0
    return f


def zs(T=40):
    rng = np.random.default_rng(9)
    return [np.array([[0.5 * k + rng.normal() * 2.0]]) for k in range(T)]


def test_exact_fixed_lag_estimates_and_filterpy_api():
    data = zs()
    x_s, x_f = make(ddk).smooth_batch(data, N=LAG)
    assert x_s.shape == x_f.shape == (len(data), 2, 1)
    # the filter is FilterPy's KF (oracle), and each lagged estimate is the RTS estimate
    # from the data up to LAG steps later
    kf = fpk.KalmanFilter(2, 1)
    kf.x, kf.F, kf.H, kf.Q, kf.P, kf.R = np.array([[0.0], [0.5]]), F, H, Q, np.eye(2) * 200, 5.0
    mu, cov, _, _ = kf.batch_filter(data)
    np.testing.assert_allclose(x_f, mu, rtol=1e-10, atol=1e-10)
    T = len(data)
    for j in range(T):
        k = min(j + LAG, T - 1)
        ref = rts_smoother(mu[: k + 1, :, 0], cov[: k + 1], F, Q)
        np.testing.assert_allclose(x_s[j, :, 0], ref.x[j], rtol=1e-10, atol=1e-10)
    # smooth() one measurement at a time gives the same, in FilterPy's xSmooth list
    inc = make(ddk, N=LAG)
    for z in data:
        inc.smooth(z)
    np.testing.assert_allclose(np.array(inc.xSmooth), x_s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(inc.x, x_f[-1], rtol=1e-12, atol=1e-12)


def test_filterpy_s_smoother_is_not_the_exact_one():
    data = zs()
    theirs, _ = make(fpk).smooth_batch(data, N=LAG)
    ours, filt = make(ddk).smooth_batch(data, N=LAG)
    np.testing.assert_allclose(ours[-1], filt[-1], rtol=1e-12)  # nothing after the last step
    assert np.abs(theirs[-1] - filt[-1]).max() > 1e-3  # FilterPy's newest is not the filter's
