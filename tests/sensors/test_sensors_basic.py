"""Simple sensors, angle wrapping and sample scheduling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from diffdrive.sensors import (
    Gyro,
    HeadingSensor,
    PoseSensor,
    WheelEncoders,
    WheelRateEncoders,
    period_steps,
    wrap_angle,
)

M = 50_000
SE = 1.0 / math.sqrt(2 * M)  # relative standard error of a sample std


# ----------------------------------------------------------------------------- wrap_angle
def test_wrap_angle_boundaries() -> None:
    pi = math.pi
    a = np.array([0.0, pi, -pi, 3 * pi, -3 * pi, 2 * pi, -2 * pi, pi / 2, -pi / 2, 7.0])
    expect = np.array([0.0, pi, pi, pi, pi, 0.0, 0.0, pi / 2, -pi / 2, 7.0 - 2 * pi])
    np.testing.assert_allclose(wrap_angle(a), expect, atol=1e-15)
    assert wrap_angle(np.nextafter(-pi, 0.0)) > -pi
    assert wrap_angle(-pi) == pi
    assert wrap_angle(np.zeros((2, 3))).shape == (2, 3)


@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_angle_property(a: float) -> None:
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    # Same direction as atan2(sin a, cos a), and shifted by a whole number of turns.
    assert abs(math.remainder(w - math.atan2(math.sin(a), math.cos(a)), 2 * math.pi)) < 1e-11
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-11


# ----------------------------------------------------------------------------- is_due
def test_is_due_10hz_at_100hz_sim() -> None:
    s = PoseSensor(0.01, 0.01, rate_hz=10.0)
    assert [k for k in range(35) if s.is_due(k, 0.01)] == [0, 10, 20, 30]
    assert period_steps(10.0, 0.01) == 10
    assert period_steps(50.0, 0.001) == 20
    assert period_steps(10.0, 0.1) == 1
    assert period_steps(None, 0.01) == 1


def test_is_due_every_step_and_bad_rates() -> None:
    always = HeadingSensor()
    assert all(always.is_due(k, 0.01) for k in range(20))
    with pytest.raises(ValueError, match="not a whole number"):
        PoseSensor(0.01, 0.01, rate_hz=3.0).is_due(0, 0.01)  # 33.3 steps
    with pytest.raises(ValueError, match="not a whole number"):
        Gyro(0.01, rate_hz=200.0).is_due(0, 0.01)  # faster than the simulation
    with pytest.raises(ValueError):
        HeadingSensor(rate_hz=0.0)
    with pytest.raises(ValueError):
        always.is_due(0, 0.0)
    with pytest.raises(ValueError):
        always.is_due(-1, 0.01)


# ----------------------------------------------------------------------------- sensors
def test_wheel_encoders() -> None:
    enc = WheelEncoders(sigma_v=0.02, sigma_omega=0.1)
    assert enc.dim == enc.noise_dim == 2
    rng = np.random.default_rng(1)
    vel = np.tile([0.5, -0.3], (M, 1))
    z = enc.measure(vel, rng.standard_normal((M, 2)))
    np.testing.assert_allclose((z - vel).std(axis=0, ddof=1), [0.02, 0.1], rtol=6 * SE)
    np.testing.assert_array_equal(enc.h(vel[:3]), vel[:3])
    np.testing.assert_array_equal(enc.R(vel[:4]), np.tile(np.diag([0.02**2, 0.1**2]), (4, 1, 1)))
    np.testing.assert_array_equal(enc.jacobian(vel[:2]), np.tile(np.eye(2), (2, 1, 1)))
    with pytest.raises(ValueError):
        enc.measure(vel[:3], np.zeros((3, 3)))
    with pytest.raises(ValueError):
        WheelEncoders(-1.0, 0.1)


def test_wheel_rate_encoders() -> None:
    enc = WheelRateEncoders(sigma_rate=[0.68, 0.3])
    rng = np.random.default_rng(2)
    rates = np.tile([4.75, 5.0], (M, 1))
    z = enc.measure(rates, rng.standard_normal((M, 2)))
    np.testing.assert_allclose((z - rates).std(axis=0, ddof=1), [0.68, 0.3], rtol=6 * SE)
    np.testing.assert_array_equal(WheelRateEncoders(0.5).R(rates[:1])[0], 0.25 * np.eye(2))


def test_pose_sensor_wraps_heading() -> None:
    ps = PoseSensor(sigma_xy=0.01, sigma_theta=0.2)
    pose = np.array([[1.0, 2.0, 3 * np.pi - 0.1], [0.0, 0.0, -np.pi]])
    np.testing.assert_allclose(ps.h(pose), [[1.0, 2.0, np.pi - 0.1], [0.0, 0.0, np.pi]])
    rng = np.random.default_rng(3)
    truth = np.tile([0.3, -0.4, np.pi - 0.05], (M, 1))  # noise pushes theta across +-pi
    z = ps.measure(truth, rng.standard_normal((M, 3)))
    assert np.all((z[:, 2] > -np.pi) & (z[:, 2] <= np.pi))
    assert np.mean(z[:, 2] < 0) > 0.3  # many wrapped
    r = ps.residual(z, ps.h(truth))
    assert np.all(np.abs(r[:, 2]) <= np.pi)
    np.testing.assert_allclose(r.std(axis=0, ddof=1), [0.01, 0.01, 0.2], rtol=6 * SE)
    np.testing.assert_allclose(
        np.diagonal(ps.R(truth[:2]), axis1=1, axis2=2)[0], [1e-4, 1e-4, 0.04]
    )


def test_heading_sensor() -> None:
    hs = HeadingSensor()
    assert hs.sigma == pytest.approx(np.deg2rad(0.1))
    assert hs.dim == hs.noise_dim == 1
    pose = np.array([[0.0, 0.0, -np.pi + 1e-4]] * M)
    rng = np.random.default_rng(5)
    z = hs.measure(pose, rng.standard_normal((M, 1)))
    assert z.shape == (M, 1)
    assert np.all((z > -np.pi) & (z <= np.pi)) and np.mean(z > 0) > 0.1
    res = hs.residual(z, hs.h(pose))
    np.testing.assert_allclose(res.std(ddof=1), np.deg2rad(0.1), rtol=6 * SE)
    np.testing.assert_allclose(hs.R(pose[:2]), np.full((2, 1, 1), np.deg2rad(0.1) ** 2))
    np.testing.assert_array_equal(hs.jacobian(pose[:1]), [[[0.0, 0.0, 1.0]]])


def test_gyro_bias_and_noise() -> None:
    g = Gyro(sigma=0.05, bias=0.01)
    vel = np.tile([0.4, 1.5], (M, 1))
    np.testing.assert_allclose(g.h(vel[:2]), [[1.51], [1.51]])
    rng = np.random.default_rng(6)
    err = g.measure(vel, rng.standard_normal((M, 1)))[:, 0] - 1.5
    assert err.mean() == pytest.approx(0.01, abs=6 * 0.05 / math.sqrt(M))
    assert err.std(ddof=1) == pytest.approx(0.05, rel=6 * SE)
    np.testing.assert_array_equal(g.jacobian(vel[:1]), [[[0.0, 1.0]]])
