"""The fault detector's kernels (estimation/detect.py) against closed forms and a numpy CUSUM
written here."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation.detect import (
    LEFT_SLIP,
    LEFT_STUCK,
    RIGHT_SLIP,
    RIGHT_STUCK,
    SENSOR_BIAS,
    SLIP,
    cusum_step,
    free_wheel,
    lag_covariance,
    slip_input,
    slipping_wheel,
    stuck_shift,
    wheel_fault,
)
from diffdrive.sensors.kernels import ENCODERS, WHEEL_RATES

K, C = 0.5, 5.0


def numpy_cusum(r: np.ndarray, k: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Page's two-sided CUSUM of r (n,) with increments clipped to ±c: g⁺, g⁻ after each."""
    up, down = np.zeros(r.size), np.zeros(r.size)
    gu = gd = 0.0
    for n, x in enumerate(np.clip(r, -c, c)):
        gu = max(0.0, gu + x - k)
        gd = max(0.0, gd - x - k)
        up[n], down[n] = gu, gd
    return up, down


def run_kernel(y: np.ndarray, s: float, k: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    up, down = np.zeros(y.size), np.zeros(y.size)
    gu = gd = 0.0
    for n, v in enumerate(y):
        gu, gd = cusum_step(gu, gd, float(v), s, k, c)
        up[n], down[n] = gu, gd
    return up, down


@pytest.mark.parametrize("mu", [1.5, 12.0])
def test_a_constant_shift_grows_the_statistic_linearly(mu: float) -> None:
    """A shift μ (in σ) held: g⁺_n = n (min(μ, c) − k), g⁻ = 0; the shift far beyond c
    (a stuck wheel's 25 σ) grows by c − k a reading, no faster."""
    s = 0.02
    up, down = run_kernel(np.full(30, mu * s), s, K, C)
    n = np.arange(1, 31)
    assert np.allclose(up, n * (min(mu, C) - K), rtol=1e-12)
    assert np.all(down == 0.0)
    up, down = run_kernel(np.full(30, -mu * s), s, K, C)
    assert np.allclose(down, n * (min(mu, C) - K), rtol=1e-12) and np.all(up == 0.0)


def test_the_kernel_is_page_cusum_on_noise() -> None:
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, 0.3, 2000) + np.r_[np.zeros(1000), np.full(1000, 0.4)]
    up, down = run_kernel(y, 0.3, K, C)
    ref_up, ref_down = numpy_cusum(y / 0.3, K, C)
    assert np.allclose(up, ref_up, atol=1e-12) and np.allclose(down, ref_down, atol=1e-12)
    assert up[:1000].max() < 10.0 < up[-1]  # in control it stays low; a 1.3 σ shift climbs


def encoder_reading(left: float, right: float, l: float, r: float) -> tuple[float, float]:
    """(v, ω) of the wheel rates, written out: v = r (φ̇_R + φ̇_L)/2, ω = r (φ̇_R − φ̇_L)/(2l)."""
    return r * (right + left) / 2.0, r * (right - left) / (2.0 * l)


@pytest.mark.parametrize(("l", "r"), [(1.0, 1.0), (0.0425, 0.02)])
def test_a_wheel_that_reads_still_while_predicted_turning_is_stuck(l: float, r: float) -> None:
    R = 0.02**2
    rate = 1.0 / r  # 1 m/s
    pv, pw = encoder_reading(rate, rate, l, r)  # the filter's prediction: straight on
    for fault, (left, right) in ((LEFT_STUCK, (0.0, rate)), (RIGHT_STUCK, (rate, 0.0))):
        zv, zw = encoder_reading(left, right, l, r)
        got, q = wheel_fault(ENCODERS, zv, zw, zv - pv, zw - pw, R, R, l, r)
        assert got == fault and q == pytest.approx(rate**2, rel=1e-12)
        got, q = wheel_fault(WHEEL_RATES, left, right, left - rate, right - rate, R, R, l, r)
        assert got == fault and q == pytest.approx(rate**2, rel=1e-12)
    # both wheels off alike (an offset of the reading), or both still: a sensor's fault
    zv, zw = encoder_reading(0.8 * rate, 0.8 * rate, l, r)
    assert wheel_fault(ENCODERS, zv, zw, zv - pv, zw - pw, R, R, l, r)[0] == SENSOR_BIAS
    assert wheel_fault(ENCODERS, 0.0, 0.0, -pv, -pw, R, R, l, r)[0] == SENSOR_BIAS
    # a wheel that reads still and was predicted still (a turn on the spot about it) is fine
    assert wheel_fault(WHEEL_RATES, 0.0, rate, 0.0, 0.3 * rate, R, R, l, r)[0] == SENSOR_BIAS


@pytest.mark.parametrize("fault", [LEFT_STUCK, RIGHT_STUCK])
def test_a_freed_wheel_adds_its_variance_to_that_wheel_alone(fault: int) -> None:
    """In wheel rates, W P_V Wᵀ (W = ∂φ̇/∂(v, ω)) gains q on the stuck wheel and nothing on
    the other, whatever l and r."""
    l, r, q = 0.0425, 0.02, 2.5
    W = np.array([[1.0 / r, -l / r], [1.0 / r, l / r]])
    PV = np.array([[0.3, 0.05], [0.05, 0.2]])
    before = W @ PV @ W.T
    free_wheel(fault, q, l, r, PV)
    gained = W @ PV @ W.T - before
    j = 0 if fault == LEFT_STUCK else 1
    want = np.zeros((2, 2))
    want[j, j] = q
    assert np.allclose(gained, want, atol=1e-9 * q)
    assert np.array_equal(PV, PV.T)


