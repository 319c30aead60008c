"""Unicycle kinematics and the differential-drive wheel model (model.md §1).

All functions act on arrays with a leading batch axis N.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]

# Below this |ω dt| the arc formulas switch to their Taylor series, which are exact to
# O((ω dt)^4) and avoid the 0/0 of sin(ω dt)/ω.
_SMALL_TURN = 1e-4


def unicycle_rates(pose: Array, v: Array, omega: Array) -> Array:
    """ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω.

    Args:
        pose: (N, 3) (x, y, θ).
        v, omega: (N,).
    Returns:
        (N, 3) pose derivative.
    """
    th = pose[..., 2]
    return np.stack([v * np.cos(th), v * np.sin(th), omega], axis=-1)


def arc_step(pose: Array, v: Array, omega: Array, dt: float) -> Array:
    """Exact unicycle motion over dt for a constant (v, ω): a circular arc.

    x' = x + v (sin(θ + ω dt) − sin θ)/ω, y' = y − v (cos(θ + ω dt) − cos θ)/ω, θ' = θ + ω dt,
    written with the sinc-like factors so that ω → 0 is the straight line.

    Args:
        pose: (N, 3); v, omega: (N,).
    Returns:
        (N, 3) pose after dt (θ is not wrapped).
    """
    th = pose[..., 2]
    dth = omega * dt
    half = 0.5 * dth
    small = np.abs(dth) < _SMALL_TURN
    safe = np.where(small, 1.0, half)
    # chord factor sin(h)/h, with its Taylor series near zero
    s = np.where(small, 1.0 - half * half / 6.0, np.sin(safe) / safe)
    dist = v * dt * s
    mid = th + half
    return np.stack(
        [pose[..., 0] + dist * np.cos(mid), pose[..., 1] + dist * np.sin(mid), th + dth], axis=-1
    )


def rk4_step_linear_velocity(pose: Array, V0: Array, V1: Array, dt: float) -> Array:
    """Classic RK4 over dt of the unicycle, with (v, ω) varying linearly from V0 to V1.

    This is the plant integrator for the torque-level model, where the acceleration is held
    constant over a step (zero-order hold of τ). θ is integrated exactly (it is quadratic in t).

    Args:
        pose: (N, 3); V0, V1: (N, 2) velocities at the start and the end of the step.
    Returns:
        (N, 3).
    """
    Vm = 0.5 * (V0 + V1)
    k1 = unicycle_rates(pose, V0[..., 0], V0[..., 1])
    k2 = unicycle_rates(pose + 0.5 * dt * k1, Vm[..., 0], Vm[..., 1])
    k3 = unicycle_rates(pose + 0.5 * dt * k2, Vm[..., 0], Vm[..., 1])
    k4 = unicycle_rates(pose + dt * k3, V1[..., 0], V1[..., 1])
    return pose + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def body_to_wheels(V: Array, p: RobotParams) -> Array:
    """(v, ω) → wheel rates (φ̇_L, φ̇_R): φ̇_R = (v + l ω)/r, φ̇_L = (v − l ω)/r.

    Args:
        V: (N, 2).
    Returns:
        (N, 2) as (left, right).
    """
    v, w = V[..., 0], V[..., 1]
    return np.stack([(v - p.l * w) / p.r, (v + p.l * w) / p.r], axis=-1)


def wheels_to_body(phi_dot: Array, p: RobotParams) -> Array:
    """Wheel rates (φ̇_L, φ̇_R) → (v, ω): v = r (φ̇_R + φ̇_L)/2, ω = r (φ̇_R − φ̇_L)/(2 l).

    Args:
        phi_dot: (N, 2) as (left, right).
    Returns:
        (N, 2).
    """
    left, right = phi_dot[..., 0], phi_dot[..., 1]
    return np.stack([p.r * (right + left) / 2.0, p.r * (right - left) / (2.0 * p.l)], axis=-1)


def limit_wheel_rates(V: Array, p: RobotParams) -> Array:
    """Clip the wheel rates that realise V to ±wheel_rate_max and map back to (v, ω).

    Args:
        V: (N, 2).
    Returns:
        (N, 2) achievable body velocity.
    """
    if not np.isfinite(p.wheel_rate_max):
        return V
    wheels = np.clip(body_to_wheels(V, p), -p.wheel_rate_max, p.wheel_rate_max)
    return wheels_to_body(wheels, p)


def arc_jacobians(pose: Array, v: Array, omega: Array, dt: float) -> tuple[Array, Array]:
    """Analytic Jacobians of :func:`arc_step`, for an EKF.

    With h = ω dt/2, s(h) = sin h / h, d = v dt s(h) and φ = θ + h, the step is
    x' = x + d cos φ, y' = y + d sin φ, θ' = θ + 2h.

    Args:
        pose: (N, 3); v, omega: (N,).
    Returns:
        F = ∂(x', y', θ')/∂(x, y, θ), (N, 3, 3), and G = ∂(x', y', θ')/∂(v, ω), (N, 3, 2).
    """
    n = pose.shape[0]
    h = 0.5 * omega * dt
    small = np.abs(2.0 * h) < _SMALL_TURN
    safe = np.where(small, 1.0, h)
    s = np.where(small, 1.0 - h * h / 6.0, np.sin(safe) / safe)
    ds = np.where(small, -h / 3.0, (safe * np.cos(safe) - np.sin(safe)) / safe**2)
    d = v * dt * s
    phi = pose[:, 2] + h
    c, sn = np.cos(phi), np.sin(phi)
    F = np.tile(np.eye(3), (n, 1, 1))
    F[:, 0, 2] = -d * sn
    F[:, 1, 2] = d * c
    dd_dw = v * dt * ds * 0.5 * dt
    G = np.zeros((n, 3, 2))
    G[:, 0, 0] = dt * s * c
    G[:, 1, 0] = dt * s * sn
    G[:, 0, 1] = dd_dw * c - d * sn * 0.5 * dt
    G[:, 1, 1] = dd_dw * sn + d * c * 0.5 * dt
    G[:, 2, 1] = dt
    return F, G
