"""The batched UKF against N independent FilterPy UnscentedKalmanFilter instances."""

from __future__ import annotations

import numpy as np
import pytest
from est_helpers import (
    DT,
    bearing_indices,
    controls,
    fx_point,
    fx_vec,
    hx_point,
    hx_vec,
    true_path,
)
from filterpy.kalman import JulierSigmaPoints as FJulier
from filterpy.kalman import MerweScaledSigmaPoints as FMerwe
from filterpy.kalman import UnscentedKalmanFilter as FUKF

from diffdrive.estimation import (
    JulierSigmaPoints,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    angle_add,
    angle_residual,
    circular_mean,
    ukf_predict,
    ukf_update,
)

STEPS = 60
RES_X, ADD_X, MEAN_X = angle_residual(2), angle_add(2), circular_mean(2)
RES_Z, MEAN_Z = angle_residual(bearing_indices()), circular_mean(bearing_indices())
DIM_Z = 2 * 3
P0 = np.diag([0.2, 0.3, 0.1])
Q = np.diag([1e-3, 2e-3, 5e-4])
R = np.diag([0.05, 0.01] * 3)


def _points(kind: str, ours: bool, hooks: bool):
    sub = RES_X if hooks else None
    if kind == "merwe":
        return MerweScaledSigmaPoints(3, 0.5, 2.0, 0.0) if ours else FMerwe(3, 0.5, 2.0, 0.0,
                                                                          subtract=sub)
    return JulierSigmaPoints(3, 0.0) if ours else FJulier(3, 0.0, subtract=sub)


def _filterpy(kind: str, i: int, hooks: bool) -> FUKF:
    kw = (dict(x_mean_fn=MEAN_X, z_mean_fn=MEAN_Z, residual_x=RES_X, residual_z=RES_Z,
               state_add=ADD_X) if hooks else {})
    f = FUKF(3, DIM_Z, DT, hx_point, fx_point, _points(kind, False, hooks), **kw)
    f.x = true_path(0, i) + np.array([0.1, -0.1, 0.05])
    f.P = P0.copy()
    f.Q = Q.copy()
    f.R = R.copy()
    return f


def _measurements(k: int, N: int, rng: np.random.Generator) -> np.ndarray:
    z = np.array([hx_point(true_path(k, i)) for i in range(N)])
    return z + rng.normal(0.0, 0.05, z.shape)


def _hook_kw(hooks: bool) -> dict:
    return (dict(x_mean_fn=MEAN_X, z_mean_fn=MEAN_Z, residual_x=RES_X, residual_z=RES_Z,
                 state_add=ADD_X) if hooks else {})


@pytest.mark.parametrize("kind", ["merwe", "julier"])
@pytest.mark.parametrize("hooks", [True, False])
def test_batched_ukf_equals_filterpy_per_member(kind, hooks):
    N = 4
    rng = np.random.default_rng(7)
    refs = [_filterpy(kind, i, hooks) for i in range(N)]
    ukf = UnscentedKalmanFilter(3, DIM_Z, DT, hx_vec, fx_vec, _points(kind, True, hooks),
                                batch=N, **_hook_kw(hooks))
    ukf.x = np.array([f.x for f in refs])
    ukf.P = P0
    ukf.Q = Q
    ukf.R = R
    worst = 0.0
    for k in range(1, STEPS + 1):
        u = controls(k, N)
        z = _measurements(k, N, rng)
        for i, f in enumerate(refs):
            f.predict(u=u[i])
        ukf.predict(u=u)
        for i, f in enumerate(refs):
            np.testing.assert_allclose(ukf.x_prior[i], f.x_prior, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.P_prior[i], f.P_prior, rtol=0, atol=1e-10)
        for i, f in enumerate(refs):
            f.update(z[i])
        ukf.update(z)
        for i, f in enumerate(refs):
            worst = max(worst, np.abs(ukf.x[i] - f.x).max(), np.abs(ukf.P[i] - f.P).max())
            np.testing.assert_allclose(ukf.x[i], f.x, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.P[i], f.P, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.K[i], f.K, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.y[i], f.y, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.S[i], f.S, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.SI[i], f.SI, rtol=0, atol=1e-8)
            assert ukf.log_likelihood[i] == pytest.approx(f.log_likelihood, abs=1e-9)
            assert ukf.mahalanobis[i] == pytest.approx(f.mahalanobis, abs=1e-9)
    assert worst < 1e-10
    assert (ukf.repairs == 0).all()
    assert ukf.step == STEPS


