"""Laser range finders mounted on the robot body, measuring distance to the arena walls."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import kernels as _k
from .base import Sensor, as_last_dim, diag_cov
from .walls import WallMap

__all__ = ["RangeFinders"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class RangeFinders(Sensor):
    """B laser range finders at the robot's centre, pointing along fixed body-frame directions.

    Beam b points along world angle ``theta + mount_angles[b]`` (0 = forward, +pi/2 = left,
    -pi/2 = right). Noise model: z = clip(rho + sigma(rho) * eps, 0, max_range) with
    ``sigma(rho) = sqrt(sigma_abs**2 + (sigma_rel * rho)**2)``. A beam whose true range is at or
    beyond ``max_range`` is *saturated* and reports exactly ``max_range`` (no return), without
    noise; filters should drop saturated beams (see :meth:`h_flagged`).

    Parameters
    ----------
    mount_angles : sequence of float, length B
        Beam directions relative to the body's forward axis, radians. Default front and right.
    wall_map : WallMap
        The arena. Default: ``WallMap.rectangle()`` (0.5 m x 0.75 m centred on the origin).
    max_range : float
        Saturation range in metres (``inf`` = none).
    sigma_abs : float
        Range-independent noise standard deviation in metres.
    sigma_rel : float
        Noise standard deviation as a fraction of the range (the problem set: a few %).
    rate_hz : float or None
        Sample rate; None = every simulation step.
    """

    def __init__(
        self,
        mount_angles: Sequence[float] = (0.0, -np.pi / 2),
        wall_map: WallMap | None = None,
        max_range: float = np.inf,
        sigma_abs: float = 0.0,
        sigma_rel: float = 0.0,
        rate_hz: float | None = None,
    ) -> None:
        super().__init__(rate_hz)
        m = np.array(mount_angles, dtype=np.float64).reshape(-1)
        if m.size < 1 or not np.all(np.isfinite(m)):
            raise ValueError("mount_angles must be a non-empty sequence of finite angles")
        if not max_range > 0.0:
            raise ValueError(f"max_range must be positive, got {max_range}")
        if not (sigma_abs >= 0.0 and sigma_rel >= 0.0):
            raise ValueError("noise standard deviations must be non-negative")
        m.setflags(write=False)
        self.mount_angles: FloatArray = m
        self.wall_map = WallMap.rectangle() if wall_map is None else wall_map
        self.max_range = float(max_range)
        self.sigma_abs = float(sigma_abs)
        self.sigma_rel = float(sigma_rel)
        self.dim = int(m.size)
        self.noise_dim = self.dim

    def _rays(self, pose: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Beam origins (..., B, 2) as a broadcastable (..., 1, 2) view and angles (..., B)."""
        p = as_last_dim(pose, 3, "pose")
        return p[..., None, :2], p[..., 2:3] + self.mount_angles

    def h_flagged(self, pose: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Noise-free ranges and saturation flags.

        Parameters
        ----------
        pose : array_like, shape (..., 3)

        Returns
        -------
        ranges : ndarray, shape (..., B)
            Distance to the wall along each beam, clipped to ``max_range``.
        saturated : ndarray of bool, shape (..., B)
            True where the true range is ``>= max_range`` (or no wall is hit at all).
        """
        origin, angle = self._rays(pose)
        rho = self.wall_map.ray_distance(origin, angle)
        saturated = rho >= self.max_range
        return np.minimum(rho, self.max_range), saturated

    def h(self, pose: ArrayLike) -> FloatArray:
        """Noise-free ranges (..., B) from poses (..., 3), clipped to ``max_range``."""
        return self.h_flagged(pose)[0]

    def sigma(self, ranges: ArrayLike) -> FloatArray:
        """Noise standard deviation (...) at the given ranges (...)."""
        r = np.asarray(ranges, dtype=np.float64)
        flat = np.ascontiguousarray(r).reshape(-1)
        out = np.empty_like(flat)
        _k.range_sigmas(flat, self.sigma_abs, self.sigma_rel, out)
        return out.reshape(r.shape)

    def measure(self, pose: ArrayLike, eps: ArrayLike) -> FloatArray:
        """Noisy ranges.

        Parameters
        ----------
        pose : array_like, shape (N, 3)
            True poses (extra leading axes allowed).
        eps : array_like, shape (N, B)
            Pre-drawn standard normals.

        Returns
        -------
        ndarray, shape (N, B)
            ``clip(rho + sigma(rho) * eps, 0, max_range)``; saturated beams give ``max_range``.
        """
        rho, _ = self.h_flagged(pose)
        e = self._check_eps(eps, rho.shape[:-1])
        flat = np.ascontiguousarray(rho).reshape(-1)
        out = np.empty_like(flat)
        # rho is already clipped to max_range, which range_reading treats as no return
        _k.range_readings(flat, np.ascontiguousarray(e).reshape(-1), self.sigma_abs,
                          self.sigma_rel, self.max_range, out)
        return out.reshape(rho.shape)

    def R(self, pose: ArrayLike | None = None, *, ranges: ArrayLike | None = None) -> FloatArray:
        """Diagonal measurement covariance diag(sigma(rho)**2), shape (..., B, B).

        Give either ``pose`` (..., 3), in which case the noise-free ranges are used, or the
        ``ranges`` (..., B) directly (e.g. a filter's predicted measurement). Saturated or
        infinite ranges use ``max_range`` (where the noise is evaluated for a clipped beam).
        """
        if pose is not None and ranges is None:
            r = self.h(pose)
        elif pose is None and ranges is not None:
            r = np.minimum(as_last_dim(ranges, self.dim, "ranges"), self.max_range)
        else:
            raise ValueError("give exactly one of pose or ranges")
        return diag_cov(self.sigma(r), r.shape[:-1])

    def jacobian(self, pose: ArrayLike) -> FloatArray:
        """Analytic Jacobian of :meth:`h` w.r.t. the pose, for an EKF.

        With rho = n.(p_wall - p) / (n.u), u = (cos(theta + alpha), sin(theta + alpha)), n the
        hit wall's unit normal and u_perp = (-sin(theta + alpha), cos(theta + alpha)):
        d rho/dx = -n_x/(n.u), d rho/dy = -n_y/(n.u), d rho/d theta = -rho (n.u_perp)/(n.u).

        Parameters
        ----------
        pose : array_like, shape (N, 3)
            Extra leading axes allowed.

        Returns
        -------
        ndarray, shape (N, B, 3)
            Rows are zero for saturated beams (``h`` is constant at ``max_range`` there). At a
            corner the one-sided derivative of the segment actually hit is returned.
        """
        origin, angle = self._rays(pose)
        origin_b = np.broadcast_to(origin, (*angle.shape, 2))
        rho, jac = self.wall_map.ray_distance_jacobian(origin_b, angle)
        return np.where((rho >= self.max_range)[..., None], 0.0, jac)

    def __repr__(self) -> str:
        return (
            f"RangeFinders(mount_angles={self.mount_angles.tolist()}, max_range={self.max_range}, "
            f"sigma_abs={self.sigma_abs}, sigma_rel={self.sigma_rel}, rate_hz={self.rate_hz})"
        )
