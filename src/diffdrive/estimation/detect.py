"""Fault detection on a filter's innovations, as compiled kernels on one member's numbers.

A consistent filter's innovation y = z − ẑ of a reading is N(0, S): each component's
normalised value r_a = y_a / √S_aa is a standard normal, white over the readings. A fault the
filter does not model (a stuck wheel, slip, a sensor's bias) shifts the mean of some r_a, and
Page's (1954) two-sided CUSUM on each component notices the shift:
g⁺ ← max(0, g⁺ + r − k), g⁻ ← max(0, g⁻ − r − k), an alarm when either exceeds h. The drift k
is half the shift (in σ) it is tuned for; h sets the in-control average run length (Siegmund's
approximation, ARL₀ ≈ (e^{2kb} − 2kb − 1)/(2k²) readings per one-sided statistic,
b = h + 1.166). r is clipped to ±c first, so that one outlier, however large, adds at most
c − k: an alarm then needs h / (c − k) readings in a row far out, which a fault gives and an
occasional outlier does not.

The component, not the whitened vector S^{-1/2} y: r_a keeps the physical meaning of its
component (v or ω of the encoders, a wheel's rate), which the classification of a wheel
sensor's alarm reads (:func:`wheel_fault`). The closed loop (:mod:`diffdrive.sim.loop`) runs
these per reading when ``estimation.detect`` is on (docs/step.md, "Fault detection").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from diffdrive._jit import kernel
from diffdrive.models.kernels import body_to_wheels
from diffdrive.sensors.kernels import ENCODERS, SENSOR_KINDS

Array = NDArray[np.float64]

#: what an alarm is taken for (Result.metrics["fault_class"] indexes this)
FAULT_CLASSES = ("none", "left wheel stuck", "right wheel stuck", "slip", "sensor bias",
                 "left wheel slip", "right wheel slip")
NO_FAULT, LEFT_STUCK, RIGHT_STUCK, SLIP, SENSOR_BIAS, LEFT_SLIP, RIGHT_SLIP = range(
    len(FAULT_CLASSES))
#: the detector's metrics whose values are codes: name → the label of each code
#: (metrics.json and runs.csv carry the label, summary.json the count of runs by label)
CATEGORIES: dict[str, tuple[str, ...]] = {"fault_class": FAULT_CLASSES,
                                          "fault_sensor": ("none", *SENSOR_KINDS)}
#: a wheel reads still when its measured rate is within this many σ of 0
STILL_SIGMAS = 3.0


@kernel
def cusum_step(g_up: float, g_down: float, y: float, s: float, drift: float,
               clip: float) -> tuple[float, float]:
    """One reading of Page's two-sided CUSUM on the normalised innovation r = y / s, clipped
    to ±clip: (max(0, g⁺ + r − k), max(0, g⁻ − r − k)) with k = ``drift``."""
    r = min(max(y / s, -clip), clip)
    up = g_up + r - drift
    down = g_down - r - drift
    return (up if up > 0.0 else 0.0), (down if down > 0.0 else 0.0)


@kernel
def wheel_fault(kind: int, z0: float, z1: float, y0: float, y1: float, R00: float,
                R11: float, l: float, r: float) -> tuple[int, float]:
    """The fault an alarm of a wheel sensor (encoders (v, ω) or wheel rates (φ̇_L, φ̇_R))
    points to, from its reading z, innovation y and assumed R (diagonal), and the variance q
    of a wheel's rate let free (:func:`free_wheel`).

    A wheel is stuck when it reads still (|φ̇| ≤ STILL_SIGMAS σ of its reading) while the
    filter predicted it turning (|φ̂̇| > STILL_SIGMAS σ) and the other wheel reads turning: a
    stuck wheel's rate is 0, whatever it was. Any other drift of a wheel sensor (both wheels
    still, or neither: an offset or scale of the reading) is a sensor bias. Slip cannot show
    here: the wheel sensors see the wheels, not the ground. q is the square of the largest
    rate the reading measured or the filter predicted: a stuck wheel moved by as much in one
    step, and comes back as far."""
    if kind == ENCODERS:
        mL, mR = body_to_wheels(z0, z1, l, r)
        pL, pR = body_to_wheels(z0 - y0, z1 - y1, l, r)
        varL = (R00 + l * l * R11) / (r * r)
        varR = varL
    else:
        mL, mR = z0, z1
        pL, pR = z0 - y0, z1 - y1
        varL, varR = R00, R11
    t2 = STILL_SIGMAS * STILL_SIGMAS
    still_L = mL * mL <= t2 * varL
    still_R = mR * mR <= t2 * varR
    turning_L = pL * pL > t2 * varL
    turning_R = pR * pR > t2 * varR
    q = max(max(mL * mL, mR * mR), max(pL * pL, pR * pR))
    if still_L and turning_L and not still_R:
        return LEFT_STUCK, q
    if still_R and turning_R and not still_L:
        return RIGHT_STUCK, q
    return SENSOR_BIAS, q


@kernel
def free_wheel(fault: int, q: float, l: float, r: float, PV: Array) -> None:
    """P_V += q g gᵀ, g = ∂(v, ω)/∂φ̇ of the stuck wheel's rate, (r/2, ∓r/(2l)) (left, right):
    the velocity filter's model of a stuck wheel, its rate a random walk of variance q per
    step, so that the update follows the wheel sensors whatever the wheel does (stops, or
    turns again) and V̂ keeps up."""
    g0 = 0.5 * r
    g1 = (-0.5 if fault == LEFT_STUCK else 0.5) * r / l
    PV[0, 0] += q * g0 * g0
    PV[0, 1] += q * g0 * g1
    PV[1, 0] += q * g0 * g1
    PV[1, 1] += q * g1 * g1


@kernel
def slipping_wheel(dw: float, v: float, om: float, l: float, r: float) -> int:
    """The wheel a gyro's alarm points to, from the ground's yaw rate less the wheels'
    (dw = gyro − ω̂, ω̂ the wheels', the KF on V's) and the wheels' V̂ = (v, ω): a wheel that
    slips moves the ground by less than its rate, so its side lags. With u_L, u_R the wheels'
    ground speeds and ω = (u_R − u_L)/(2l), the right wheel losing δ u_R gives dw = −δ u_R/(2l)
    (against u_R's sign), the left losing δ u_L gives dw = +δ u_L/(2l) (with u_L's), with
    0 < δ ≤ 1 (a wheel loses at most its whole speed). When both fit (the wheels turn
    opposite ways) the one needing the smaller δ; when neither (dw points to a wheel faster
    than its rate, or more than a wheel can lose: a gyro's offset on a robot at rest), SLIP:
    the ground moved, no wheel named."""
    uL = v - l * om
    uR = v + l * om
    # a wheel loses at most its whole speed: δ ≤ 1, |dw| ≤ |u|/(2l)
    right = dw * uR < 0.0 and 2.0 * l * abs(dw) <= abs(uR)
    left = dw * uL > 0.0 and 2.0 * l * abs(dw) <= abs(uL)
    if right and left:
        return RIGHT_SLIP if abs(uR) >= abs(uL) else LEFT_SLIP
    if right:
        return RIGHT_SLIP
    if left:
        return LEFT_SLIP
    return SLIP


@kernel
def slip_input(hold: int, dw: float, s2: float, l: float, u0: float, u1: float, PV: Array,
               PU: Array) -> tuple[float, float]:
    """The pose filter's input (v, ω) while a wheel slips (the velocity filter's model
    switched by the gyro's alarm): the ground's yaw rate ω̂ + dw from the gyro, and its speed
    from the other wheel, v = u_other ± l ω_ground, i.e. (v̂ + s l dw, ω̂ + dw) with s = +1 for
    the right wheel slipping, −1 for the left (the kinematics of :func:`slipping_wheel`).
    Its covariance into PU[:2, :2]: u = A V̂ + b z_g with A = [[1, −s l], [0, 0]],
    b = (s l, 1), so PU = A P_V Aᵀ + s2 b bᵀ (s2 the gyro's variance). Returns the input."""
    s = 1.0 if hold == RIGHT_SLIP else -1.0
    a = PV[0, 0] - 2.0 * s * l * PV[0, 1] + l * l * PV[1, 1]
    PU[0, 0] = a + l * l * s2
    PU[0, 1] = s * l * s2
    PU[1, 0] = s * l * s2
    PU[1, 1] = s2
    return u0 + s * l * dw, u1 + dw


@kernel
def stuck_shift(fault: int, q: float, l: float, r: float) -> tuple[float, float]:
    """The shift of V = (v, ω) a stuck wheel made: its rate √q times g = ∂(v, ω)/∂φ̇ of
    that wheel (:func:`free_wheel`)."""
    a = np.sqrt(q)
    return a * 0.5 * r, a * (-0.5 if fault == LEFT_STUCK else 0.5) * r / l


@kernel
def lag_covariance(dv: float, dw: float, th: float, P: Array) -> None:
    """P += e eᵀ, e = (dv cos θ, dv sin θ, dw): the pose error of a shift (dv, dω) of the
    velocity that the filter did not model for a time t (dv = shift_v t, dw = shift_ω t),
    at heading θ — what a fault did before its alarm, added to the pose's covariance when
    the model switches, so that the filter owns the error it made while it did not know."""
    e0 = dv * np.cos(th)
    e1 = dv * np.sin(th)
    e = (e0, e1, dw)
    for a in range(3):
        for b in range(3):
            P[a, b] += e[a] * e[b]
