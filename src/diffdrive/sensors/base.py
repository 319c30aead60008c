"""Common interface of all sensor models: rates, shapes and residuals."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Sensor", "period_steps"]

FloatArray = NDArray[np.float64]

# Relative tolerance for "rate * dt divides 1": dt values such as 0.01 are not exact in binary.
_RATE_RTOL = 1e-9


def period_steps(rate_hz: float | None, dt: float) -> int:
    """Number of simulation steps between two samples of a sensor.

    Parameters
    ----------
    rate_hz : float or None
        Sample rate in Hz; None means "every step".
    dt : float
        Simulation step in seconds.

    Returns
    -------
    int
        ``1 / (rate_hz * dt)``, which must be a positive integer.

    Raises
    ------
    ValueError
        If ``dt <= 0``, ``rate_hz <= 0``, or the sample period is not an integer number of steps.
    """
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"simulation step dt must be positive and finite, got {dt!r}")
    if rate_hz is None:
        return 1
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"sensor rate must be positive and finite, got {rate_hz!r} Hz")
    ratio = 1.0 / (rate_hz * dt)
    n = round(ratio)
    if n < 1 or abs(ratio - n) > _RATE_RTOL * max(ratio, 1.0):
        raise ValueError(
            f"sensor rate {rate_hz} Hz is not compatible with dt = {dt} s: the sample period "
            f"1/rate = {1.0 / rate_hz} s is {ratio:.6g} steps, not a whole number of steps"
        )
    return n


class Sensor(ABC):
    """Interface shared by all sensors.

    Attributes
    ----------
    dim : int
        Length D of one measurement vector.
    noise_dim : int
        Number of standard normals one measurement consumes (the last axis of ``eps``).
    rate_hz : float or None
        Sample rate; None means the sensor reports at every simulation step.
    """

    dim: int
    noise_dim: int
    rate_hz: float | None

    def __init__(self, rate_hz: float | None = None) -> None:
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"sensor rate must be positive and finite, got {rate_hz!r} Hz")
        self.rate_hz = None if rate_hz is None else float(rate_hz)

    def is_due(self, step: int, dt: float) -> bool:
        """Whether a measurement arrives at integer simulation step ``step``.

        A sensor at ``rate_hz`` fires at steps 0, P, 2P, ... with ``P = 1 / (rate_hz * dt)``;
        e.g. 10 Hz with dt = 0.01 s fires every 10th step.

        Raises
        ------
        ValueError
            If ``step < 0`` or the rate does not divide evenly into steps of ``dt``.
        """
        if step < 0:
            raise ValueError(f"step must be non-negative, got {step}")
        return step % period_steps(self.rate_hz, dt) == 0

    @abstractmethod
    def h(self, state: ArrayLike) -> FloatArray:
        """Noise-free measurement, shape (..., D)."""

    @abstractmethod
    def measure(self, state: ArrayLike, eps: ArrayLike) -> FloatArray:
        """Noisy measurement from pre-drawn standard normals ``eps`` of shape (..., noise_dim)."""

    @abstractmethod
    def R(self, state: ArrayLike) -> FloatArray:
        """Measurement noise covariance, shape (..., D, D)."""

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> FloatArray:
        """Innovation ``z - z_hat``, shape (..., D); angle sensors override this to wrap."""
        return np.asarray(z, dtype=np.float64) - np.asarray(z_hat, dtype=np.float64)

    def _check_eps(self, eps: ArrayLike, lead: tuple[int, ...]) -> FloatArray:
        """Validate that ``eps`` has shape ``lead + (noise_dim,)``."""
        e = np.asarray(eps, dtype=np.float64)
        want = (*lead, self.noise_dim)
        if e.shape != want:
            raise ValueError(
                f"{type(self).__name__}: eps must have shape {want} (pre-drawn standard "
                f"normals, noise_dim = {self.noise_dim}), got {e.shape}"
            )
        return e


def as_last_dim(x: ArrayLike, n: int, name: str) -> FloatArray:
    """Convert to a float array and check that its last axis has length ``n``."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {a.shape}")
    return a


def diag_cov(sigma: FloatArray, lead: tuple[int, ...]) -> FloatArray:
    """Diagonal covariance diag(sigma**2) broadcast to shape ``lead + (D, D)``.

    ``sigma`` has shape (D,) or ``lead + (D,)``.
    """
    s2 = np.broadcast_to(np.square(sigma), (*lead, sigma.shape[-1]))
    d = s2.shape[-1]
    out = np.zeros((*lead, d, d))
    idx = np.arange(d)
    out[..., idx, idx] = s2
    return out
