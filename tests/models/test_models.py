"""Robot models against closed forms."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from diffdrive.models import (
    acceleration,
    arc_step,
    body_to_wheels,
    get_preset,
    limit_wheel_rates,
    rk4_step_linear_velocity,
    torques_for_acceleration,
    wheels_to_body,
)


def closed_form_arc(pose, v, w, t):
    x, y, th = pose
    if w == 0.0:
        return np.array([x + v * t * np.cos(th), y + v * t * np.sin(th), th])
    return np.array([x + v / w * (np.sin(th + w * t) - np.sin(th)),
                     y - v / w * (np.cos(th + w * t) - np.cos(th)), th + w * t])


@settings(max_examples=300, deadline=None)
@given(x=st.floats(-10, 10), y=st.floats(-10, 10), th=st.floats(-4, 4),
       v=st.floats(-3, 3), w=st.floats(-3, 3), dt=st.sampled_from([0.001, 0.01, 0.1]))
def test_arc_step_matches_closed_form(x, y, th, v, w, dt):
    if abs(w) * dt < 1e-3:  # the closed form loses digits there; the arc uses a series
        w = 0.0
    got = arc_step(np.array([[x, y, th]]), np.array([v]), np.array([w]), dt)[0]
    np.testing.assert_allclose(got, closed_form_arc((x, y, th), v, w, dt), atol=1e-12, rtol=0)


def test_arc_step_many_steps_is_exact_circle():
    # 1000 steps on a circle of radius v/w return to the start after one period
    v, w = 1.0, 0.5
    T = 2 * np.pi / w
    n = 1000
    pose = np.zeros((1, 3))
    for _ in range(n):
        pose = arc_step(pose, np.array([v]), np.array([w]), T / n)
    np.testing.assert_allclose(pose[0, :2], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pose[0, 2], 2 * np.pi, atol=1e-12)


def test_small_turn_series_continuity():
    pose = np.array([[0.3, -0.2, 0.7]])
    for w in (1e-6, 9.9e-3, 1.01e-2):
        a = arc_step(pose, np.array([2.0]), np.array([w]), 0.01)[0]
        np.testing.assert_allclose(a, closed_form_arc(pose[0], 2.0, w, 0.01), atol=1e-13)


def test_rk4_constant_velocity_equals_arc():
    pose = np.array([[1.0, 2.0, 0.3]])
    V = np.array([[1.5, 0.8]])
    a = arc_step(pose, V[:, 0], V[:, 1], 0.01)
    b = rk4_step_linear_velocity(pose, V, V, 0.01)
    np.testing.assert_allclose(a, b, atol=1e-12)  # RK4 error O(dt^5) ≈ 1e-11 · small


def test_wheel_maps_are_inverse_and_standard():
    p = get_preset("ucla-pset")
    wheels = np.array([[4.75, 5.0], [-1.0, 2.0]])  # (left, right)
    V = wheels_to_body(wheels, p)
    np.testing.assert_allclose(V[0], [p.r * 9.75 / 2, p.r * 0.25 / (2 * p.l)])
    np.testing.assert_allclose(body_to_wheels(V, p), wheels, atol=1e-12)


def test_wheel_rate_limit():
    p = get_preset("ucla-pset")
    V = np.array([[10.0, 0.0], [0.1, 0.0]])
    lim = limit_wheel_rates(V, p)
    np.testing.assert_allclose(lim[0, 0], p.r * p.wheel_rate_max)
    np.testing.assert_allclose(lim[1], V[1])


def test_dynamics_difference_turns_and_inverse():
    p = get_preset("xu2020")
    tau = np.array([[2.0, 1.0]])
    acc = acceleration(tau, p)
    # v̇ = (τR + τL)/(m r), ω̇ = l (τR − τL)/(I r): the difference, not the seed's sum
    np.testing.assert_allclose(acc[0], [3.0 / 10.0, 1.0 * 1.0 / 0.1])
    back = torques_for_acceleration(acc[:, 0], acc[:, 1], p)
    np.testing.assert_allclose(back, tau, atol=1e-12)


def test_arc_jacobians_match_finite_differences():
    from diffdrive.models import arc_jacobians

    rng = np.random.default_rng(2)
    for w in (0.0, 1e-7, 0.3, -2.0):
        pose = rng.normal(size=(1, 3))
        v, dt, h = 0.7, 0.1, 1e-6
        F, G = arc_jacobians(pose, np.array([v]), np.array([w]), dt)
        for j in range(3):
            d = np.zeros((1, 3))
            d[0, j] = h
            fd = (arc_step(pose + d, np.array([v]), np.array([w]), dt)
                  - arc_step(pose - d, np.array([v]), np.array([w]), dt)) / (2 * h)
            np.testing.assert_allclose(F[0, :, j], fd[0], atol=1e-8)
        for j, (dv, dw) in enumerate(((h, 0.0), (0.0, h))):
            fd = (arc_step(pose, np.array([v + dv]), np.array([w + dw]), dt)
                  - arc_step(pose, np.array([v - dv]), np.array([w - dw]), dt)) / (2 * h)
            np.testing.assert_allclose(G[0, :, j], fd[0], atol=1e-8)
