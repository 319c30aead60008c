"""Tracking errors and the kinematic backstepping laws (model.md §3–4), batched.

- Conventional backstepping: Kanayama, Kimura, Miyazaki and Noguchi, "A stable tracking control
  method for an autonomous mobile robot", ICRA 1990.
- Bioinspired backstepping: Xu, Yang and Gadsden, IEEE Access 8 (2020) 125899, eq. 50, where the
  linear-velocity term C1 e_D is replaced by the shunting neuron v_s (Grossberg's shunting model).

Each function broadcasts the scalar kernel of :mod:`diffdrive.control.kernels` over the batch
axis, so these and the compiled loop run the same code.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry
from diffdrive._jit import flat_args as _flat
from diffdrive.angles import wrap_angle
from diffdrive.control import kernels as k

Array = NDArray[np.float64]

__all__ = ["KinematicCommand", "TrackingError", "error_rates", "kinematic_command",
           "shunting_rate", "shunting_step", "tracking_error", "wrap_angle"]


class TrackingError(NamedTuple):
    """Errors in the robot frame; each (N,)."""

    e_x: Array
    e_y: Array
    e_D: Array
    e_L: Array
    e_theta: Array


@entry
def _tracking_error(x: Array, y: Array, th: Array, xd: Array, yd: Array, thd: Array,
                    out: Array) -> None:
    for i in range(x.shape[0]):
        r = k.tracking_error(x[i], y[i], th[i], xd[i], yd[i], thd[i])
        for j in range(5):
            out[j, i] = r[j]


def tracking_error(pose: ArrayLike, x_d: ArrayLike, y_d: ArrayLike,
                   theta_d: ArrayLike) -> TrackingError:
    """e_D = cos θ e_x + sin θ e_y, e_L = −sin θ e_x + cos θ e_y, e_θ = wrap(θ_d − θ).

    Args:
        pose: (N, 3) pose used by the controller (true or estimated).
        x_d, y_d, theta_d: reference at this time, scalars or (N,).
    """
    p = np.asarray(pose, dtype=np.float64)
    shape, a = _flat(p[..., 0], p[..., 1], p[..., 2], x_d, y_d, theta_d)
    out = np.empty((5, a[0].size))
    _tracking_error(a[0], a[1], a[2], a[3], a[4], a[5], out)
    return TrackingError(*(o.reshape(shape) for o in out))


@entry
def _error_rates(e_D: Array, e_L: Array, e_th: Array, v: Array, w: Array, v_d: Array,
                 w_d: Array, out: Array) -> None:
    for i in range(e_D.shape[0]):
        out[0, i], out[1, i], out[2, i] = k.error_rates(e_D[i], e_L[i], e_th[i], v[i], w[i],
                                                        v_d[i], w_d[i])


def error_rates(err: TrackingError, v: ArrayLike, omega: ArrayLike, v_d: ArrayLike,
                omega_d: ArrayLike) -> tuple[Array, Array, Array]:
    """ė_D = ω e_L − v + v_d cos e_θ, ė_L = −ω e_D + v_d sin e_θ, ė_θ = ω_d − ω (model.md §3)."""
    shape, a = _flat(err.e_D, err.e_L, err.e_theta, v, omega, v_d, omega_d)
    out = np.empty((3, a[0].size))
    _error_rates(a[0], a[1], a[2], a[3], a[4], a[5], a[6], out)
    return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)


@entry
def _shunting(v_s: Array, e_D: Array, A: float, B: float, D: float, dt: float,
              out: Array) -> None:
    for i in range(v_s.shape[0]):
        out[i] = k.shunting_rate(v_s[i], e_D[i], A, B, D) if dt == 0.0 else \
            k.shunting_step(v_s[i], e_D[i], A, B, D, dt)


def shunting_rate(v_s: ArrayLike, e_D: ArrayLike, A: float, B: float, D: float) -> Array:
    """Shunting neuron: v̇_s = −A v_s + (B − v_s) f(e_D) − (D + v_s) g(e_D) (model.md §4)."""
    shape, a = _flat(v_s, e_D)
    out = np.empty(a[0].size)
    _shunting(a[0], a[1], A, B, D, 0.0, out)
    return out.reshape(shape)


def shunting_step(v_s: ArrayLike, e_D: ArrayLike, A: float, B: float, D: float,
                  dt: float) -> Array:
    """v_s over dt with e_D held, solved exactly (:func:`diffdrive.control.kernels.shunting_step`):
    the shunting bound v_s ∈ [−D, B] holds on every step."""
    if not dt > 0.0:
        raise ValueError(f"dt must be positive, got {dt}")
    shape, a = _flat(v_s, e_D)
    out = np.empty(a[0].size)
    _shunting(a[0], a[1], A, B, D, float(dt), out)
    return out.reshape(shape)


class KinematicCommand(NamedTuple):
    """Velocity command and its analytic time derivative; each (N,)."""

    v_r: Array
    omega_r: Array
    v_r_dot: Array
    omega_r_dot: Array


@entry
def _kinematic(law: int, e_D: Array, e_L: Array, e_th: Array, v_s: Array, v: Array, w: Array,
               v_d: Array, w_d: Array, vdd: Array, wdd: Array, C1: float, C2: float,
               C3: float, A: float, B: float, D: float, out: Array) -> None:
    for i in range(e_D.shape[0]):
        r = k.kinematic_law(law, e_D[i], e_L[i], e_th[i], v_s[i], v[i], w[i], v_d[i], w_d[i],
                            vdd[i], wdd[i], C1, C2, C3, A, B, D)
        for j in range(4):
            out[j, i] = r[j]


def kinematic_command(kind: str, err: TrackingError, v_s: ArrayLike, v: ArrayLike,
                      omega: ArrayLike, ref_v: ArrayLike, ref_omega: ArrayLike,
                      ref_v_dot: ArrayLike, ref_omega_dot: ArrayLike, C1: float, C2: float,
                      C3: float, A: float, B: float, D: float) -> KinematicCommand:
    """Backstepping command (v_r, ω_r) and (v̇_r, ω̇_r) computed analytically
    (:func:`diffdrive.control.kernels.kinematic_law`).

    Args:
        kind: "backstepping", "bioinspired" or "feedforward".
        err: tracking errors (N,).
        v_s: (N,) neuron state (ignored unless "bioinspired").
        v, omega: (N,) velocity used by the controller (true or estimated).
    """
    if kind not in k.LAWS:
        raise ValueError(f"unknown kinematic law {kind!r}; expected one of {sorted(k.LAWS)}")
    shape, a = _flat(err.e_D, err.e_L, err.e_theta, v_s, v, omega, ref_v, ref_omega,
                     ref_v_dot, ref_omega_dot)
    out = np.empty((4, a[0].size))
    _kinematic(k.LAWS[kind], a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], C1, C2,
               C3, A, B, D, out)
    return KinematicCommand(*(o.reshape(shape) for o in out))
