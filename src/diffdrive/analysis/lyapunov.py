"""Lyapunov functions of the tracking loop (model.md §6).

V1 = ½ e_D² + ½ e_L² + (1 − cos e_θ)/C2 + v_s²/(2B). With perfect velocity tracking and B = D,
V̇1 = −(C3/C2) v_d sin² e_θ − (A + f(e_D) + g(e_D)) v_s²/B ≤ 0. For the conventional law v_s ≡ 0
and V1 is Kanayama's function. V2 = V1 + ½ e_v² + ½ e_ω² adds the torque layer. V1 is the
kernel :func:`diffdrive.control.kernels.lyapunov_v1`, which the loop logs every step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry
from diffdrive._jit import flat_args as _flat
from diffdrive.control.kernels import lyapunov_v1 as _v1
from diffdrive.control.kernels import lyapunov_v2 as _v2

Array = NDArray[np.float64]


@entry
def _v1_all(e_D: Array, e_L: Array, e_th: Array, v_s: Array, C2: float, B: float,
            out: Array) -> None:
    for i in range(e_D.shape[0]):
        out[i] = _v1(e_D[i], e_L[i], e_th[i], v_s[i], C2, B)


def lyapunov_v1(e_D: ArrayLike, e_L: ArrayLike, e_theta: ArrayLike, v_s: ArrayLike, C2: float,
                B: float) -> Array:
    """V1 per member, (N,)."""
    shape, a = _flat(e_D, e_L, e_theta, v_s)
    out = np.empty(a[0].size)
    _v1_all(a[0], a[1], a[2], a[3], C2, B, out)
    return out.reshape(shape)


@entry
def _v2_all(v1: Array, e_v: Array, e_w: Array, out: Array) -> None:
    for i in range(v1.shape[0]):
        out[i] = _v2(v1[i], e_v[i], e_w[i])


def lyapunov_v2(v1: ArrayLike, e_v: ArrayLike, e_omega: ArrayLike) -> Array:
    """V2 = V1 + ½ e_v² + ½ e_ω², (N,)."""
    shape, a = _flat(v1, e_v, e_omega)
    out = np.empty(a[0].size)
    _v2_all(a[0], a[1], a[2], out)
    return out.reshape(shape)
