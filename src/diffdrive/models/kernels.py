"""The plant's equations, once, as scalar kernels (model.md §1; docs/step.md step 7).

The batched functions of :mod:`diffdrive.models.kinematics` and
:mod:`diffdrive.models.dynamics` and the compiled loop call these.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from diffdrive._jit import kernel

# Below this |ω dt| the arc formulas switch to their Taylor series, exact to O((ω dt)^4), which
# avoids the 0/0 of sin(ω dt)/ω.
SMALL_TURN = 1e-4


@kernel
def body_to_wheels(v: float, w: float, l: float, r: float) -> tuple[float, float]:
    """(v, ω) → (φ̇_L, φ̇_R) = ((v − l ω)/r, (v + l ω)/r)."""
    return (v - l * w) / r, (v + l * w) / r


@kernel
def wheels_to_body(left: float, right: float, l: float, r: float) -> tuple[float, float]:
    """(φ̇_L, φ̇_R) → (v, ω) = (r (φ̇_R + φ̇_L)/2, r (φ̇_R − φ̇_L)/(2 l))."""
    return r * (right + left) / 2.0, r * (right - left) / (2.0 * l)


@kernel
def clip(x: float, lim: float) -> float:
    """x clipped to ±lim; an infinite limit is a no-op and NaN stays NaN."""
    if x > lim:
        return lim
    if x < -lim:
        return -lim
    return x


@kernel
def limit_wheel_rates(v: float, w: float, l: float, r: float,
                      rate_max: float) -> tuple[float, float]:
    """The body velocity whose wheel rates are those of (v, ω) clipped to ±rate_max."""
    if math.isinf(rate_max):
        return v, w
    left, right = body_to_wheels(v, w, l, r)
    return wheels_to_body(clip(left, rate_max), clip(right, rate_max), l, r)


@kernel
def acceleration(tau_R: float, tau_L: float, m: float, I: float, l: float,
                 r: float) -> tuple[float, float]:
    """M⁻¹B̄ τ: v̇ = (τ_R + τ_L)/(m r), ω̇ = l (τ_R − τ_L)/(I r) (Xu et al. 2020 eq. 14, the
    difference for ω̇ as corrected in model.md §1)."""
    return (tau_R + tau_L) / (m * r), l * (tau_R - tau_L) / (I * r)


@kernel
def torques_for_acceleration(a_v: float, a_w: float, m: float, I: float, l: float,
                             r: float) -> tuple[float, float]:
    """Inverse of :func:`acceleration`: τ_R, τ_L = (m r/2) a_v ± (I r/(2 l)) a_ω."""
    lin = 0.5 * m * r * a_v
    rot = I * r / (2.0 * l) * a_w
    return lin + rot, lin - rot


@kernel
def arc_step(x: float, y: float, th: float, v: float, w: float,
             dt: float) -> tuple[float, float, float]:
    """Exact unicycle motion over dt at constant (v, ω): the circular arc, written with the
    chord factor sin(h)/h (h = ω dt/2) so that ω → 0 is the straight line."""
    dth = w * dt
    half = 0.5 * dth
    if abs(dth) < SMALL_TURN:
        s = 1.0 - half * half / 6.0
    else:
        s = math.sin(half) / half
    dist = v * dt * s
    mid = th + half
    return x + dist * math.cos(mid), y + dist * math.sin(mid), th + dth


@kernel
def arc_jacobians(th: float, v: float, w: float, dt: float,
                  F: object, G: object) -> None:
    """∂(x', y', θ')/∂(x, y, θ) into F (3, 3) and ∂(x', y', θ')/∂(v, ω) into G (3, 2) of
    :func:`arc_step`, for an EKF. With h = ω dt/2, s(h) = sin h / h, d = v dt s, φ = θ + h."""
    h = 0.5 * w * dt
    if abs(2.0 * h) < SMALL_TURN:
        s = 1.0 - h * h / 6.0
        ds = -h / 3.0
    else:
        s = math.sin(h) / h
        ds = (h * math.cos(h) - math.sin(h)) / (h * h)
    d = v * dt * s
    phi = th + h
    c = math.cos(phi)
    sn = math.sin(phi)
    for i in range(3):
        for j in range(3):
            F[i, j] = 1.0 if i == j else 0.0  # type: ignore[index]
    F[0, 2] = -d * sn  # type: ignore[index]
    F[1, 2] = d * c  # type: ignore[index]
    dd_dw = v * dt * ds * 0.5 * dt
    G[0, 0] = dt * s * c  # type: ignore[index]
    G[1, 0] = dt * s * sn  # type: ignore[index]
    G[2, 0] = 0.0  # type: ignore[index]
    G[0, 1] = dd_dw * c - d * sn * 0.5 * dt  # type: ignore[index]
    G[1, 1] = dd_dw * sn + d * c * 0.5 * dt  # type: ignore[index]
    G[2, 1] = dt  # type: ignore[index]


@kernel
def rk4_linear_velocity(x: float, y: float, th: float, v0: float, w0: float, v1: float,
                        w1: float, dt: float) -> tuple[float, float, float]:
    """Classic RK4 over dt of the unicycle with (v, ω) linear from (v0, ω0) to (v1, ω1): the
    torque-level plant's integrator (acceleration held over the step). θ is exact."""
    vm = 0.5 * (v0 + v1)
    wm = 0.5 * (w0 + w1)
    hdt = 0.5 * dt
    # the stages' headings: θ advances by the integral of a linear ω
    th2 = th + hdt * w0
    th3 = th + hdt * wm
    th4 = th + dt * wm
    d6 = dt / 6.0
    xn = x + d6 * (v0 * math.cos(th) + 2.0 * (vm * math.cos(th2)) + 2.0 * (vm * math.cos(th3))
                   + v1 * math.cos(th4))
    yn = y + d6 * (v0 * math.sin(th) + 2.0 * (vm * math.sin(th2)) + 2.0 * (vm * math.sin(th3))
                   + v1 * math.sin(th4))
    thn = th + d6 * (w0 + 2.0 * wm + 2.0 * wm + w1)
    return xn, yn, thn


