"""Each sensor's measurement model (diffdrive.sensors.models, the loop's kernels) against
closed forms written here, central differences of its own h, and the landmark filter's
consistency on simulated runs (NEES within its χ² band)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from diffdrive.scenario import load_scenario
from diffdrive.sensors.models import sensor_models
from diffdrive.sim.plan import make_plan

CAMERA = ["sensors.landmarks.mount=[0.12,-0.03]", "sensors.landmarks.range_bias=0.04",
          "sensors.landmarks.range_scale=1.03", "sensors.landmarks.bearing_offset=0.02"]


def _models(name: str, extra: list[str] | None = None) -> dict:
    plan = make_plan(load_scenario(name, extra or []), [1])
    return sensor_models(plan.lp, plan.cs)


def test_landmark_h_is_range_and_bearing_from_the_mounted_camera() -> None:
    m = _models("mrclam-like", CAMERA)["landmarks"]
    g = np.random.default_rng(3)
    X = np.column_stack([g.uniform(0, 4, 50), g.uniform(-4, 4, 50), g.uniform(-4, 4, 50)])
    L = np.column_stack([g.uniform(0, 4, 50), g.uniform(-4, 4, 50)])
    Z = m.h(X, L)
    c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
    cam = X[:, :2] + np.column_stack([0.12 * c + 0.03 * s, 0.12 * s - 0.03 * c])
    d = L - cam
    rng = 1.03 * np.hypot(d[:, 0], d[:, 1]) + 0.04
    brg = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - X[:, 2] + 0.02)))
    np.testing.assert_allclose(Z[:, 0], rng, rtol=1e-13)
    np.testing.assert_allclose(Z[:, 1], brg, atol=1e-13)
    assert m.angular.tolist() == [False, True]


@pytest.mark.parametrize("kind", ["landmarks", "ranges", "pose", "heading"])
def test_the_jacobian_is_the_derivative_of_h(kind: str) -> None:
    name = "mrclam-like" if kind == "landmarks" else "pset-trial-5"
    m = _models(name, CAMERA if kind == "landmarks" else ["sensors.pose.enabled=true"])[kind]
    # poses well inside the arena (ranges) or near the landmark map (landmarks)
    g = np.random.default_rng(5)
    X = np.column_stack([g.uniform(-0.1, 0.1, 20), g.uniform(-0.2, 0.2, 20),
                         g.uniform(-3, 3, 20)])
    L = np.column_stack([g.uniform(1, 3, 20), g.uniform(1, 3, 20)])
    land = L if kind == "landmarks" else None
    H = m.jacobian(X, land)
    eps = 1e-6
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = eps
        dz = m.h(X + dx, land) - m.h(X - dx, land)
        if kind in ("landmarks", "pose", "heading"):
            dz[..., m.angular] = np.angle(np.exp(1j * dz[..., m.angular]))
        np.testing.assert_allclose(H[..., j], dz / (2 * eps), atol=1e-6, err_msg=f"∂/∂x{j}")


def test_the_wheel_sensors_h_is_the_wheels_of_v() -> None:
    ms = _models("every-feature")
    V = np.array([[0.5, 0.2], [-0.3, 1.1]])
    l, r = ms["wheel_rates"].l, ms["wheel_rates"].r
    np.testing.assert_allclose(ms["wheel_rates"].h(V),
                               np.column_stack([(V[:, 0] - l * V[:, 1]) / r,
                                                (V[:, 0] + l * V[:, 1]) / r]), rtol=1e-14)
    np.testing.assert_array_equal(ms["encoders"].h(V), V)
    np.testing.assert_array_equal(ms["gyro"].h(V), V[:, 1:])


def test_the_range_sigma_grows_with_the_range() -> None:
    m = _models("pset-trial-5")["ranges"]
    z = np.array([[0.0, 0.2], [0.5, 0.1], [0.3, 0.3]])  # (readings, the 2 beams)
    np.testing.assert_allclose(m.sigma(z), np.hypot(0.001, 0.03 * z), rtol=1e-15)
    R = m.R(z)
    assert R.shape == (3, 2, 2)
    np.testing.assert_allclose(R[1], np.diag(np.hypot(0.001, 0.03 * z[1]) ** 2), rtol=1e-15)


def test_the_landmark_range_sigma_grows_with_the_range() -> None:
    m = _models("mrclam-like", ["sensors.landmarks.sigma_range=0.05",
                                "sensors.landmarks.sigma_range_rel=0.04",
                                "sensors.landmarks.sigma_bearing=0.01"])["landmarks"]
    z = np.array([[0.5, 0.1], [2.0, -0.3], [6.0, 0.0]])  # (range, bearing) readings
    np.testing.assert_allclose(m.sigma(z)[:, 0], np.sqrt(0.05 ** 2 + (0.04 * z[:, 0]) ** 2),
                               rtol=1e-15)
    np.testing.assert_allclose(m.sigma(z)[:, 1], 0.01, rtol=1e-15)


@pytest.mark.slow
def test_simulated_landmark_ranges_spread_as_their_sigma() -> None:
    """The simulated range's error, binned by range, has the sd hypot(σ_range, σ_rel ρ):
    each bin's sample variance within its χ² 99.9 % band."""
    from diffdrive.logs.record import record_log

    s = load_scenario("mrclam-like", ["duration=600", "sensors.landmarks.sigma_range=0.02",
                                      "sensors.landmarks.sigma_range_rel=0.05"])
    log = record_log(s, 3, ros=False)
    assert log.truth is not None
    marks = {int(i): (x, y) for i, x, y in s.sensors.landmarks.map}
    slots = log.readings["landmarks"].reshape(log.t.size, -1, 3)
    rho, err = [], []
    for k, j in zip(*np.nonzero(np.isfinite(slots[:, :, 0])), strict=True):
        i, z, _ = slots[k, j]
        x, y = marks[int(i)]
        r = math.hypot(x - log.truth[k, 0], y - log.truth[k, 1])  # camera at the centre
        rho.append(r)
        err.append(z - r)
    rho_a, err_a = np.array(rho), np.array(err)
    edges = np.quantile(rho_a, [0.0, 0.25, 0.5, 0.75, 1.0])
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        e = err_a[(rho_a >= lo) & (rho_a < hi)]
        sd = np.sqrt(0.02 ** 2 + (0.05 * rho_a[(rho_a >= lo) & (rho_a < hi)]) ** 2)
        stat = float(((e / sd) ** 2).sum())  # χ²(n) when each error has its own σ
        a, b = chi2.ppf([0.0005, 0.9995], e.size)
        assert e.size > 200 and a <= stat <= b, (lo, hi, e.size, stat, a, b)

    m = _models("mrclam-like")["landmarks"]
    xy = m.landmark_xy([6, 20, 5, 21, 6.5, np.nan])
    assert np.isfinite(xy[:2]).all() and np.isnan(xy[2:]).all()
    with pytest.raises(ValueError, match="needs the landmark"):
        m.h(np.zeros(3))


