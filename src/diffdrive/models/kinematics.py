"""Unicycle kinematics and the differential-drive wheel model (model.md §1), batched.

Each function is the scalar kernel of :mod:`diffdrive.models.kernels` broadcast over a
leading batch axis N (a numpy generalised ufunc), so these and the compiled loop run the same
code.
"""

from __future__ import annotations

import numpy as np
from numba import guvectorize
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry, flat_args
from diffdrive.models import kernels as k
from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]


@guvectorize(["void(f8[:], f8, f8, f8, f8[:])"], "(n),(),(),()->(n)", cache=True)
def _arc_step(pose, v, w, dt, out):  # type: ignore[no-untyped-def]
    out[0], out[1], out[2] = k.arc_step(pose[0], pose[1], pose[2], v, w, dt)


@guvectorize(["void(f8[:], f8[:], f8[:], f8, f8[:])"], "(n),(m),(m),()->(n)", cache=True)
def _rk4(pose, V0, V1, dt, out):  # type: ignore[no-untyped-def]
    out[0], out[1], out[2] = k.rk4_linear_velocity(pose[0], pose[1], pose[2], V0[0], V0[1],
                                                    V1[0], V1[1], dt)


@guvectorize(["void(f8[:], f8, f8, f8[:])"], "(m),(),()->(m)", cache=True)
def _to_wheels(V, l, r, out):  # type: ignore[no-untyped-def]
    out[0], out[1] = k.body_to_wheels(V[0], V[1], l, r)


@guvectorize(["void(f8[:], f8, f8, f8[:])"], "(m),(),()->(m)", cache=True)
def _to_body(phi, l, r, out):  # type: ignore[no-untyped-def]
    out[0], out[1] = k.wheels_to_body(phi[0], phi[1], l, r)


@guvectorize(["void(f8[:], f8, f8, f8, f8[:])"], "(m),(),(),()->(m)", cache=True)
def _limit(V, l, r, rate_max, out):  # type: ignore[no-untyped-def]
    out[0], out[1] = k.limit_wheel_rates(V[0], V[1], l, r, rate_max)


@entry
def _arc_jac(th: Array, v: Array, w: Array, dt: float, F: Array, G: Array) -> None:
    for i in range(th.shape[0]):
        k.arc_jacobians(th[i], v[i], w[i], dt, F[i], G[i])


@entry
def _clip_all(x: Array, limit: float, out: Array) -> None:
    for i in range(x.shape[0]):
        out[i] = k.clip(x[i], limit)


def clip(x: ArrayLike, limit: float) -> Array:
    """x clipped to ±limit, any shape (:func:`diffdrive.models.kernels.clip`: an infinite limit
    is a no-op, NaN stays NaN)."""
    a = np.asarray(x, dtype=np.float64)
    flat = np.ascontiguousarray(a).reshape(-1)
    out = np.empty_like(flat)
    _clip_all(flat, float(limit), out)
    return out.reshape(a.shape)


def _f(a: ArrayLike) -> Array:
    return np.asarray(a, dtype=np.float64)


def arc_step(pose: ArrayLike, v: ArrayLike, omega: ArrayLike, dt: float) -> Array:
    """Exact unicycle motion over dt for a constant (v, ω): a circular arc
    (:func:`diffdrive.models.kernels.arc_step`).

    Args:
        pose: (N, 3); v, omega: (N,).
    Returns:
        (N, 3) pose after dt (θ is not wrapped).
    """
    return np.asarray(_arc_step(_f(pose), _f(v), _f(omega), float(dt)))


def rk4_step_linear_velocity(pose: ArrayLike, V0: ArrayLike, V1: ArrayLike, dt: float) -> Array:
    """Classic RK4 over dt of the unicycle, with (v, ω) linear from V0 to V1: the plant
    integrator of the torque-level model (:func:`diffdrive.models.kernels.rk4_linear_velocity`).

    Args:
        pose: (N, 3); V0, V1: (N, 2) velocities at the start and the end of the step.
    Returns:
        (N, 3).
    """
    return np.asarray(_rk4(_f(pose), _f(V0), _f(V1), float(dt)))


def body_to_wheels(V: ArrayLike, p: RobotParams) -> Array:
    """(v, ω) → wheel rates (φ̇_L, φ̇_R): φ̇_R = (v + l ω)/r, φ̇_L = (v − l ω)/r; (N, 2)."""
    return np.asarray(_to_wheels(_f(V), p.l, p.r))


def wheels_to_body(phi_dot: ArrayLike, p: RobotParams) -> Array:
    """Wheel rates (φ̇_L, φ̇_R) → (v, ω): v = r (φ̇_R + φ̇_L)/2, ω = r (φ̇_R − φ̇_L)/(2 l)."""
    return np.asarray(_to_body(_f(phi_dot), p.l, p.r))


def limit_wheel_rates(V: ArrayLike, p: RobotParams) -> Array:
    """The achievable body velocity (N, 2): V's wheel rates clipped to ±wheel_rate_max."""
    return np.asarray(_limit(_f(V), p.l, p.r, p.wheel_rate_max))


def arc_jacobians(pose: ArrayLike, v: ArrayLike, omega: ArrayLike,
                  dt: float) -> tuple[Array, Array]:
    """Analytic Jacobians of :func:`arc_step`, for an EKF.

    Args:
        pose: (N, 3); v, omega: (N,).
    Returns:
        F = ∂(x', y', θ')/∂(x, y, θ), (N, 3, 3), and G = ∂(x', y', θ')/∂(v, ω), (N, 3, 2).
    """
    _, (th, vv, ww) = flat_args(_f(pose)[..., 2], v, omega)
    F = np.zeros((th.size, 3, 3))
    G = np.zeros((th.size, 3, 2))
    _arc_jac(th, vv, ww, float(dt), F, G)
    return F, G
