"""EKF vs FilterPy's ExtendedKalmanFilter and the KF; analytic Jacobians vs finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from est_helpers import DT, LANDMARKS, bearing_indices, controls, hx_point, true_path
from filterpy.kalman import ExtendedKalmanFilter as FEKF

from diffdrive.estimation import (
    ExtendedKalmanFilter,
    KalmanFilter,
    angle_residual,
    ekf_predict,
    ekf_update,
    unicycle_jacobian_input,
    unicycle_jacobian_state,
    unicycle_step,
    wheel_jacobian_input,
    wheel_jacobian_state,
    wheel_step,
)
from diffdrive.models import RobotParams, wheels_to_body

RES_Z = angle_residual(bearing_indices())
P0 = np.diag([0.2, 0.3, 0.1])
Q = np.diag([1e-3, 2e-3, 5e-4])
R = np.diag([0.05, 0.01] * 3)


def _hx(x):  # (N, 3) → (N, 6)
    d = LANDMARKS[None] - x[:, None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    b = np.arctan2(d[..., 1], d[..., 0]) - x[:, None, 2]
    return np.stack([r, b], -1).reshape(len(x), -1)


def _H(x):  # analytic Jacobian of _hx, (N, 6, 3)
    d = LANDMARKS[None] - x[:, None, :2]
    q = (d**2).sum(-1)
    r = np.sqrt(q)
    J = np.zeros((len(x), len(LANDMARKS), 2, 3))
    J[..., 0, 0] = -d[..., 0] / r
    J[..., 0, 1] = -d[..., 1] / r
    J[..., 1, 0] = d[..., 1] / q
    J[..., 1, 1] = -d[..., 0] / q
    J[..., 1, 2] = -1.0
    return J.reshape(len(x), -1, 3)


def _fx(x, u, dt):
    return unicycle_step(x, u, dt)


def _F(x, u, dt):
    return unicycle_jacobian_state(x, u, dt)


class _NonlinearFEKF(FEKF):
    """FilterPy's EKF with the unicycle as its (otherwise linear) state propagation."""

    def predict_x(self, u=0):
        self.x = unicycle_step(self.x, u, DT)


def test_ekf_equals_filterpy_ekf():
    N, steps = 3, 60
    rng = np.random.default_rng(0)
    refs = []
    for i in range(N):
        f = _NonlinearFEKF(3, 6)
        f.x, f.P, f.Q, f.R = true_path(0, i) + 0.05, P0.copy(), Q.copy(), R.copy()
        refs.append(f)
    ekf = ExtendedKalmanFilter(3, 6, dim_u=2, batch=N)
    ekf.x = np.array([f.x for f in refs])
    ekf.P, ekf.Q, ekf.R = P0, Q, R
    for k in range(1, steps + 1):
        u = controls(k, N)
        z = np.array([hx_point(true_path(k, i)) for i in range(N)]) + rng.normal(0, .05, (N, 6))
        ekf.predict(_fx, _F, u=u, dt=DT)
        ekf.update(z, _hx, _H, residual_z=RES_Z)
        for i, f in enumerate(refs):
            f.F = unicycle_jacobian_state(f.x, u[i], DT)  # FilterPy uses self.F in predict
            f.predict(u=u[i])
            f.update(z[i], lambda x: _H(x[None])[0], lambda x: _hx(x[None])[0], residual=RES_Z)
            np.testing.assert_allclose(ekf.x[i], f.x, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ekf.P[i], f.P, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ekf.K[i], f.K, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ekf.y[i], f.y, rtol=0, atol=1e-10)
    assert (ekf.repairs == 0).all()


def test_ekf_on_linear_model_equals_kf():
    F = np.array([[1.0, 0.1], [0.0, 1.0]])
    H = np.array([[1.0, 0.5]])
    N = 4
    kf = KalmanFilter(2, 1, batch=N)
    ekf = ExtendedKalmanFilter(2, 1, batch=N)
    for f in (kf, ekf):
        f.x, f.P, f.Q, f.R = np.ones((N, 2)), np.eye(2), np.eye(2) * 1e-2, np.eye(1) * 0.1
    kf.F, kf.H = F, H
    rng = np.random.default_rng(1)
    x, P = ekf.x.copy(), ekf.P.copy()
    for _ in range(30):
        z = rng.normal(size=(N, 1))
        kf.predict()
        kf.update(z)
        ekf.predict(lambda x: x @ F.T, lambda x: F)
        ekf.update(z, lambda x: x @ H.T, lambda x: np.broadcast_to(H, (len(x), 1, 2)))
        p = ekf_predict(x, P, lambda x: x @ F.T, lambda x: F, np.eye(2) * 1e-2)
        up = ekf_update(p.x, p.P, z, lambda x: x @ H.T, lambda x: H, np.eye(1) * 0.1)
        x, P = up.x, up.P
        np.testing.assert_allclose(ekf.x, kf.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ekf.P, kf.P, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x, kf.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P, kf.P, rtol=0, atol=1e-12)


def _fd(f, x0, eps=1e-6):
    """Central finite differences of f: (N, k) → (N, m) w.r.t. its argument."""
    cols = []
    for j in range(x0.shape[1]):
        e = np.zeros_like(x0)
        e[:, j] = eps
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("dt", [0.01, 0.5])
def test_unicycle_jacobians_match_finite_differences(dt):
    rng = np.random.default_rng(2)
    P = rng.uniform(-3, 3, (20, 3))
    V = rng.uniform(-2, 2, (20, 2))
    Fx = unicycle_jacobian_state(P, V, dt)
    Fv = unicycle_jacobian_input(P, V, dt)
    assert Fx.shape == (20, 3, 3) and Fv.shape == (20, 3, 2)
    np.testing.assert_allclose(Fx, _fd(lambda p: unicycle_step(p, V, dt), P), atol=1e-8)
    np.testing.assert_allclose(Fv, _fd(lambda v: unicycle_step(P, v, dt), V), atol=1e-8)
    # unbatched in, unbatched out
    assert unicycle_jacobian_state(P[0], V[0], dt).shape == (3, 3)
    np.testing.assert_allclose(unicycle_jacobian_input(P[0], V[0], dt), Fv[0])


def test_wheel_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    r, l, dt = 0.02, 0.0425, 0.1
    p = RobotParams(m=1.0, I=1.0, l=l, r=r)
    P = rng.uniform(-1, 1, (10, 3))
    phi = rng.uniform(-5, 5, (10, 2))  # (φ̇_L, φ̇_R)
    V = wheels_to_body(phi, p)
    np.testing.assert_allclose(V[:, 0], r * (phi[:, 1] + phi[:, 0]) / 2)
    np.testing.assert_allclose(V[:, 1], r * (phi[:, 1] - phi[:, 0]) / (2 * l))
    Gphi = wheel_jacobian_input(P, phi, dt, p)
    assert Gphi.shape == (10, 3, 2)
    np.testing.assert_allclose(Gphi, _fd(lambda w: wheel_step(P, w, dt, p), phi), atol=1e-8)
    np.testing.assert_allclose(
        wheel_jacobian_state(P, phi, dt, p),
        _fd(lambda x: wheel_step(x, phi, dt, p), P), atol=1e-8,
    )
