"""Every filter, batched or not, owns writable x, P, Q, R, F, H (issue: in-place edits used to
raise "output array is read-only", and assigned arrays were aliased)."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    kf_predict,
)


def make(kind, batch):
    if kind == "kf":
        return KalmanFilter(2, 1, dim_u=1, batch=batch)
    if kind == "ekf":
        return ExtendedKalmanFilter(2, 1, batch=batch)
    return UnscentedKalmanFilter(2, 1, 0.1, lambda s: s[..., :1], lambda s, dt: s,
                                 MerweScaledSigmaPoints(2, 0.5, 2.0), batch=batch)


@pytest.mark.parametrize("kind", ["kf", "ekf", "ukf"])
@pytest.mark.parametrize("batch", [None, 4])
def test_in_place_edits_reach_the_filter(kind, batch):
    f = make(kind, batch)
    f.P *= 100.0
    f.x[..., 0] = 1.0
    f.Q *= 2.0
    f.R[...] = 0.5
    assert np.all(f.P[..., 0, 0] == 100.0) and np.all(f.x[..., 0] == 1.0)
    assert np.all(f.Q[..., 1, 1] == 2.0) and np.all(f.R == 0.5)
    for name in ("F", "H") if kind != "ukf" else ():
        getattr(f, name)[0, 0] = 3.0
        assert getattr(f, name)[0, 0] == 3.0


@pytest.mark.parametrize("kind", ["kf", "ekf", "ukf"])
def test_assigned_arrays_are_copied(kind):
    f = make(kind, None)
    x, P, Q = np.array([1.0, 2.0]), np.eye(2) * 3.0, np.eye(2) * 0.1
    f.x, f.P, f.Q = x, P, Q
    x[0], P[0, 0], Q[0, 0] = 9.0, 9.0, 9.0
    assert f.x[0] == 1.0 and f.P[0, 0] == 3.0 and f.Q[0, 0] == 0.1
    if kind != "ukf":
        F = np.eye(2)
        f.F = F
        F[0, 1] = 5.0
        assert f.F[0, 1] == 0.0


def test_scalar_covariances_mean_scalar_identity():
    f = KalmanFilter(2, 1)
    f.P, f.Q = 4.0, 0.5
    np.testing.assert_array_equal(f.P, 4.0 * np.eye(2))
    np.testing.assert_array_equal(f.Q, 0.5 * np.eye(2))
    p = kf_predict(np.zeros(2), 4.0, np.eye(2), 0.5)
    np.testing.assert_array_equal(p.P, 4.5 * np.eye(2))


def test_a_column_state_is_one_member_in_the_pure_functions():
    F = np.array([[1.0, 0.1], [0.0, 1.0]])
    col = kf_predict(np.array([[1.0], [2.0]]), np.eye(2), F, np.eye(2) * 0.1)
    row = kf_predict(np.array([1.0, 2.0]), np.eye(2), F, np.eye(2) * 0.1)
    np.testing.assert_array_equal(col.x, row.x)
    np.testing.assert_array_equal(col.P, row.P)
    assert col.x.shape == (2,)