VELOCITY = ["robot.inputs=velocity", "robot.velocity_noise.sigma_v=0.02",
            "robot.velocity_noise.sigma_omega=0.05"]


@pytest.mark.parametrize("extra", [
    [], ["estimation.pose_filter=ukf"], VELOCITY,
    [*VELOCITY, "robot.velocity_noise.form=continuous", "sensors.landmarks.sigma_range=0.03",
     "sensors.landmarks.sigma_range_rel=0.04"]],
    ids=["ekf", "ukf", "ekf-velocity-inputs", "ekf-continuous-range-proportional"])
def test_the_landmark_filter_is_consistent_on_simulated_runs(extra: list[str]) -> None:
    """Mean NEES over 40 runs × the run's steps within the two-sided 99 % band of χ²(3 · n)/n
    for n = 40 independent runs (each run's time-mean NEES counted as one draw of mean 3), and
    the landmark NIS near its 2 degrees of freedom."""
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds

    s = load_scenario("mrclam-like", ["duration=60", *extra])
    r = simulate(s, derive_seeds(11, 40), keep=0)
    nees = np.asarray(r.metrics["nees_mean"], dtype=float)
    n = nees.size
    lo, hi = chi2.ppf([0.005, 0.995], 3 * n) / n
    assert lo <= nees.mean() <= hi, (nees.mean(), lo, hi)
    nis = float(np.nanmean(np.asarray(r.metrics["nis_mean"], dtype=float)))
    assert math.isclose(nis, 2.0, rel_tol=0.15), nis
