"""Torque controller (model.md §5; Xu et al. 2020, the dynamic layer of the scheme).

τ_R = (m r/2)(v̇_r + C4 e_v) + (I r/(2 l))(ω̇_r + C5 e_ω)
τ_L = (m r/2)(v̇_r + C4 e_v) − (I r/(2 l))(ω̇_r + C5 e_ω)

On the nominal model M V̇ = B̄ τ this gives ė_v = −C4 e_v and ė_ω = −C5 e_ω.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from diffdrive.models.dynamics import torques_for_acceleration
from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]


def torque_law(v_r: Array, omega_r: Array, v_r_dot: Array, omega_r_dot: Array, v: Array,
               omega: Array, C4: float, C5: float, p: RobotParams) -> Array:
    """Wheel torques that make (v, ω) follow (v_r, ω_r).

    Args:
        v_r, omega_r, v_r_dot, omega_r_dot: (N,) kinematic command and its derivative.
        v, omega: (N,) velocity feedback (true or the Kalman filter's estimate).
    Returns:
        (N, 2) as (τ_R, τ_L), unsaturated.
    """
    return torques_for_acceleration(v_r_dot + C4 * (v_r - v), omega_r_dot + C5 * (omega_r - omega),
                                    p)


def saturate(x: Array, limit: float) -> Array:
    """Clip to ±limit; an infinite limit is a no-op."""
    if not np.isfinite(limit):
        return x
    return np.clip(x, -limit, limit)
