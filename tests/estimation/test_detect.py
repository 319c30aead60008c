"""The fault detector's kernels (estimation/detect.py) against closed forms and a numpy CUSUM
written here."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation.detect import (
    LEFT_STUCK,
    RIGHT_STUCK,
    SENSOR_BIAS,
    cusum_step,
    free_wheel,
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