@kernel
def slip_body(v: float, w: float, f_left: float, f_right: float, l: float,
              r: float) -> tuple[float, float]:
    """The ground velocity when each wheel's ground speed is its rate × its factor."""
    left, right = body_to_wheels(v, w, l, r)
    return wheels_to_body(left * f_left, right * f_right, l, r)


class PlantParams(NamedTuple):
    """The model plant's constants (a robot preset with the scenario's overrides and noise)."""

    m: float
    I: float
    l: float
    r: float
    wheel_rate_max: float
    tau_max: float
    kinematic: bool  # wheel rates commanded directly (no torque level)
    exact: bool  # pose on the arc of the step's mean velocity, else RK4
    torque_std: float  # τ_d per wheel [N m] (dynamic)
    slip_std: float  # wheel slip fraction per wheel and step
    motor_std: float  # wheel-rate noise [rad/s] (kinematic)
    slip_on: bool  # slip_std > 0 or slip episodes configured


@kernel
def plant_step(x: float, y: float, th: float, v: float, w: float, v_r: float, w_r: float,
               tau_R: float, tau_L: float, eps: object, stuck_left: bool, stuck_right: bool,
               episode_left: float, episode_right: float,
               p: PlantParams, dt: float) -> tuple[float, float, float, float, float, float,
                                                   float, float, float]:
    """The model plant over one step with the command held (docs/step.md step 7).

    Args:
        x, y, th, v, w: the state at t_k.
        v_r, w_r: the kinematic command (used in kinematic mode); tau_R, tau_L: the torques
            (dynamic mode).
        eps: (≥ 6,) this step's standard normals: τ_d (2), slip (2), motor noise (2).
        stuck_left, stuck_right: wheels that do not turn over this step.
        episode_left, episode_right: the ground-speed factors of the active slip episodes.
    Returns:
        (x', y', θ', v', ω', v'_ground, ω'_ground, u_L, u_R): the new pose and velocity, the
        ground velocity at the end of the step (slip included), and the commanded wheel rates
        after the wheel-rate limit (kinematic mode, else 0).
    """
    e = eps
    uL = 0.0
    uR = 0.0
    if p.kinematic:
        uL, uR = body_to_wheels(v_r, w_r, p.l, p.r)
        uL = clip(uL, p.wheel_rate_max)
        uR = clip(uR, p.wheel_rate_max)
        left = uL + p.motor_std * e[4]  # type: ignore[index]
        right = uR + p.motor_std * e[5]  # type: ignore[index]
        vn, wn = wheels_to_body(left, right, p.l, p.r)
    else:
        a_v, a_w = acceleration(tau_R + p.torque_std * e[0],  # type: ignore[index]
                                tau_L + p.torque_std * e[1], p.m, p.I, p.l, p.r)  # type: ignore[index]
        vn, wn = limit_wheel_rates(v + dt * a_v, w + dt * a_w, p.l, p.r, p.wheel_rate_max)
    if stuck_left or stuck_right:  # a wheel that does not turn: the robot pivots about it
        left, right = body_to_wheels(vn, wn, p.l, p.r)
        vn, wn = wheels_to_body(0.0 if stuck_left else left, 0.0 if stuck_right else right,
                                p.l, p.r)
    if p.kinematic:
        va, wa = vn, wn
    else:
        va, wa = v, w
    if p.slip_on:  # each wheel's ground speed scaled by (1 + slip ε) × the episode's factor
        fl = (1.0 + p.slip_std * e[2]) * episode_left  # type: ignore[index]
        fr = (1.0 + p.slip_std * e[3]) * episode_right  # type: ignore[index]
        va, wa = slip_body(va, wa, fl, fr, p.l, p.r)
        vb, wb = slip_body(vn, wn, fl, fr, p.l, p.r)
    else:
        vb, wb = vn, wn
    if p.exact:
        xn, yn, thn = arc_step(x, y, th, 0.5 * (va + vb), 0.5 * (wa + wb), dt)
    else:
        xn, yn, thn = rk4_linear_velocity(x, y, th, va, wa, vb, wb, dt)
    return xn, yn, thn, vn, wn, vb, wb, uL, uR
