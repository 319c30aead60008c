"""Analytic Jacobians of the robot's discrete kinematics (Euler step), batched.

Unicycle step, pose P = (x, y, θ), body velocities V = (v, ω):

    f(P, V, dt) = P + dt (v cos θ, v sin θ, ω)

    ∂f/∂P = [[1, 0, −dt v sin θ],        ∂f/∂V = [[dt cos θ, 0 ],
             [0, 1,  dt v cos θ],                 [dt sin θ, 0 ],
             [0, 0,  1         ]]                 [0,        dt]]

The step is the loop's own process model (:func:`diffdrive.estimation.loop.motion`,
EULER_VELOCITY) broadcast over the batch, so the offline filters and the loop move a pose alike.

Wheel-rate robot, inputs φ̇ = (φ̇_L, φ̇_R) (left first), wheel radius r, half the wheel
separation l (a :class:`~diffdrive.models.RobotParams`), through
:func:`diffdrive.models.wheels_to_body`:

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

from diffdrive._jit import entry
from diffdrive.estimation.loop import EULER_VELOCITY, motion
from diffdrive.models.kinematics import wheels_to_body
from diffdrive.models.params import RobotParams

__all__ = [
    "unicycle_jacobian_input",
    "unicycle_jacobian_state",
    "unicycle_step",
    "wheel_jacobian_input",
    "wheel_jacobian_state",
    "wheel_rate_jacobian",
    "wheel_step",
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


@entry
def _euler_all(P: Array, V: Array, dt: Array, out: Array) -> None:
    for i in range(P.shape[0]):  # no process noise (nw = 0); l and r are not read by Euler
        motion(EULER_VELOCITY, P, i, 0, V[i, 0], V[i, 1], 1.0, 1.0, dt[i], out, i)


def unicycle_step(P: ArrayLike, V: ArrayLike, dt: ArrayLike) -> Array:
    """Euler step of the unicycle: P (N, 3), V (N, 2), dt () or (N,) → (N, 3)."""
    Pb, Vb, dtb, batched = _prep(P, V, dt)
    out = np.empty((Pb.shape[0], 3))
    # writable C copies: the kernel's signature takes float64[:, ::1], not _prep's read-only
    # broadcast views
    _euler_all(np.array(Pb, order="C"), np.array(Vb, order="C"), np.array(dtb), out)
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


def wheel_rate_jacobian(p: RobotParams) -> Array:
    """∂V/∂φ̇ (2, 2), columns (φ̇_L, φ̇_R), of :func:`diffdrive.models.wheels_to_body`
    (constant)."""
    r, l = p.r, p.l
    return np.array([[0.5 * r, 0.5 * r], [-0.5 * r / l, 0.5 * r / l]])


def wheel_step(P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike, p: RobotParams) -> Array:
    """Euler step driven by wheel rates: P (N, 3), φ̇ (N, 2) = (φ̇_L, φ̇_R) → (N, 3)."""
    return unicycle_step(P, wheels_to_body(phi_dot, p), dt)


def wheel_jacobian_state(P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike,
                         p: RobotParams) -> Array:
    """∂f/∂P of :func:`wheel_step` → (N, 3, 3)."""
    return unicycle_jacobian_state(P, wheels_to_body(phi_dot, p), dt)


def wheel_jacobian_input(P: ArrayLike, phi_dot: ArrayLike, dt: ArrayLike,
                         p: RobotParams) -> Array:
    """∂f/∂(φ̇_L, φ̇_R) of :func:`wheel_step` → (N, 3, 2)."""
    G = unicycle_jacobian_input(P, wheels_to_body(phi_dot, p), dt)
    return np.matmul(G, wheel_rate_jacobian(p))
