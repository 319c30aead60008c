"""Pure pursuit as a kinematic law, as a user's component.

Coulter, "Implementation of the pure pursuit path tracking algorithm", CMU-RI-TR-92-01, 1992:
steer on the arc through a goal point at the look-ahead distance L. Here the goal is the
reference point carried L ahead along its heading, in the robot's frame
g = (e_D + L cos e_θ, e_L + L sin e_θ); the arc's curvature is κ = 2 g_y / |g|², and

    v_r = v_d cos e_θ + k_v e_D,    ω_r = κ v_r,

the speed term closing the along-track gap that pure pursuit alone leaves. (v̇_r, ω̇_r) are
the reference's accelerations.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive import components

Array = NDArray[np.float64]

PARAMS = {"lookahead": 0.5, "k_v": 1.0}


def law(e_D: Any, e_L: Any, e_th: Any, v_d: Any, lookahead: Any, k_v: Any) -> tuple[Any, Any]:
    """(v_r, ω_r) of scalars or arrays (numpy ufuncs only)."""
    gx = e_D + lookahead * np.cos(e_th)
    gy = e_L + lookahead * np.sin(e_th)
    kappa = 2.0 * gy / np.maximum(gx * gx + gy * gy, 1e-12)
    v_r = v_d * np.cos(e_th) + k_v * e_D
    return v_r, kappa * v_r


_law = numba.njit(cache=True)(law)


def _compiled(t: float, e_D: float, e_L: float, e_th: float, v_d: float, w_d: float,
              v_d_dot: float, w_d_dot: float, v: float, w: float, state: Array, p: Array,
              dt: float) -> tuple[float, float, float, float]:
    v_r, w_r = _law(e_D, e_L, e_th, v_d, p[0], p[1])
    return v_r, w_r, v_d_dot, w_d_dot


def _python(t: float, e: Array, ref: Array, V: Array, state: Array, p: Array,
            dt: float) -> Array:
    v_r, w_r = law(e[:, 0], e[:, 1], e[:, 2], ref[:, 0], *p)
    return np.stack([v_r, w_r, ref[:, 2], ref[:, 3]], axis=1)


pure_pursuit = components.kinematic_law(params=PARAMS, name="pure_pursuit")(
    numba.njit(components.KINEMATIC_SIGNATURE, cache=True)(_compiled))
pure_pursuit_py = components.kinematic_law(params=PARAMS, name="pure_pursuit_py")(_python)
