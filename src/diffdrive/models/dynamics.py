"""Torque-level dynamics M V̇ = B̄ τ + τ_d (model.md §1; Xu et al. 2020, eq. 14 corrected).

v̇ = (τ_R + τ_L)/(m r), ω̇ = l (τ_R − τ_L)/(I r). The seed prints a sum for ω̇; it has to be the
difference, or the robot could never turn.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]


def input_matrix(p: RobotParams) -> Array:
    """M⁻¹ B̄, mapping (τ_R, τ_L) to (v̇, ω̇). Shape (2, 2)."""
    return np.array(
        [[1.0 / (p.m * p.r), 1.0 / (p.m * p.r)], [p.l / (p.I * p.r), -p.l / (p.I * p.r)]]
    )


def acceleration(tau: Array, p: RobotParams) -> Array:
    """Body acceleration from wheel torques.

    Args:
        tau: (N, 2) as (τ_R, τ_L), disturbance included.
    Returns:
        (N, 2) (v̇, ω̇).
    """
    tr, tl = tau[..., 0], tau[..., 1]
    return np.stack([(tr + tl) / (p.m * p.r), p.l * (tr - tl) / (p.I * p.r)], axis=-1)


def torques_for_acceleration(a_v: Array, a_w: Array, p: RobotParams) -> Array:
    """Inverse of :func:`acceleration`: the torques that give (v̇, ω̇) = (a_v, a_w).

    τ_R = (m r/2) a_v + (I r/(2 l)) a_w, τ_L = (m r/2) a_v − (I r/(2 l)) a_w.

    Args:
        a_v, a_w: (N,).
    Returns:
        (N, 2) as (τ_R, τ_L).
    """
    lin = 0.5 * p.m * p.r * a_v
    rot = p.I * p.r / (2.0 * p.l) * a_w
    return np.stack([lin + rot, lin - rot], axis=-1)
