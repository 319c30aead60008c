"""Simple additive-Gaussian sensors: wheel encoders, a GPS-like pose sensor, heading, gyro."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.angles import wrap_angle

from . import kernels as _k
from .base import Sensor, as_last_dim, diag_cov

__all__ = ["WheelEncoders", "WheelRateEncoders", "PoseSensor", "HeadingSensor", "Gyro"]

FloatArray = NDArray[np.float64]


def _sigmas(values: ArrayLike, n: int, name: str) -> FloatArray:
    """Validate non-negative standard deviations, broadcast to shape (n,)."""
    s = np.array(np.broadcast_to(np.asarray(values, dtype=np.float64), (n,)))
    if not np.all(np.isfinite(s) & (s >= 0.0)):
        raise ValueError(f"{name} must be finite and non-negative, got {values!r}")
    s.setflags(write=False)
    return s


class _LinearGaussian(Sensor):
    """z = H state + offset + diag(sigma) eps, with a constant selection matrix H."""

    _state_dim: int
    _state_name: str

    def __init__(
        self, H: FloatArray, sigma: FloatArray, offset: FloatArray, rate_hz: float | None
    ) -> None:
        super().__init__(rate_hz)
        H.setflags(write=False)
        offset.setflags(write=False)
        self._H = H
        self._sigma = sigma
        self._offset = offset
        self.dim = H.shape[0]
        self.noise_dim = self.dim

    def h(self, state: ArrayLike) -> FloatArray:
        """Noise-free measurement (..., D) from the state (..., S)."""
        x = as_last_dim(state, self._state_dim, self._state_name)
        return x @ self._H.T + self._offset

    def measure(self, state: ArrayLike, eps: ArrayLike) -> FloatArray:
        """Noisy measurement (N, D) from the state (N, S) and standard normals ``eps`` (N, D)."""
        z = self.h(state)
        e = self._check_eps(eps, z.shape[:-1])
        flat = np.ascontiguousarray(z).reshape(-1, self.dim)
        out = np.empty_like(flat)
        _k.readings(flat, np.ascontiguousarray(self._sigma, dtype=np.float64),
                    np.ascontiguousarray(e).reshape(-1, self.dim), out)
        return out.reshape(z.shape)

    def R(self, state: ArrayLike) -> FloatArray:
        """Constant diagonal covariance, broadcast to (..., D, D) for a state of shape (..., S)."""
        x = as_last_dim(state, self._state_dim, self._state_name)
        return diag_cov(self._sigma, x.shape[:-1])

    def jacobian(self, state: ArrayLike) -> FloatArray:
        """dh/dstate, the constant H broadcast to (..., D, S)."""
        x = as_last_dim(state, self._state_dim, self._state_name)
        return np.broadcast_to(self._H, (*x.shape[:-1], *self._H.shape)).copy()


class WheelEncoders(_LinearGaussian):
    """Body velocity (v, omega) from wheel odometry: z = V + beta, beta ~ N(0, diag(sv^2, sw^2)).

    The state passed in is the body velocity V = (v, omega), shape (N, 2).
    """

    _state_dim = 2
    _state_name = "velocity (v, omega)"

    def __init__(self, sigma_v: float, sigma_omega: float, rate_hz: float | None = None) -> None:
        sigma = _sigmas([sigma_v, sigma_omega], 2, "sigma_v, sigma_omega")
        super().__init__(np.eye(2), sigma, np.zeros(2), rate_hz)
        self.sigma_v, self.sigma_omega = float(sigma[0]), float(sigma[1])


class WheelRateEncoders(_LinearGaussian):
    """Wheel angular rates (phi_dot_L, phi_dot_R) in rad/s, each with noise sigma_rate.

    The state passed in is the wheel-rate array, shape (N, 2). ``sigma_rate`` may be a scalar or
    a (left, right) pair.
    """

    _state_dim = 2
    _state_name = "wheel rates (phi_dot_L, phi_dot_R)"

    def __init__(self, sigma_rate: float | ArrayLike, rate_hz: float | None = None) -> None:
        sigma = _sigmas(sigma_rate, 2, "sigma_rate")
        super().__init__(np.eye(2), sigma, np.zeros(2), rate_hz)
        self.sigma_rate = sigma


class PoseSensor(_LinearGaussian):
    """GPS-like pose (x, y, theta) with independent noise; theta is wrapped to (-pi, pi]."""

    _state_dim = 3
    _state_name = "pose (x, y, theta)"

    def __init__(self, sigma_xy: float, sigma_theta: float, rate_hz: float | None = None) -> None:
        sigma = _sigmas([sigma_xy, sigma_xy, sigma_theta], 3, "sigma_xy, sigma_theta")
        super().__init__(np.eye(3), sigma, np.zeros(3), rate_hz)
        self.sigma_xy, self.sigma_theta = float(sigma_xy), float(sigma_theta)

    def h(self, state: ArrayLike) -> FloatArray:
        """Noise-free (x, y, wrap(theta)), shape (..., 3)."""
        z = super().h(state)
        z[..., 2] = wrap_angle(z[..., 2])
        return z

    def measure(self, state: ArrayLike, eps: ArrayLike) -> FloatArray:
        """Noisy pose (N, 3) from true poses (N, 3) and normals (N, 3); heading wrapped."""
        z = super().measure(state, eps)
        z[..., 2] = wrap_angle(z[..., 2])
        return z

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> FloatArray:
        """z - z_hat (..., 3) with the heading difference wrapped to (-pi, pi]."""
        r = super().residual(z, z_hat)
        r[..., 2] = wrap_angle(r[..., 2])
        return r


class HeadingSensor(_LinearGaussian):
    """IMU absolute bearing: z = wrap(theta + sigma eps), shape (N, 1). Default sigma = 0.1 deg."""

    _state_dim = 3
    _state_name = "pose (x, y, theta)"

    def __init__(self, sigma: float = float(np.deg2rad(0.1)), rate_hz: float | None = None) -> None:
        super().__init__(
            np.array([[0.0, 0.0, 1.0]]), _sigmas(sigma, 1, "sigma"), np.zeros(1), rate_hz
        )
        self.sigma = float(sigma)

    def h(self, state: ArrayLike) -> FloatArray:
        """Noise-free wrapped heading, shape (..., 1)."""
        return wrap_angle(super().h(state))

    def measure(self, state: ArrayLike, eps: ArrayLike) -> FloatArray:
        """Noisy wrapped heading (N, 1) from poses (N, 3) and normals (N, 1)."""
        return wrap_angle(super().measure(state, eps))

    def residual(self, z: ArrayLike, z_hat: ArrayLike) -> FloatArray:
        """Wrapped heading difference, shape (..., 1)."""
        return wrap_angle(super().residual(z, z_hat))


class Gyro(_LinearGaussian):
    """Rate gyro: z = omega + bias + sigma eps, shape (N, 1), from the body velocity (N, 2).

    ``bias`` is a constant systematic offset, so it is part of :meth:`h` (not of the noise).
    """

    _state_dim = 2
    _state_name = "velocity (v, omega)"

    def __init__(self, sigma: float, bias: float = 0.0, rate_hz: float | None = None) -> None:
        if not np.isfinite(bias):
            raise ValueError(f"bias must be finite, got {bias!r}")
        super().__init__(
            np.array([[0.0, 1.0]]), _sigmas(sigma, 1, "sigma"), np.array([float(bias)]), rate_hz
        )
        self.sigma, self.bias = float(sigma), float(bias)
