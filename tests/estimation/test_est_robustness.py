"""Covariance repair, error reporting, masks and missing measurements."""

from __future__ import annotations

import numpy as np
import pytest
from est_helpers import DT, fx_vec, hx_vec
from hypothesis import given, settings
from hypothesis import strategies as st

from diffdrive.estimation import (
    AugmentedUnscentedKalmanFilter,
    CovarianceError,
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    angle_residual,
    cholesky,
    circular_mean,
    det_spd,
    inv_spd,
    is_positive_definite,
    repair_covariance,
    solve_spd,
)

RES = angle_residual(2)
MEAN = circular_mean(2)


def _pose_ukf(N: int, alpha: float = 1e-3) -> UnscentedKalmanFilter:
    f = UnscentedKalmanFilter(3, 3, DT, lambda s: s, fx_vec, MerweScaledSigmaPoints(3, alpha, 2, 0),
                              x_mean_fn=MEAN, z_mean_fn=MEAN, residual_x=RES, residual_z=RES,
                              batch=N)
    return f


def _is_spd(P: np.ndarray) -> bool:
    """Exactly symmetric and numerically positive definite (Cholesky succeeds)."""
    if not np.array_equal(P, np.swapaxes(P, -1, -2)):
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


@pytest.mark.slow
def test_ten_thousand_random_steps_stay_symmetric_positive_definite():
    """10 000 steps of 8 members with random inputs, near-singular P0 and R, α = 1e-3."""
    rng = np.random.default_rng(0)
    N = 8
    f = _pose_ukf(N)
    f.x = rng.normal(size=(N, 3))
    P0 = np.stack([np.diag([1e-10, 1.0, 1e-8]) for _ in range(N)])
    P0[0] = np.array([[1.0, 1 - 1e-12, 0], [1 - 1e-12, 1.0, 0], [0, 0, 1e-6]])  # rank ≈ 2
    P0[N - 1] = np.diag([1.0, -1e-3, 1e-6])  # indefinite: the first predict must repair it
    f.P = P0
    f.Q = np.diag([1e-9, 1e-9, 1e-10])
    R = np.diag([1e-12, 1e-3, 1e-14])  # nearly singular
    for k in range(10_000):
        u = rng.normal(size=(N, 2)) * np.array([1.0, 3.0])
        f.predict(u=u)
        if k == 0:
            assert f.last_repaired.tolist() == [False] * (N - 1) + [True]
        if k % 3:
            z = f.x + rng.normal(size=(N, 3)) * 1e-3
            Rk = R if k % 2 else np.eye(3) * rng.uniform(1e-8, 1.0)
            f.update(z, R=Rk)
        else:
            f.update(None)
        if k % 997 == 0:
            assert _is_spd(f.P)
            assert np.isfinite(f.x).all()
    assert _is_spd(f.P)
    assert f.step == 10_000
    assert f.repairs.dtype.kind == "i"
    # the indefinite member is repaired once, at the first predict, and never again; the
    # near-singular but positive definite members (rank ≈ 2, R ~ 1e-14) never need one
    assert f.repairs[N - 1] == 1
    assert f.repairs[: N - 1].tolist() == [0] * (N - 1)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    log_r=st.floats(-14, 1),
    log_p=st.floats(-12, -1),
    alpha=st.sampled_from([1e-3, 0.1, 1.0]),
)
def test_random_filters_never_emit_non_spd_or_nan(seed, log_r, log_p, alpha):
    """Covariances up to 0.1 × A Aᵀ: a heading spread of order π² or more is outside what a
    UKF with wrapped residuals represents (its points straddle ±π, and which side a point
    lands on is decided by the last bit of the wrap; seen at P ≈ A Aᵀ, heading ≈ 1e9 rad)."""
    rng = np.random.default_rng(seed)
    N = 3
    f = _pose_ukf(N, alpha)
    A = rng.normal(size=(N, 3, 3))
    f.P = 10**log_p * (A @ np.swapaxes(A, 1, 2)) + 1e-14 * np.eye(3)
    f.Q = np.eye(3) * 10 ** rng.uniform(-12, -2)
    f.R = np.eye(3) * 10**log_r
    for _ in range(25):
        f.predict(u=rng.normal(size=(N, 2)))
        f.update(f.x + rng.normal(size=(N, 3)) * 0.1)
        assert _is_spd(f.P)
        assert np.isfinite(f.x).all() and np.isfinite(f.nis).all()


def test_non_pd_covariance_is_repaired_and_counted():
    f = _pose_ukf(3, alpha=0.5)
    P = np.stack([np.eye(3)] * 3)
    P[1] = np.diag([1.0, -0.5, 1.0])  # indefinite: a FilterPy filter would fail here
    f.P = P
    f.R = np.eye(3) * 0.1
    f.Q = np.eye(3) * 1e-3
    f.predict(u=np.zeros((3, 2)))
    assert f.repairs.tolist() == [0, 1, 0]
    assert f.last_repaired.tolist() == [False, True, False]
    assert _is_spd(f.P)
    f.update(np.zeros((3, 3)))
    assert f.repairs.tolist() == [0, 1, 0]  # the posterior needed nothing
    assert _is_spd(f.P)


