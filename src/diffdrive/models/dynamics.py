"""Torque-level dynamics M V̇ = B̄ τ + τ_d (model.md §1; Xu et al. 2020, eq. 14 corrected),
batched over the kernels of :mod:`diffdrive.models.kernels`.

v̇ = (τ_R + τ_L)/(m r), ω̇ = l (τ_R − τ_L)/(I r). The seed prints a sum for ω̇; it has to be the
difference, or the robot could never turn.
"""

from __future__ import annotations

import numpy as np
from numba import guvectorize
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry, flat_args
from diffdrive.models import kernels as k
from diffdrive.models.params import RobotParams

Array = NDArray[np.float64]


@guvectorize(["void(f8[:], f8, f8, f8, f8, f8[:])"], "(m),(),(),(),()->(m)", cache=True)
def _accel(tau, m, I, l, r, out):  # type: ignore[no-untyped-def]
    out[0], out[1] = k.acceleration(tau[0], tau[1], m, I, l, r)


@entry
def _torques(a_v: Array, a_w: Array, m: float, I: float, l: float, r: float,
             out: Array) -> None:
    for i in range(a_v.shape[0]):
        out[i, 0], out[i, 1] = k.torques_for_acceleration(a_v[i], a_w[i], m, I, l, r)


def input_matrix(p: RobotParams) -> Array:
    """M⁻¹ B̄, mapping (τ_R, τ_L) to (v̇, ω̇), (2, 2): the accelerations of unit torques."""
    return np.asarray(_accel(np.eye(2), p.m, p.I, p.l, p.r)).T


def acceleration(tau: ArrayLike, p: RobotParams) -> Array:
    """Body acceleration (N, 2) (v̇, ω̇) from wheel torques (N, 2) as (τ_R, τ_L)."""
    return np.asarray(_accel(np.asarray(tau, float), p.m, p.I, p.l, p.r))


def torques_for_acceleration(a_v: ArrayLike, a_w: ArrayLike, p: RobotParams) -> Array:
    """Inverse of :func:`acceleration`: the torques (N, 2) that give (v̇, ω̇) = (a_v, a_w).

    τ_R = (m r/2) a_v + (I r/(2 l)) a_w, τ_L = (m r/2) a_v − (I r/(2 l)) a_w.
    """
    shape, (av, aw) = flat_args(a_v, a_w)
    out = np.empty((av.size, 2))
    _torques(av, aw, p.m, p.I, p.l, p.r, out)
    return out.reshape(*shape, 2)
