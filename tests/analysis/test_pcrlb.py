"""The PCRLB against the Kalman filter's closed form, and its pose Jacobians against finite
differences of the loop's own motion."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.analysis.pcrlb import (
    efficiency,
    information_recursion,
    measurement_information,
    pose_pcrlb,
    wheel_noise_jacobian,
)
from diffdrive.estimation import kf_predict, kf_update
from diffdrive.models import get_preset
from diffdrive.models.kinematics import arc_step, wheels_to_body


def _kf_P(P0, F, Q, H, R, T):
    x = np.zeros(P0.shape[0])
    out = [P0]
    P = P0
    for _ in range(T):
        pr = kf_predict(x, P, F, Q)
        up = kf_update(pr.x, pr.P, H @ pr.x, H, R)
        P = up.P
        out.append(P)
    return np.array(out)


@pytest.mark.parametrize("form,singular", [("tichavsky", False), ("singular", False),
                                           ("singular", True), ("auto", True)])
def test_linear_gaussian_bound_is_the_kf_covariance(form, singular):
    rng = np.random.default_rng(3)
    n, m, T, R_runs = 3, 2, 40, 5
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    G = rng.standard_normal((n, 2))
    Q = G @ G.T * 0.01 if singular else np.diag([0.02, 0.01, 0.03])  # rank 2 when singular
    H = rng.standard_normal((m, n))
    R = np.diag([0.04, 0.09])
    P0 = np.diag([1.0, 2.0, 0.5])
    Jz = H.T @ np.linalg.inv(R) @ H
    tile = lambda A: np.broadcast_to(A, (T, R_runs, n, n))  # noqa: E731
    J, used = information_recursion(np.linalg.inv(P0), tile(F), tile(Q), tile(Jz), form)
    assert used == ("singular" if form == "auto" else form)
    P_kf = _kf_P(P0, F, Q, H, R, T)
    rel = np.abs(np.linalg.inv(J) - P_kf).max(axis=(1, 2)) / np.abs(P_kf).max(axis=(1, 2))
    assert rel.max() < 1e-10


def test_an_unknown_form_is_refused():
    with pytest.raises(ValueError, match="form"):
        information_recursion(np.eye(1), np.ones((1, 1, 1, 1)), np.ones((1, 1, 1, 1)),
                              np.zeros((1, 1, 1, 1)), "other")  # type: ignore[arg-type]


def test_noise_jacobian_matches_finite_differences_of_the_plant_model():
    p = get_preset("ucla-pset")
    u = np.array([[1.3, 4.9]])
    G = wheel_noise_jacobian(u, p.l, p.r)[0]
    h = 1e-6
    for j in range(4):
        w = np.zeros(4)
        w[j] = h
        rates = lambda w: (u[0] + w[:2]) * (1.0 + w[2:])  # noqa: E731
        d = (wheels_to_body(rates(w), p) - wheels_to_body(rates(-w), p)) / (2 * h)
        assert np.allclose(d, G[:, j], rtol=1e-7, atol=1e-9)


def test_pose_bound_shrinks_with_readings_and_efficiency_of_the_truth_is_zero():
    p = get_preset("ucla-pset")
    T, R_runs, dt = 20, 3, 0.1
    u = np.tile([2.0, 5.0], (T, 1))
    truth = np.zeros((T + 1, R_runs, 3))
    truth[0, :, 2] = [0.0, 0.01, -0.01]
    for k in range(T):
        V = wheels_to_body(u[k], p)
        truth[k + 1] = arc_step(truth[k], V[0], V[1], dt)
    Qw = np.diag([0.68**2, 0.68**2, 0.05**2, 0.05**2])
    P0 = np.eye(3) * 1e-3
    free = pose_pcrlb(truth, u, dt, p, P0, Qw)
    seen = pose_pcrlb(truth, u, dt, p, P0, Qw, heading_sigma=1e-3)
    assert free.form == "singular"
    assert np.all(np.diff(free.bound[:, 0, 0]) > 0)  # no readings: the bound only grows
    assert np.all(seen.std[1:, 2] < 1e-3)  # one heading reading pins θ below its σ
    assert np.all(seen.std[1:, 2] < free.std[1:, 2])
    assert efficiency(truth, truth, seen)["position"] == 0.0


def test_heading_information_is_one_over_sigma_squared():
    Jz = measurement_information(np.zeros((2, 3)), 0.1, None)
    assert np.allclose(Jz[:, 2, 2], 100.0) and np.allclose(Jz[:, :2], 0.0)
