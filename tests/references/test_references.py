"""References: analytic feed-forward against finite differences of the curve itself."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.references import Circle, FigureEight, StraightLine, Waypoints

REFS = [
    StraightLine((1.0, 2.0), 0.7, 1.3),
    Circle((0.5, -1.0), 3.0, 1.2, 0.4),
    Circle((0.0, 0.0), 2.0, 0.8, 0.0, clockwise=True),
    FigureEight((0.0, 0.0), 3.0, 2.0, 20.0),
    Waypoints([(0, 0), (2, 1), (4, 0), (6, 2), (8, 2)], 1.0),
]


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_feedforward_matches_finite_differences(ref):
    h = 1e-4
    t = np.linspace(0.3, 8.0, 200)
    r = ref(t)
    rp, rm = ref(t + h), ref(t - h)
    xd = (rp.x - rm.x) / (2 * h)
    yd = (rp.y - rm.y) / (2 * h)
    np.testing.assert_allclose(r.v, np.hypot(xd, yd), atol=1e-6)
    np.testing.assert_allclose(np.cos(r.theta), xd / np.hypot(xd, yd), atol=1e-6)
    th_dot = np.angle(np.exp(1j * (rp.theta - rm.theta))) / (2 * h)
    np.testing.assert_allclose(r.omega, th_dot, atol=1e-5)
    np.testing.assert_allclose(r.v_dot, (rp.v - rm.v) / (2 * h), atol=1e-5)
    if not isinstance(ref, Waypoints):  # the spline's ω̇ jumps at knots
        np.testing.assert_allclose(r.omega_dot, (rp.omega - rm.omega) / (2 * h), atol=1e-4)


def test_circle_closed_form():
    c = Circle((0.0, 0.0), 4.0, 1.0)
    r = c(np.array([0.0, np.pi]))
    np.testing.assert_allclose([r.x[0], r.y[0], r.theta[0]], [4.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(r.omega, 0.25)
    np.testing.assert_allclose(r.v, 1.0)


def test_paper_straight_reference():
    r = StraightLine((0.0, 4.0), 0.0, 1.0)(np.array([0.0, 2.5]))
    np.testing.assert_array_equal(r.y, [4.0, 4.0])
    np.testing.assert_array_equal(r.x, [0.0, 2.5])
    np.testing.assert_array_equal(r.theta, [0.0, 0.0])
    np.testing.assert_array_equal(r.omega, [0.0, 0.0])


def test_figure8_speed_stays_positive():
    f = FigureEight((0, 0), 3.0, 3.0, 30.0)
    assert f.min_speed > 0.2
    assert f(np.linspace(0, 60, 5001)).v.min() >= f.min_speed - 1e-9


def test_waypoints_pass_through_points_and_continue():
    pts = [(0, 0), (2, 1), (4, 0)]
    w = Waypoints(pts, 1.0)
    r = w(w.knots)
    np.testing.assert_allclose(np.c_[r.x, r.y], pts, atol=1e-12)
    beyond = w(np.array([w.knots[-1] + 1.0]))
    assert np.isfinite(beyond.x).all() and beyond.v[0] > 0