def test_ill_conditioned_updates_are_repaired_and_counted():
    """P ~ 1e6, R ~ 1e-22: P − K S Kᵀ cancels to round-off and loses definiteness.

    The UKF repairs (and counts) those members; the Joseph-form KF on the same problem does
    not need to.
    """
    N = 50
    rng = np.random.default_rng(0)
    A = rng.normal(size=(N, 3, 3))
    P0 = 1e6 * (A @ np.swapaxes(A, 1, 2))
    f = _pose_ukf(N, alpha=1.0)
    f.x, f.P, f.Q, f.R = np.zeros((N, 3)), P0, np.eye(3) * 1e-30, np.eye(3) * 1e-22
    kf = KalmanFilter(3, 3, batch=N)
    kf.H, kf.P, kf.Q, kf.R = np.eye(3), P0, np.zeros((3, 3)), np.eye(3) * 1e-22
    total = 0
    for _ in range(3):
        f.predict(u=np.zeros((N, 2)))
        f.update(np.full((N, 3), 1e-3))
        total += int(f.last_repaired.sum())
        assert f.repairs.sum() == total
        assert _is_spd(f.P) and np.isfinite(f.x).all()
        kf.predict()
        kf.update(np.zeros((N, 3)))
        assert _is_spd(kf.P)
    assert total > N // 2
    assert (kf.repairs == 0).all()


def test_nan_covariance_raises_covariance_error_naming_the_step():
    f = _pose_ukf(4, alpha=0.5)
    f.R = np.eye(3) * 0.1
    f.Q = np.eye(3) * 1e-3
    for _ in range(3):
        f.predict(u=np.ones((4, 2)))
        f.update(np.zeros((4, 3)))
    Q = np.stack([np.eye(3) * 1e-3] * 4)
    Q[2, 1, 1] = np.nan
    x_before, P_before = f.x.copy(), f.P.copy()
    with pytest.raises(CovarianceError) as info:
        f.predict(u=np.ones((4, 2)), Q=Q)
    assert info.value.step == 4 and info.value.member == 2
    assert "step 4" in str(info.value)
    assert isinstance(info.value, FloatingPointError)
    # the filter kept its state
    np.testing.assert_array_equal(f.x, x_before)
    np.testing.assert_array_equal(f.P, P_before)
    assert f.step == 3
    # a NaN measurement covariance in the update names the current step
    with pytest.raises(CovarianceError, match="step 3"):
        f.update(np.zeros((4, 3)), R=np.full((3, 3), np.nan))


@pytest.mark.parametrize("make", ["kf", "ekf", "aug"])
def test_other_filters_raise_covariance_error_on_nan(make):
    if make == "kf":
        f = KalmanFilter(2, 1, batch=2)
        f.H = np.array([[1.0, 0.0]])
        f.Q = np.array([[np.nan, 0], [0, 1]])
        call = f.predict
    elif make == "ekf":
        f = ExtendedKalmanFilter(2, 1)
        f.Q = np.array([[np.inf, 0], [0, 1]])

        def call():
            f.predict(lambda x: x, lambda x: np.eye(2))
    else:
        f = AugmentedUnscentedKalmanFilter(2, 1, 1, DT, lambda s: s[..., :1],
                                           lambda s, dt, w: s + w * np.nan,
                                           MerweScaledSigmaPoints(3, 0.5, 2, 0))
        call = f.predict
    with pytest.raises(CovarianceError, match="step 1"):
        call()


def test_linalg_never_raises_linalg_error_and_repairs():
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 5):
        A = rng.normal(size=(6, n, n))
        P = A @ np.swapaxes(A, 1, 2) + np.eye(n)
        P[2] = -np.eye(n)  # negative definite
        P[4] = np.zeros((n, n))  # singular
        L, rep = cholesky(P, step=7)
        assert rep.tolist() == [False, False, True, False, True, False]
        good = ~rep
        np.testing.assert_allclose(L[good], np.linalg.cholesky(P[good]), atol=1e-12)
        Pr, rep2 = repair_covariance(P)
        assert rep2.tolist() == rep.tolist()
        assert is_positive_definite(Pr).all()
        np.testing.assert_allclose(L @ np.swapaxes(L, 1, 2), Pr, atol=1e-12)
        np.testing.assert_allclose(Pr[good], P[good], atol=1e-12)
        assert (np.linalg.eigvalsh(Pr[rep]) >= 1e-12 * 0.99).all()
        with pytest.raises(CovarianceError) as info:
            bad = P.copy()
            bad[3, 0, 0] = np.nan
            cholesky(bad, step=7)
        assert info.value.step == 7 and info.value.member == 3