def _ground(uL: float, uR: float, l: float) -> tuple[float, float]:
    """(v, ω) of the wheels' ground speeds: the unicycle's kinematics, written here."""
    return 0.5 * (uL + uR), (uR - uL) / (2.0 * l)


@pytest.mark.parametrize("uL, uR", [(1.0, 1.2), (0.8, 0.3), (-0.5, -0.7), (-1.0, 0.4),
                                    (0.6, -0.2)])
@pytest.mark.parametrize("wheel", ["left", "right"])
def test_the_gyro_names_the_wheel_that_slips(uL: float, uR: float, wheel: str) -> None:
    """A wheel losing 20 % of its ground speed: the gyro's ω less the wheels' names it when
    both wheels turn the same way, forward or back; and the ground's (v, ω) from slip_input,
    given the gyro's ω exactly, is the slipped kinematics (the other wheel's speed and the
    gyro)."""
    l = 0.4
    gL, gR = (0.8 * uL, uR) if wheel == "left" else (uL, 0.8 * uR)
    v, w = _ground(uL, uR, l)
    vg, wg = _ground(gL, gR, l)
    dw = wg - w
    got = slipping_wheel(dw, v, w, l, 0.1)
    if uL * uR < 0:
        # wheels turning opposite ways: a slip of either turns the ground the same way, so the
        # gyro cannot tell them apart; the one needing the smaller loss (the faster) is named
        assert got == (RIGHT_SLIP if abs(uR) >= abs(uL) else LEFT_SLIP)
    else:
        assert got == (LEFT_SLIP if wheel == "left" else RIGHT_SLIP)
    hold = LEFT_SLIP if wheel == "left" else RIGHT_SLIP
    u0, u1 = slip_input(hold, dw, 0.0, l, v, w, np.zeros((2, 2)), np.zeros((2, 2)))
    assert (u0, u1) == pytest.approx((vg, wg), abs=1e-12)


def test_a_ground_faster_than_both_wheels_names_no_wheel() -> None:
    """Both wheels forward and the ground turning as if the right wheel were faster than its
    rate: no slipping wheel explains it (slip only loses speed), so it is slip unnamed."""
    assert slipping_wheel(-0.1, 1.0, 0.0, 0.5, 0.1) == RIGHT_SLIP
    assert slipping_wheel(0.1, 1.0, 0.0, 0.5, 0.1) == LEFT_SLIP
    assert slipping_wheel(0.1, 1.0, 2.5, 0.5, 0.1) == SLIP  # u_L = −0.25, u_R = 2.25


@pytest.mark.parametrize("hold", [LEFT_SLIP, RIGHT_SLIP])
def test_the_slip_input_covariance_is_that_of_its_samples(hold: int) -> None:
    """slip_input's covariance against 200 000 samples of V̂ ~ N(V, P_V) and the gyro's
    z ~ N(ω_g, s²) put through u = (v̂ + s l (z − ω̂), z), written here."""
    rng = np.random.default_rng(3)
    l, s2 = 0.35, 0.01 ** 2
    PV = np.array([[4e-4, 1e-4], [1e-4, 9e-4]])
    V = rng.multivariate_normal([1.0, 0.2], PV, size=200_000)
    z = 0.15 + 0.01 * rng.standard_normal(200_000)
    sgn = 1.0 if hold == RIGHT_SLIP else -1.0
    U = np.column_stack([V[:, 0] + sgn * l * (z - V[:, 1]), z])
    PU = np.zeros((2, 2))
    slip_input(hold, -0.05, s2, l, 1.0, 0.2, PV, PU)
    # 4 standard errors of a sample covariance of 200 000 (about 5e-7 here)
    assert PU == pytest.approx(np.cov(U.T), rel=0.02, abs=2e-6)


@pytest.mark.parametrize("fault", [LEFT_STUCK, RIGHT_STUCK])
def test_a_stuck_wheel_s_shift_is_its_rate_lost(fault: int) -> None:
    """stuck_shift is the (v, ω) the wheel's rate √q made, by the kinematics written here."""
    l, r, rate = 0.3, 0.05, 12.0
    uL, uR = (rate * r, 0.0) if fault == LEFT_STUCK else (0.0, rate * r)
    want = _ground(uL, uR, l)
    assert stuck_shift(fault, rate ** 2, l, r) == pytest.approx(want)


def test_the_lag_s_covariance_is_the_pose_error_of_the_shift() -> None:
    """A velocity shift (Δv, Δω) unmodelled for t at heading θ moves the pose by
    (Δv t cos θ, Δv t sin θ, Δω t) to first order; lag_covariance adds its outer product."""
    th, dv, dw, t = 0.7, -0.5, 0.25, 0.05
    P = np.eye(3) * 1e-4
    lag_covariance(dv * t, dw * t, th, P)
    e = np.array([dv * t * np.cos(th), dv * t * np.sin(th), dw * t])
    assert P == pytest.approx(np.eye(3) * 1e-4 + np.outer(e, e), abs=1e-15)


def test_a_turn_no_wheel_can_lose_is_no_wheel_s_slip() -> None:
    """A wheel loses at most its own speed: at rest, or with the gyro's extra turn more than a
    whole wheel's speed gives (|δω| > |u|/(2l)), no wheel is named."""
    l = 0.5
    assert slipping_wheel(-0.05, 0.0, 0.0, l, 0.1) == SLIP  # at rest: a gyro offset
    # u_R = 0.8 m/s: the right wheel can turn the ground by up to −0.8 rad/s (δ = 1)
    assert slipping_wheel(-0.7, 0.8, 0.0, l, 0.1) == RIGHT_SLIP  # δ = 0.875
    assert slipping_wheel(-0.9, 0.8, 0.0, l, 0.1) == SLIP  # δ = 1.125