def test_unbatched_ukf_equals_filterpy_and_wraps_heading():
    """Unbatched in, unbatched out; heading starts near ±π so the hooks matter."""
    ref = _filterpy("merwe", 0, True)
    ref.x = np.array([0.0, 0.0, np.pi - 0.02])
    ukf = UnscentedKalmanFilter(3, DIM_Z, DT, hx_vec, fx_vec, _points("merwe", True, True),
                                **_hook_kw(True))
    ukf.x, ukf.P, ukf.Q, ukf.R = ref.x.copy(), P0, Q, R
    rng = np.random.default_rng(3)
    for k in range(1, STEPS + 1):
        u = np.array([0.5, 0.4])
        z = hx_point(np.array([0.05 * k * DT, 0.0, np.pi - 0.02 + 0.4 * k * DT]))
        z = z + rng.normal(0, 0.05, z.shape)
        ref.predict(u=u)
        ukf.predict(u=u)
        ref.update(z)
        ukf.update(z)
        assert ukf.x.shape == (3,) and ukf.P.shape == (3, 3) and ukf.K.shape == (3, DIM_Z)
        np.testing.assert_allclose(ukf.x, ref.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(ukf.P, ref.P, rtol=0, atol=1e-10)
        assert -np.pi < ukf.x[2] <= np.pi
    # the heading crossed ±π during the run
    assert ukf.x[2] < 0


def test_per_point_mode_equals_filterpy():
    """vectorized=False calls the FilterPy-style models, with u and arrays split per member."""
    N = 2
    refs = [_filterpy("merwe", i, True) for i in range(N)]

    def fx_scaled(x, dt, u, gain):
        return fx_point(x, dt, u * gain)

    ukf = UnscentedKalmanFilter(3, DIM_Z, DT, hx_point, fx_scaled, _points("merwe", True, True),
                                batch=N, vectorized=False, **_hook_kw(True))
    ukf.x = np.array([f.x for f in refs])
    ukf.P, ukf.Q, ukf.R = P0, Q, R
    rng = np.random.default_rng(5)
    gain = np.array([1.0, 2.0])
    for k in range(1, 11):
        u = controls(k, N)
        z = _measurements(k, N, rng)
        ukf.predict(u=u, gain=gain)
        ukf.update(z)
        for i, f in enumerate(refs):
            f.predict(u=u[i] * gain[i])
            f.update(z[i])
            np.testing.assert_allclose(ukf.x[i], f.x, rtol=0, atol=1e-10)
            np.testing.assert_allclose(ukf.P[i], f.P, rtol=0, atol=1e-10)


def test_pure_functions_equal_the_class():
    N = 3
    rng = np.random.default_rng(11)
    pts = _points("julier", True, True)
    ukf = UnscentedKalmanFilter(3, DIM_Z, DT, hx_vec, fx_vec, pts, batch=N, **_hook_kw(True))
    x = np.array([true_path(0, i) for i in range(N)])
    P = np.tile(P0, (N, 1, 1))
    ukf.x, ukf.P, ukf.Q, ukf.R = x, P, Q, R
    for k in range(1, 21):
        u = controls(k, N)
        z = _measurements(k, N, rng)
        pr = ukf_predict(x, P, fx_vec, pts, DT, Q, fx_args={"u": u}, x_mean_fn=MEAN_X,
                         residual_x=RES_X, state_add=ADD_X)
        up = ukf_update(pr.x, pr.P, z, hx_vec, pts, R, z_mean_fn=MEAN_Z, residual_x=RES_X,
                        residual_z=RES_Z, state_add=ADD_X)
        x, P = up.x, up.P
        ukf.predict(u=u)
        ukf.update(z)
        np.testing.assert_allclose(ukf.x, x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ukf.P, P, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ukf.nis, up.nis, rtol=0, atol=1e-9)
    # unbatched pure call gives unbatched shapes
    one = ukf_predict(x[0], P[0], fx_vec, pts, DT, Q, fx_args={"u": u[:1]})
    assert one.x.shape == (3,) and one.P.shape == (3, 3) and one.sigmas_f.shape == (7, 3)


def test_small_alpha_points_track_filterpy():
    """α = 1e-3 (the problem set's choice): huge weights of opposite sign, still close."""
    ref = FUKF(3, DIM_Z, DT, hx_point, fx_point, FMerwe(3, 1e-3, 2.0, 0.0))
    ref.x, ref.P, ref.Q, ref.R = true_path(0), P0.copy(), Q.copy(), R.copy()
    ukf = UnscentedKalmanFilter(3, DIM_Z, DT, hx_vec, fx_vec, MerweScaledSigmaPoints(3, 1e-3, 2, 0))
    ukf.x, ukf.P, ukf.Q, ukf.R = true_path(0), P0, Q, R
    rng = np.random.default_rng(2)
    for k in range(1, 51):
        u = controls(k, 1)[0]
        z = hx_point(true_path(k)) + rng.normal(0, 0.05, DIM_Z)
        ref.predict(u=u)
        ref.update(z)
        ukf.predict(u=u)
        ukf.update(z)
    # cancellation in Σ Wᵢ χᵢ with |W₀| ≈ 1e6 amplifies round-off: agreement ~1e-9 here
    np.testing.assert_allclose(ukf.x, ref.x, rtol=0, atol=5e-9)
    np.testing.assert_allclose(ukf.P, ref.P, rtol=0, atol=5e-9)