def test_small_solves_match_numpy():
    rng = np.random.default_rng(2)
    for m in (1, 2, 3, 4):
        A = rng.normal(size=(5, m, m))
        S = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(m)
        B = rng.normal(size=(5, m, 2))
        np.testing.assert_allclose(inv_spd(S), np.linalg.inv(S), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(det_spd(S), np.linalg.det(S), rtol=1e-10)
        np.testing.assert_allclose(solve_spd(S, B), np.linalg.solve(S, B), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(solve_spd(S, B[..., 0]), np.linalg.solve(S, B)[..., 0],
                                   rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(inv_spd(S[0]), np.linalg.inv(S[0]), rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------- no measurement


def _pair(alpha=0.5, N=4):
    fs = []
    for _ in range(2):
        f = UnscentedKalmanFilter(3, 6, DT, hx_vec, fx_vec, MerweScaledSigmaPoints(3, alpha, 2, 0),
                                  x_mean_fn=MEAN, residual_x=RES, batch=N)
        f.x = np.tile([0.1, 0.2, 0.3], (N, 1))
        f.P, f.Q, f.R = np.eye(3) * 0.1, np.eye(3) * 1e-3, np.eye(6) * 0.05
        fs.append(f)
    return fs


def test_update_none_makes_the_prior_the_posterior():
    f, _ = _pair()
    f.predict(u=np.ones((4, 2)))
    x_prior, P_prior = f.x.copy(), f.P.copy()
    f.update(None)
    np.testing.assert_array_equal(f.x, x_prior)
    np.testing.assert_array_equal(f.P, P_prior)
    np.testing.assert_array_equal(f.x_post, x_prior)
    np.testing.assert_array_equal(f.P_post, P_prior)
    assert (f.nis == 0).all() and (f.y == 0).all() and (f.K == 0).all()
    assert not f.measured.any()
    assert (f.log_likelihood == 0).all()
    # the next predict starts from there: same as a filter that skipped the update
    f.predict(u=np.ones((4, 2)))


def test_mask_updates_only_selected_members():
    full, masked = _pair()
    u = np.array([[1.0, 0.1]] * 4)
    for f in (full, masked):
        f.predict(u=u)
    z = hx_vec(np.tile([0.3, 0.1, 0.4], (4, 1))[:, None, :])[:, 0, :]
    mask = np.array([True, False, True, False])
    z_masked = z.copy()
    z_masked[~mask] = np.nan  # rows without a measurement are never read
    prior_x, prior_P = masked.x.copy(), masked.P.copy()
    full.update(z)
    masked.update(z_masked, mask=mask)
    np.testing.assert_array_equal(masked.x[~mask], prior_x[~mask])
    np.testing.assert_array_equal(masked.P[~mask], prior_P[~mask])
    np.testing.assert_allclose(masked.x[mask], full.x[mask], rtol=0, atol=1e-14)
    np.testing.assert_allclose(masked.P[mask], full.P[mask], rtol=0, atol=1e-14)
    assert masked.measured.tolist() == mask.tolist()
    assert (masked.nis[~mask] == 0).all() and np.isfinite(masked.nis).all()
    assert (masked.nis[mask] > 0).all()
    assert (masked.K[~mask] == 0).all() and (masked.y[~mask] == 0).all()
    assert np.isfinite(masked.log_likelihood).all()


@pytest.mark.parametrize("which", ["kf", "ekf"])
def test_kf_and_ekf_masks_and_none(which):
    N = 3
    H = np.array([[1.0, 0.0]])
    if which == "kf":
        f = KalmanFilter(2, 1, batch=N)
        f.H, f.F = H, np.array([[1.0, DT], [0.0, 1.0]])

        def pred():
            f.predict()

        def upd(z, mask=None):
            f.update(z, mask=mask)
    else:
        f = ExtendedKalmanFilter(2, 1, batch=N)

        def pred():
            f.predict(lambda x: x, lambda x: np.eye(2))

        def upd(z, mask=None):
            f.update(z, lambda x: x[:, :1], lambda x: H, mask=mask)
    f.x, f.P, f.Q, f.R = np.ones((N, 2)), np.eye(2), np.eye(2) * 0.01, np.eye(1) * 0.1
    pred()
    x0, P0 = f.x.copy(), f.P.copy()
    upd(None)
    np.testing.assert_array_equal(f.x, x0)
    np.testing.assert_array_equal(f.P, P0)
    upd(np.array([[2.0], [np.nan], [3.0]]), mask=np.array([True, False, True]))
    np.testing.assert_array_equal(f.x[1], x0[1])
    np.testing.assert_array_equal(f.P[1], P0[1])
    assert f.nis[1] == 0 and np.isfinite(f.x).all()
    assert (f.x[[0, 2], 0] > x0[[0, 2], 0]).all()
