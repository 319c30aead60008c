"""Lyapunov functions of the tracking loop (model.md §6).

V1 = ½ e_D² + ½ e_L² + (1 − cos e_θ)/C2 + v_s²/(2B). With perfect velocity tracking and B = D,
V̇1 = −(C3/C2) v_d sin² e_θ − (A + f(e_D) + g(e_D)) v_s²/B ≤ 0. For the conventional law v_s ≡ 0
and V1 is Kanayama's function. V2 = V1 + ½ e_v² + ½ e_ω² adds the torque layer.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def lyapunov_v1(e_D: Array, e_L: Array, e_theta: Array, v_s: Array, C2: float,
                B: float) -> Array:
    """V1 per member, (N,)."""
    return 0.5 * e_D**2 + 0.5 * e_L**2 + (1.0 - np.cos(e_theta)) / C2 + v_s**2 / (2.0 * B)


def lyapunov_v2(v1: Array, e_v: Array, e_omega: Array) -> Array:
    """V2 = V1 + ½ e_v² + ½ e_ω², (N,)."""
    return v1 + 0.5 * e_v**2 + 0.5 * e_omega**2
