"""RangeFinders: closed-form ranges, noise statistics, clipping, covariance and Jacobian."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffdrive.sensors import RangeFinders, WallMap


def test_defaults_front_and_right_in_default_arena() -> None:
    rf = RangeFinders()
    assert rf.dim == rf.noise_dim == 2
    np.testing.assert_allclose(rf.mount_angles, [0.0, -np.pi / 2])
    poses = np.array(
        [
            [0.0, 0.0, 0.0],  # front +x -> 0.25, right -y -> 0.375
            [0.0, 0.0, np.pi / 4],  # front (1,1)/sqrt2 and right (1,-1)/sqrt2 -> x = 0.25
            [0.1, 0.2, np.pi / 2],  # front +y -> 0.175, right +x -> 0.15
            [-0.1, 0.0, np.pi],  # front -x -> 0.15, right +y -> 0.375
        ]
    )
    expect = np.array(
        [[0.25, 0.375], [0.25 * math.sqrt(2)] * 2, [0.175, 0.15], [0.15, 0.375]],
    )
    np.testing.assert_allclose(rf.h(poses), expect, atol=1e-14)


def test_h_on_sigma_point_batches() -> None:
    rf = RangeFinders(mount_angles=(0.0, np.pi / 2, np.pi, -np.pi / 2))
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.2, -0.3, -np.pi], [0.2, 0.3, np.pi], (5, 7, 3))  # (N, S, 3)
    z = rf.h(pts)
    assert z.shape == (5, 7, 4)
    np.testing.assert_array_equal(z.reshape(-1, 4), rf.h(pts.reshape(-1, 3)))
    # Every hit point lies on the boundary of the rectangle: on one wall line, inside the others.
    ang = pts[..., 2:3] + rf.mount_angles
    hx = pts[..., 0:1] + z * np.cos(ang)
    hy = pts[..., 1:2] + z * np.sin(ang)
    on_x = np.isclose(np.abs(hx), 0.25, rtol=0, atol=1e-12) & (np.abs(hy) <= 0.375 + 1e-12)
    on_y = np.isclose(np.abs(hy), 0.375, rtol=0, atol=1e-12) & (np.abs(hx) <= 0.25 + 1e-12)
    assert np.all(on_x | on_y)


def test_noise_std_matches_model() -> None:
    sa, sr = 0.004, 0.05
    rf = RangeFinders(sigma_abs=sa, sigma_rel=sr)
    poses = np.array([[0.0, 0.0, 0.0], [0.15, -0.2, 0.7], [-0.2, 0.3, -2.0]])
    m = 40_000
    rng = np.random.default_rng(42)
    big = np.repeat(poses, m, axis=0)
    z = rf.measure(big, rng.standard_normal((3 * m, 2)))
    rho = rf.h(poses)
    err = (z - np.repeat(rho, m, axis=0)).reshape(3, m, 2)
    sigma = np.sqrt(sa**2 + (sr * rho) ** 2)  # the model, written out here
    assert np.all(rho > 6 * sigma)  # clipping at 0 never matters for these poses
    se = 1.0 / math.sqrt(2 * m)  # relative standard error of a sample std
    np.testing.assert_allclose(err.std(axis=1, ddof=1), sigma, rtol=6 * se)
    np.testing.assert_allclose(err.mean(axis=1), 0.0, atol=6 * sigma.max() / math.sqrt(m))
    # R is diag(sigma^2) at the same ranges, from a pose or from ranges.
    r = rf.R(poses)
    assert r.shape == (3, 2, 2)
    np.testing.assert_allclose(np.diagonal(r, axis1=1, axis2=2), sigma**2, rtol=1e-14)
    np.testing.assert_array_equal(r[:, 0, 1], 0.0)
    np.testing.assert_allclose(rf.R(ranges=rho), r, rtol=1e-14)
    with pytest.raises(ValueError):
        rf.R()
    with pytest.raises(ValueError):
        rf.R(poses, ranges=rho)


def test_noise_is_per_robot() -> None:
    rf = RangeFinders(sigma_abs=0.01, sigma_rel=0.03)
    rng = np.random.default_rng(9)
    poses = rng.uniform([-0.2, -0.3, -np.pi], [0.2, 0.3, np.pi], (50, 3))
    eps = rng.standard_normal((50, 2))
    np.testing.assert_array_equal(rf.measure(poses[:7], eps[:7]), rf.measure(poses, eps)[:7])
    np.testing.assert_array_equal(rf.measure(poses, np.zeros((50, 2))), rf.h(poses))
    with pytest.raises(ValueError):
        rf.measure(poses, eps[:, :1])


def test_max_range_clipping_and_flags() -> None:
    rf = RangeFinders(mount_angles=(0.0, np.pi / 2), max_range=0.3, sigma_abs=0.05)
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2]])
    rho, sat = rf.h_flagged(pose)
    # Facing +x: front 0.25 (live), left (+y) 0.375 -> 0.3 (saturated); rotated: front +y (sat),
    # left -x 0.25.
    np.testing.assert_allclose(rho, [[0.25, 0.3], [0.3, 0.25]], atol=1e-14)
    np.testing.assert_array_equal(sat, [[False, True], [True, False]])
    np.testing.assert_array_equal(rf.h(pose), rho)
    # Huge positive / negative normals: live beams clip to [0, max_range]; saturated beams
    # report exactly max_range.
    z_hi = rf.measure(pose, np.full((2, 2), 100.0))
    z_lo = rf.measure(pose, np.full((2, 2), -100.0))
    np.testing.assert_array_equal(z_hi, [[0.3, 0.3], [0.3, 0.3]])
    np.testing.assert_array_equal(z_lo, [[0.0, 0.3], [0.3, 0.0]])
    rng = np.random.default_rng(4)
    z = rf.measure(np.repeat(pose, 1000, axis=0), rng.standard_normal((2000, 2)))
    assert np.all((z >= 0.0) & (z <= 0.3))
    # The Jacobian of a saturated beam is zero (h is flat there).
    jac = rf.jacobian(pose)
    np.testing.assert_array_equal(jac[0, 1], 0.0)
    np.testing.assert_array_equal(jac[1, 0], 0.0)
    assert np.abs(jac[0, 0]).sum() > 0


def test_outside_arena_no_nan() -> None:
    rf = RangeFinders(sigma_rel=0.05)
    pose = np.array([[1.0, 0.0, 0.0]])  # outside, facing away: no wall on either beam
    z = rf.measure(pose, np.ones((1, 2)))
    assert np.all(np.isinf(z)) and not np.any(np.isnan(z))
    np.testing.assert_array_equal(rf.jacobian(pose), 0.0)


def test_jacobian_closed_form_and_fd() -> None:
    rf = RangeFinders()
    x, y, th = 0.05, -0.1, 0.3
    jac = rf.jacobian(np.array([[x, y, th]]))
    assert jac.shape == (1, 2, 3)
    # Front beam hits x = 0.25: rho = (0.25 - x) / cos th.
    np.testing.assert_allclose(
        jac[0, 0], [-1 / math.cos(th), 0.0, (0.25 - x) * math.sin(th) / math.cos(th) ** 2]
    )
    # Right beam (th - pi/2) hits y = -0.375: rho = (y + 0.375) / cos th.
    np.testing.assert_allclose(
        jac[0, 1], [0.0, 1 / math.cos(th), (y + 0.375) * math.sin(th) / math.cos(th) ** 2]
    )
    # Central differences on a general map, away from corners.
    poly = WallMap.polygon([(0, 0), (2.0, 0.1), (1.6, 0.9), (2.2, 1.8), (0.2, 2.0)])
    rf2 = RangeFinders(mount_angles=(0.0, 1.0, -2.0), wall_map=poly)
    poses = np.array([[0.8, 0.7, 0.2], [1.2, 1.2, -1.1], [0.5, 1.5, 2.5]])
    jac = rf2.jacobian(poses)
    h = 1e-6
    fd = np.stack(
        [(rf2.h(poses + h * e) - rf2.h(poses - h * e)) / (2 * h) for e in np.eye(3)], axis=-1
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7)
    assert rf2.jacobian(poses[None]).shape == (1, 3, 3, 3)


def test_rate_and_validation() -> None:
    rf = RangeFinders(rate_hz=20.0)
    assert [s for s in range(12) if rf.is_due(s, 0.01)] == [0, 5, 10]
    with pytest.raises(ValueError):
        RangeFinders(max_range=0.0)
    with pytest.raises(ValueError):
        RangeFinders(sigma_rel=-0.1)
    with pytest.raises(ValueError):
        RangeFinders(mount_angles=())
    with pytest.raises(ValueError):
        rf.h(np.zeros((3, 2)))
