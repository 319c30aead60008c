"""Analytic Jacobians of the robot's discrete kinematics (Euler step), batched.

Unicycle step, pose P = (x, y, θ), body velocities V = (v, ω):

    f(P, V, dt) = P + dt (v cos θ, v sin θ, ω)

    ∂f/∂P = [[1, 0, −dt v sin θ],        ∂f/∂V = [[dt cos θ, 0 ],
             [0, 1,  dt v cos θ],                 [dt sin θ, 0 ],
             [0, 0,  1         ]]                 [0,        dt]]

Wheel-rate robot, inputs φ̇ = (φ̇_L, φ̇_R) (left first), wheel radius r, half the wheel
separation l:

    v = r (φ̇_R + φ̇_L) / 2,  ω = r (φ̇_R − φ̇_L) / (2 l)

    ∂V/∂φ̇ = [[ r/2,      r/2     ],
              [−r/(2l),   r/(2l)  ]],   ∂f/∂φ̇ = ∂f/∂V · ∂V/∂φ̇.

Shapes: P (3,) or (N, 3); V, φ̇ (2,) or (N, 2); dt a scalar or (N,). Unbatched input gives
unbatched output.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "unicycle_jacobian_input",
    "unicycle_jacobian_state",
    "unicycle_step",
    "wheel_jacobian_input",
    "wheel_jacobian_state",
    "wheel_rate_jacobian",
    "wheel_step",
    "wheels_to_body",
]

Array = NDArray[np.float64]


def _prep(P: ArrayLike, V: ArrayLike, dt: ArrayLike) -> tuple[Array, Array, Array, bool]:
    Pa = np.asarray(P, dtype=np.float64)
    Va = np.asarray(V, dtype=np.float64)
    batched = Pa.ndim == 2 or Va.ndim == 2
    Pb = np.atleast_2d(Pa)
    Vb = np.atleast_2d(Va)
    N = max(Pb.shape[0], Vb.shape[0])
    Pb = np.broadcast_to(Pb, (N, 3))
    Vb = np.broadcast_to(Vb, (N, 2))
    dtb = np.broadcast_to(np.asarray(dt, dtype=np.float64), (N,))
    return Pb, Vb, dtb, batched


def _out(a: Array, batched: bool) -> Any:
    return a if batched else a[0]


def unicycle_step(P: ArrayLike, V: ArrayLike, dt: ArrayLike) -> Array:
    """Euler step of the unicycle: P (N, 3), V (N, 2), dt () or (N,) → (N, 3)."""
    Pb, Vb, dtb, batched = _prep(P, V, dt)
    th = Pb[:, 2]
    dv = dtb * Vb[:, 0]
    out = np.stack(
        [Pb[:, 0] + dv * np.cos(th), Pb[:, 1] + dv * np.sin(th), th + dtb * Vb[:, 1]], axis=-1
    )
    return _out(out, batched)  # type: ignore[no-any-return]


def unicycle_jacobian_state(P: ArrayLike, V: ArrayLike, dt: ArrayLike) -> Array:
    """∂f/∂P of :func:`unicycle_step`: P (N, 3), V (N, 2), dt () or (N,) → (N, 3, 3)."""
    Pb, Vb, dtb, batched = _prep(P, V, dt)
    N = Pb.shape[0]
    th = Pb[:, 2]
    dv = dtb * Vb[:, 0]
    J = np.zeros((N, 3, 3))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = 1.0
    J[:, 0, 2] = -dv * np.sin(th)
    J[:, 1, 2] = dv * np.cos(th)
    return _out(J, batched)  # type: ignore[no-any-return]


def unicycle_jacobian_input(P: ArrayLike, V: ArrayLike, dt: ArrayLike) -> Array:
    """∂f/∂V of :func:`unicycle_step`: P (N, 3), V (N, 2), dt () or (N,) → (N, 3, 2)."""
    Pb, Vb, dtb, batched = _prep(P, V, dt)
    N = Pb.shape[0]
    th = Pb[:, 2]
    G = np.zeros((N, 3, 2))
    G[:, 0, 0] = dtb * np.cos(th)
    G[:, 1, 0] = dtb * np.sin(th)
    G[:, 2, 1] = dtb
    return _out(G, batched)  # type: ignore[no-any-return]


def wheels_to_body(phi_dot: ArrayLike, r: float, l: float) -> Array:
    """V = (r(φ̇_R + φ̇_L)/2, r(φ̇_R − φ̇_L)/(2l)) for φ̇ = (φ̇_L, φ̇_R): (2,) or (N, 2)."""
    w = np.asarray(phi_dot, dtype=np.float64)
    left, right = w[..., 0], w[..., 1]
    return np.stack([0.5 * r * (right + left), 0.5 * r * (right - left) / l], axis=-1)


def wheel_rate_jacobian(r: float, l: float) -> Array:
    """∂V/∂φ̇ (2, 2), columns (φ̇_L, φ̇_R), of :func:`wheels_to_body` (constant)."""
    return np.array([[0.5 * r, 0.5 * r], [-0.5 * r / l, 0.5 * r / l]])


def wheel_step(P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike, r: float, l: float) -> Array:
    """Euler step driven by wheel rates: P (N, 3), φ̇ (N, 2) = (φ̇_L, φ̇_R) → (N, 3)."""
    return unicycle_step(P, wheels_to_body(phi_dot, r, l), dt)


def wheel_jacobian_state(
    P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike, r: float, l: float
) -> Array:
    """∂f/∂P of :func:`wheel_step` → (N, 3, 3)."""
    return unicycle_jacobian_state(P, wheels_to_body(phi_dot, r, l), dt)


def wheel_jacobian_input(
    P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike, r: float, l: float
) -> Array:
    """∂f/∂(φ̇_L, φ̇_R) of :func:`wheel_step` → (N, 3, 2)."""
    G = unicycle_jacobian_input(P, wheels_to_body(phi_dot, r, l), dt)
    return np.matmul(G, wheel_rate_jacobian(r, l))
