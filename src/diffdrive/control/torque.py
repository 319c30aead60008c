"""Torque controller (model.md §5; Xu et al. 2020, the dynamic layer of the scheme), batched
over :func:`diffdrive.control.kernels.torque_law`.

τ_R = (m r/2)(v̇_r + C4 e_v) + (I r/(2 l))(ω̇_r + C5 e_ω)
τ_L = (m r/2)(v̇_r + C4 e_v) − (I r/(2 l))(ω̇_r + C5 e_ω)

On the nominal model M V̇ = B̄ τ this gives ė_v = −C4 e_v and ė_ω = −C5 e_ω.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry
from diffdrive._jit import flat_args as _flat
from diffdrive.control import kernels as k
from diffdrive.models.kinematics import clip
from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]


@entry
def _torque(v_r: Array, w_r: Array, vrd: Array, wrd: Array, v: Array, w: Array, C4: float,
            C5: float, m: float, I: float, l: float, r: float, out: Array) -> None:
    for i in range(v_r.shape[0]):
        out[i, 0], out[i, 1] = k.torque_law(v_r[i], w_r[i], vrd[i], wrd[i], v[i], w[i], C4, C5,
                                            m, I, l, r)


def torque_law(v_r: ArrayLike, omega_r: ArrayLike, v_r_dot: ArrayLike, omega_r_dot: ArrayLike,
               v: ArrayLike, omega: ArrayLike, C4: float, C5: float, p: RobotParams) -> Array:
    """Wheel torques that make (v, ω) follow (v_r, ω_r).

    Args:
        v_r, omega_r, v_r_dot, omega_r_dot: (N,) kinematic command and its derivative.
        v, omega: (N,) velocity feedback (true or the Kalman filter's estimate).
    Returns:
        (N, 2) as (τ_R, τ_L), unsaturated.
    """
    shape, a = _flat(v_r, omega_r, v_r_dot, omega_r_dot, v, omega)
    out = np.empty((a[0].size, 2))
    _torque(a[0], a[1], a[2], a[3], a[4], a[5], C4, C5, p.m, p.I, p.l, p.r, out)
    return out.reshape(*shape, 2)


def saturate(x: ArrayLike, limit: float) -> Array:
    """Clip to ±limit; an infinite limit is a no-op (:func:`diffdrive.models.kinematics.clip`)."""
    return clip(x, limit)
