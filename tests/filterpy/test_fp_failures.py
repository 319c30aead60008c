"""Where FilterPy fails (LinAlgError, NaN, silent negative variance), the drop-in repairs
and counts, or raises a typed error, as documented in docs/api.md."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy import kalman as fpk

from diffdrive import filterpy as ddk
from diffdrive.estimation.linalg import is_positive_definite

F_CV = np.array([[1.0, 1.0], [0.0, 1.0]])


def test_singular_innovation_covariance():
    """A perfect measurement of one component and none of the other: S is singular."""

    def make(mod):
        f = mod.KalmanFilter(2, 2)
        f.x = np.array([[1.0], [2.0]])
        f.H = np.array([[1.0, 0.0], [0.0, 0.0]])
        f.R = np.zeros((2, 2))
        return f

    with pytest.raises(np.linalg.LinAlgError):
        make(fpk).update(np.array([[1.5], [0.0]]))
    f = make(ddk)
    f.update(np.array([[1.5], [0.0]]))
    assert f.repairs == 1 and f.last_repaired
    # the measured component takes the perfect measurement, the other is untouched
    np.testing.assert_allclose(f.x.ravel(), [1.5, 2.0], atol=1e-9)
    assert is_positive_definite(f.P)


def test_indefinite_covariance_given_to_the_ukf():
    def make(mod):
        f = mod.UnscentedKalmanFilter(2, 1, 0.1, lambda x: x[:1], lambda x, dt: x,
                                      mod.MerweScaledSigmaPoints(2, 0.1, 2.0, 0.0))
        f.P = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3 and −1
        return f

    with pytest.raises(np.linalg.LinAlgError):
        make(fpk).predict()
    f = make(ddk)
    f.predict()
    f.update(np.array([0.5]))
    assert f.repairs == 1
    assert np.all(np.isfinite(f.x)) and is_positive_definite(f.P)


def test_silent_negative_variance():
    """P = 1e10·I, R = 1e-6: P − K S Kᵀ cancels to a negative variance in FilterPy."""

    def make(mod):
        f = mod.UnscentedKalmanFilter(2, 1, 1.0, lambda x: x[:1], lambda x, dt: F_CV @ x,
                                      mod.MerweScaledSigmaPoints(2, 0.5, 2.0, 0.0))
        f.P = np.eye(2) * 1e10
        f.R = np.array([[1e-6]])
        f.Q = np.eye(2) * 1e-9
        f.predict()
        f.update(np.array([0.0]))
        return f

    assert make(fpk).P[0, 0] < 0.0  # FilterPy goes on with it; its next predict fails
    f = make(ddk)
    assert f.repairs == 1 and is_positive_definite(f.P)
    # clipped to the relative floor 64·eps·max|λ| (≈ 7e-5 here): positive, near 0
    assert 0.0 < f.P[0, 0] < 1e-4
    for _ in range(5):  # and it goes on
        f.predict()
        f.update(np.array([1.0]))
    assert np.all(np.isfinite(f.x))


def test_nan_measurement_raises_a_typed_error_and_keeps_the_state():
    def make(mod):
        f = mod.KalmanFilter(2, 1)
        f.H = np.array([[1.0, 0.0]])
        f.predict()
        return f

    theirs = make(fpk)
    theirs.update(np.nan)
    assert np.isnan(theirs.x).all()  # FilterPy: NaN from then on
    ours = make(ddk)
    x, P = ours.x.copy(), ours.P.copy()
    with pytest.raises(ddk.CovarianceError, match="non-finite") as err:
        ours.update(np.nan)
    assert isinstance(err.value, FloatingPointError) and err.value.step == 1
    np.testing.assert_array_equal(ours.x, x)
    np.testing.assert_array_equal(ours.P, P)


def test_ukf_batch_filter_with_a_missing_first_measurement():
    """FilterPy 2.0.0 raises TypeError on zs[0] = None; the drop-in filters it."""

    def make(mod):
        return mod.UnscentedKalmanFilter(2, 2, 1.0, lambda x: x, lambda x, dt: x + dt,
                                         mod.MerweScaledSigmaPoints(2, 0.3, 2.0, 0.0))

    zs = [None, np.array([1.0, 2.0]), np.array([2.5, 2.0])]
    with pytest.raises(TypeError):
        make(fpk).batch_filter(zs)
    means, covs = make(ddk).batch_filter(zs)
    ref = make(fpk)
    for i, z in enumerate(zs):
        ref.predict()
        ref.update(z)
        np.testing.assert_allclose(means[i], ref.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(covs[i], ref.P, rtol=1e-12, atol=1e-12)
    with pytest.raises(TypeError, match="length 2"):
        make(ddk).batch_filter([None, np.array([1.0])])
