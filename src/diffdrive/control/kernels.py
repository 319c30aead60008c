"""The control laws' equations, once, as scalar kernels (model.md §3–6; docs/step.md 3–8).

- Conventional backstepping: Kanayama, Kimura, Miyazaki and Noguchi, "A stable tracking control
  method for an autonomous mobile robot", ICRA 1990.
- Bioinspired backstepping: Xu, Yang and Gadsden, IEEE Access 8 (2020) 125899, eq. 50, where
  the term C1 e_D is replaced by the shunting neuron v_s (Grossberg's shunting model).

The batched functions of :mod:`diffdrive.control.backstepping` and
:mod:`diffdrive.control.torque` and the compiled loop call these.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive._jit import kernel
from diffdrive.angles import wrap
from diffdrive.components import KINEMATIC_SIGNATURE, TORQUE_SIGNATURE
from diffdrive.models.kernels import clip, torques_for_acceleration

Array = NDArray[np.float64]

# kinematic laws; USER: a user's law (diffdrive.components)
BIOINSPIRED, BACKSTEPPING, FEEDFORWARD, USER = 0, 1, 2, 3
LAWS = {"bioinspired": BIOINSPIRED, "backstepping": BACKSTEPPING, "feedforward": FEEDFORWARD}


class ControlParams(NamedTuple):
    """Gains and limits of the kinematic and torque laws."""

    law: int  # BIOINSPIRED | BACKSTEPPING | FEEDFORWARD | USER
    C1: float
    C2: float
    C3: float
    A: float
    B: float
    D: float
    C4: float
    C5: float
    v_max: float  # inf: no saturation
    omega_max: float
    torque: bool  # the torque law runs (dynamic mode)
    user_torque: bool  # a user's compiled torque law replaces the built-in one


@kernel
def tracking_error(x: float, y: float, th: float, x_d: float, y_d: float,
                   th_d: float) -> tuple[float, float, float, float, float]:
    """(e_x, e_y, e_D, e_L, e_θ): e_D = cos θ e_x + sin θ e_y, e_L = −sin θ e_x + cos θ e_y,
    e_θ = wrap(θ_d − θ) (model.md §3)."""
    c = math.cos(th)
    s = math.sin(th)
    ex = x_d - x
    ey = y_d - y
    return ex, ey, c * ex + s * ey, -s * ex + c * ey, wrap(th_d - th)


@kernel
def shunting_rate(v_s: float, e_D: float, A: float, B: float, D: float) -> float:
    """v̇_s = −A v_s + (B − v_s) f(e_D) − (D + v_s) g(e_D), f = max(e, 0), g = max(−e, 0)
    (model.md §4; the seed names both "f")."""
    f = e_D if e_D > 0.0 else 0.0
    g = -e_D if e_D < 0.0 else 0.0
    return -A * v_s + (B - v_s) * f - (D + v_s) * g


@kernel
def shunting_step(v_s: float, e_D: float, A: float, B: float, D: float, dt: float) -> float:
    """v_s over dt with e_D held, exactly: the ODE is then linear, v̇_s = −a v_s + (B f − D g)
    with a = A + f + g, so v_s(dt) = v_∞ + (v_s − v_∞) e^{−a dt}, v_∞ = (B f − D g)/a ∈ [−D, B]:
    a convex combination, so the shunting bound holds on every step."""
    f = e_D if e_D > 0.0 else 0.0
    g = -e_D if e_D < 0.0 else 0.0
    a = A + f + g
    v_inf = (B * f - D * g) / a
    return v_inf + (v_s - v_inf) * math.exp(-a * dt)


@kernel
def error_rates(e_D: float, e_L: float, e_th: float, v: float, w: float, v_d: float,
                w_d: float) -> tuple[float, float, float]:
    """ė_D = ω e_L − v + v_d cos e_θ, ė_L = −ω e_D + v_d sin e_θ, ė_θ = ω_d − ω (model.md §3)."""
    return w * e_L - v + v_d * math.cos(e_th), -w * e_D + v_d * math.sin(e_th), w_d - w


@kernel
def kinematic_law(law: int, e_D: float, e_L: float, e_th: float, v_s: float, v: float,
                  w: float, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float,
                  C1: float, C2: float, C3: float, A: float, B: float,
                  D: float) -> tuple[float, float, float, float]:
    """(v_r, ω_r, v̇_r, ω̇_r) of a kinematic law, the derivatives analytic (model.md §4–5).

    v_r = lin + v_d cos e_θ with lin = v_s (bioinspired) or C1 e_D (conventional), and
    ω_r = ω_d + C2 v_d e_L + C3 v_d sin e_θ. The derivatives use the error dynamics
    ė_D = ω e_L − v + v_d cos e_θ, ė_L = −ω e_D + v_d sin e_θ, ė_θ = ω_d − ω with the
    controller's (v, ω), and the neuron's own ODE: never a finite difference, which would
    amplify estimate noise by 1/Δt. ``feedforward`` returns the reference's own signals.
    """
    if law == FEEDFORWARD:
        return v_d, w_d, v_d_dot, w_d_dot
    c = math.cos(e_th)
    s = math.sin(e_th)
    dD, dL, dth = error_rates(e_D, e_L, e_th, v, w, v_d, w_d)
    if law == BIOINSPIRED:
        lin = v_s
        lin_dot = shunting_rate(v_s, e_D, A, B, D)
    else:
        lin = C1 * e_D
        lin_dot = C1 * dD
    v_r = lin + v_d * c
    w_r = w_d + C2 * v_d * e_L + C3 * v_d * s
    v_r_dot = lin_dot + v_d_dot * c - v_d * s * dth
    w_r_dot = w_d_dot + C2 * (v_d_dot * e_L + v_d * dL) + C3 * (v_d_dot * s + v_d * c * dth)
    return v_r, w_r, v_r_dot, w_r_dot


@kernel
def torque_law(v_r: float, w_r: float, v_r_dot: float, w_r_dot: float, v: float, w: float,
               C4: float, C5: float, m: float, I: float, l: float,
               r: float) -> tuple[float, float]:
    """(τ_R, τ_L) that make (v, ω) follow (v_r, ω_r): the torques of the accelerations
    v̇_r + C4 (v_r − v), ω̇_r + C5 (ω_r − ω) (model.md §5), unsaturated."""
    return torques_for_acceleration(v_r_dot + C4 * (v_r - v), w_r_dot + C5 * (w_r - w),
                                    m, I, l, r)


@kernel
def lyapunov_v1(e_D: float, e_L: float, e_th: float, v_s: float, C2: float,
                B: float) -> float:
    """V1 = e_D²/2 + e_L²/2 + (1 − cos e_θ)/C2 + v_s²/(2B) (model.md §6)."""
    return 0.5 * (e_D * e_D) + 0.5 * (e_L * e_L) + (1.0 - math.cos(e_th)) / C2 \
        + (v_s * v_s) / (2.0 * B)


@kernel
def lyapunov_v2(V1: float, e_v: float, e_w: float) -> float:
    """V2 = V1 + e_v²/2 + e_ω²/2, the torque layer added (model.md §6)."""
    return V1 + 0.5 * (e_v * e_v) + 0.5 * (e_w * e_w)


def _no_kinematic_law(t: float, e_D: float, e_L: float, e_th: float, v_d: float, w_d: float,
                      v_d_dot: float, w_d_dot: float, v: float, w: float, state: Array,
                      params: Array, dt: float) -> tuple[float, float, float, float]:
    return math.nan, math.nan, math.nan, math.nan


def _no_torque_law(t: float, v_r: float, w_r: float, v_r_dot: float, w_r_dot: float, v: float,
                   w: float, state: Array, params: Array, robot: Array,
                   dt: float) -> tuple[float, float]:
    return math.nan, math.nan


# The function pointers the loop is given when no user law is set: the loop then compiles once
# for the pointer's type, whichever law a run uses.
NO_KINEMATIC_LAW = numba.cfunc(KINEMATIC_SIGNATURE, cache=True)(_no_kinematic_law)
NO_TORQUE_LAW = numba.cfunc(TORQUE_SIGNATURE, cache=True)(_no_torque_law)


@kernel
def kinematic_command(c: ControlParams, kin: object, t: float, e_D: float, e_L: float,
                      e_th: float, v_s: float, v: float, w: float, v_d: float, w_d: float,
                      v_d_dot: float, w_d_dot: float, state: Array, params: Array,
                      dt: float) -> tuple[float, float, float, float]:
    """The kinematic level: a built-in law, or the user's compiled ``kin`` (which updates its
    ``state`` in place), then the saturation of (v_r, ω_r). Returns (v_r, ω_r, v̇_r, ω̇_r)."""
    if c.law == USER:
        v_r, w_r, v_rd, w_rd = kin(t, e_D, e_L, e_th, v_d, w_d, v_d_dot,  # type: ignore[operator]
                                   w_d_dot, v, w, state, params, dt)
    else:
        v_r, w_r, v_rd, w_rd = kinematic_law(c.law, e_D, e_L, e_th, v_s, v, w, v_d, w_d,
                                             v_d_dot, w_d_dot, c.C1, c.C2, c.C3, c.A, c.B, c.D)
    v_r, w_r = saturate_command(c, v_r, w_r)
    return v_r, w_r, v_rd, w_rd


@kernel
def saturate_command(c: ControlParams, v_r: float, w_r: float) -> tuple[float, float]:
    """(v_r, ω_r) clipped to ``controller.v_max`` / ``omega_max``."""
    return clip(v_r, c.v_max), clip(w_r, c.omega_max)


@kernel
def dynamic_command(c: ControlParams, tq: object, t: float, v_r: float, w_r: float,
                    v_rd: float, w_rd: float, v: float, w: float, state: Array, params: Array,
                    robot: Array, dt: float) -> tuple[float, float]:
    """The torque level: the built-in law or the user's compiled ``tq``, then the torque
    saturation. robot: (m, I, l, r, τ_max). Returns (τ_R, τ_L); 0 without the torque level."""
    if not c.torque:
        return 0.0, 0.0
    if c.user_torque:
        tR, tL = tq(t, v_r, w_r, v_rd, w_rd, v, w, state, params, robot,  # type: ignore[operator]
                    dt)
    else:
        tR, tL = torque_law(v_r, w_r, v_rd, w_rd, v, w, c.C4, c.C5, robot[0], robot[1],
                            robot[2], robot[3])
    return clip(tR, robot[4]), clip(tL, robot[4])
