"""Tracking errors and the kinematic backstepping laws (model.md §3–4).

- Conventional backstepping: Kanayama, Kimura, Miyazaki and Noguchi, "A stable tracking control
  method for an autonomous mobile robot", ICRA 1990.
- Bioinspired backstepping: Xu, Yang and Gadsden, IEEE Access 8 (2020) 125899, eq. 50, where the
  linear-velocity term C1 e_D is replaced by the shunting neuron v_s (Grossberg's shunting model).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def wrap_angle(a: Array) -> Array:
    """Wrap angles to (−π, π]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


class TrackingError(NamedTuple):
    """Errors in the robot frame; each (N,)."""

    e_x: Array
    e_y: Array
    e_D: Array
    e_L: Array
    e_theta: Array


def tracking_error(pose: Array, x_d: Array | float, y_d: Array | float,
                   theta_d: Array | float) -> TrackingError:
    """e_D = cos θ e_x + sin θ e_y, e_L = −sin θ e_x + cos θ e_y, e_θ = wrap(θ_d − θ).

    Args:
        pose: (N, 3) pose used by the controller (true or estimated).
        x_d, y_d, theta_d: reference at this time, scalars or (N,).
    """
    th = pose[..., 2]
    c, s = np.cos(th), np.sin(th)
    e_x = x_d - pose[..., 0]
    e_y = y_d - pose[..., 1]
    return TrackingError(e_x, e_y, c * e_x + s * e_y, -s * e_x + c * e_y,
                         wrap_angle(theta_d - th))


def error_rates(err: TrackingError, v: Array, omega: Array, v_d: Array | float,
                omega_d: Array | float) -> tuple[Array, Array, Array]:
    """ė_D = ω e_L − v + v_d cos e_θ, ė_L = −ω e_D + v_d sin e_θ, ė_θ = ω_d − ω (model.md §3)."""
    return (
        omega * err.e_L - v + v_d * np.cos(err.e_theta),
        -omega * err.e_D + v_d * np.sin(err.e_theta),
        omega_d - omega,
    )


def shunting_rate(v_s: Array, e_D: Array, A: float, B: float, D: float) -> Array:
    """Shunting neuron: v̇_s = −A v_s + (B − v_s) f(e_D) − (D + v_s) g(e_D),
    with f(e) = max(e, 0) and g(e) = max(−e, 0) (model.md §4; the seed names both "f")."""
    f = np.maximum(e_D, 0.0)
    g = np.maximum(-e_D, 0.0)
    return -A * v_s + (B - v_s) * f - (D + v_s) * g


def shunting_step(v_s: Array, e_D: Array, A: float, B: float, D: float, dt: float) -> Array:
    """Advance v_s over dt exactly, with e_D held (zero-order hold).

    With e_D fixed the neuron is linear: v̇_s = −a v_s + (B f − D g), a = A + f + g, so
    v_s(dt) = v_∞ + (v_s − v_∞) e^{−a dt} with v_∞ = (B f − D g)/a ∈ [−D, B]. The new value is a
    convex combination of v_s and v_∞, so the shunting bound v_s ∈ [−D, B] holds on every step.
    """
    f = np.maximum(e_D, 0.0)
    g = np.maximum(-e_D, 0.0)
    a = A + f + g
    v_inf = (B * f - D * g) / a
    return v_inf + (v_s - v_inf) * np.exp(-a * dt)


class KinematicCommand(NamedTuple):
    """Velocity command and its analytic time derivative; each (N,)."""

    v_r: Array
    omega_r: Array
    v_r_dot: Array
    omega_r_dot: Array


def kinematic_command(kind: str, err: TrackingError, v_s: Array, v: Array, omega: Array,
                      ref_v: Array | float, ref_omega: Array | float, ref_v_dot: Array | float,
                      ref_omega_dot: Array | float, C1: float, C2: float, C3: float,
                      A: float, B: float, D: float) -> KinematicCommand:
    """Backstepping command (v_r, ω_r) and (v̇_r, ω̇_r) computed analytically.

    - conventional ("backstepping"): v_r = C1 e_D + v_d cos e_θ
    - "bioinspired": v_r = v_s + v_d cos e_θ
    - both: ω_r = ω_d + C2 v_d e_L + C3 v_d sin e_θ

    The derivatives use the error dynamics of model.md §3 with the measured (v, ω), the neuron's
    own ODE for v̇_s, and the reference's v̇_d, ω̇_d, never a finite difference (which would amplify
    estimate noise by 1/Δt; model.md §5).

    Args:
        kind: "backstepping" or "bioinspired".
        err: tracking errors (N,).
        v_s: (N,) neuron state (ignored for "backstepping").
        v, omega: (N,) velocity used by the controller (true or estimated).
    """
    e_D, e_L, e_th = err.e_D, err.e_L, err.e_theta
    c, s = np.cos(e_th), np.sin(e_th)
    dD, dL, dth = error_rates(err, v, omega, ref_v, ref_omega)
    if kind == "bioinspired":
        lin = v_s
        lin_dot = shunting_rate(v_s, e_D, A, B, D)
    else:
        lin = C1 * e_D
        lin_dot = C1 * dD
    v_r = lin + ref_v * c
    omega_r = ref_omega + C2 * ref_v * e_L + C3 * ref_v * s
    v_r_dot = lin_dot + ref_v_dot * c - ref_v * s * dth
    omega_r_dot = (ref_omega_dot + C2 * (ref_v_dot * e_L + ref_v * dL)
                   + C3 * (ref_v_dot * s + ref_v * c * dth))
    return KinematicCommand(np.asarray(v_r), np.asarray(omega_r), np.asarray(v_r_dot),
                            np.asarray(omega_r_dot))
