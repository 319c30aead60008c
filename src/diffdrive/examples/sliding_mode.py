"""A sliding-mode tracking law on (e_D, e_L, e_θ), as a user's component.

Sliding surfaces after Yang and Kim, "Sliding mode control for trajectory tracking of
nonholonomic wheeled mobile robots", IEEE Trans. Robotics and Automation 15(3), 1999:
s₁ = e_D and s₂ = e_θ + arctan(k₀ v_d e_L), each driven by the reaching law
ṡ = −Q s − P sat(s/φ) (a boundary layer φ instead of sign, against chattering). With the error
dynamics ė_D = ω e_L − v + v_d cos e_θ, ė_L = −ω e_D + v_d sin e_θ, ė_θ = ω_d − ω:

    ω_r = (ω_d + a v_d sin e_θ + b v̇_d + Q₂ s₂ + P₂ sat(s₂/φ)) / (1 + a e_D),
    v_r = ω_r e_L + v_d cos e_θ + Q₁ s₁ + P₁ sat(s₁/φ),

with a = ∂s₂/∂e_L = k₀ v_d / (1 + (k₀ v_d e_L)²) and b = ∂s₂/∂v_d = k₀ e_L / (1 + (k₀ v_d e_L)²).
The denominator is kept at least 0.1 away from zero. The torque level is given the
reference's accelerations (v̇_d, ω̇_d) as (v̇_r, ω̇_r).

Use it from a scenario::

    [controller]
    kinematic = "diffdrive.examples.sliding_mode:sliding_mode"   # compiled
    # kinematic = "diffdrive.examples.sliding_mode:sliding_mode_py"   # plain Python
    [controller.params]
    Q1 = 2.0
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive import components

Array = NDArray[np.float64]

PARAMS = {"Q1": 2.0, "Q2": 4.0, "P1": 0.05, "P2": 0.2, "k0": 4.0, "phi": 0.05}


def law(e_D: Any, e_L: Any, e_th: Any, v_d: Any, w_d: Any, v_d_dot: Any, Q1: Any, Q2: Any,
        P1: Any, P2: Any, k0: Any, phi: Any) -> tuple[Any, Any]:
    """(v_r, ω_r) of scalars or arrays (numpy ufuncs only, so numba compiles it too)."""
    q = k0 * v_d * e_L
    den = 1.0 + q * q
    a = k0 * v_d / den
    b = k0 * e_L / den
    s1 = e_D
    s2 = e_th + np.arctan(q)
    sat1 = np.minimum(np.maximum(s1 / phi, -1.0), 1.0)
    sat2 = np.minimum(np.maximum(s2 / phi, -1.0), 1.0)
    d = 1.0 + a * e_D
    d = np.copysign(np.maximum(np.abs(d), 0.1), d)
    w_r = (w_d + a * v_d * np.sin(e_th) + b * v_d_dot + Q2 * s2 + P2 * sat2) / d
    v_r = w_r * e_L + v_d * np.cos(e_th) + Q1 * s1 + P1 * sat1
    return v_r, w_r


_law = numba.njit(cache=True)(law)


def _compiled(t: float, e_D: float, e_L: float, e_th: float, v_d: float, w_d: float,
              v_d_dot: float, w_d_dot: float, v: float, w: float, state: Array, p: Array,
              dt: float) -> tuple[float, float, float, float]:
    v_r, w_r = _law(e_D, e_L, e_th, v_d, w_d, v_d_dot, p[0], p[1], p[2], p[3], p[4], p[5])
    return v_r, w_r, v_d_dot, w_d_dot


def _python(t: float, e: Array, ref: Array, V: Array, state: Array, p: Array,
            dt: float) -> Array:
    v_r, w_r = law(e[:, 0], e[:, 1], e[:, 2], ref[:, 0], ref[:, 1], ref[:, 2], *p)
    return np.stack([v_r, w_r, ref[:, 2], ref[:, 3]], axis=1)


# the compiled form: a numba function of the documented scalar signature
sliding_mode = components.kinematic_law(params=PARAMS, name="sliding_mode")(
    numba.njit(components.KINEMATIC_SIGNATURE, cache=True)(_compiled))
# the plain-Python form on (N, …) arrays
sliding_mode_py = components.kinematic_law(params=PARAMS, name="sliding_mode_py")(_python)
