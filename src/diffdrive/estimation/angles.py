"""Hooks for state or measurement components that are angles.

All hooks work on the trailing axis and broadcast over any leading axes, so the same function
serves the batched filters here — arrays (N, S, n) — and FilterPy — arrays (S, n) and (n,).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from diffdrive.angles import wrap_angle

__all__ = ["angle_add", "angle_residual", "circular_mean", "weighted_sum", "wrap_angle"]

Array = NDArray[np.float64]
BinaryFn = Callable[[Array, Array], Array]
MeanFn = Callable[[Array, Array], Array]

_TWO_PI = 2.0 * np.pi


def _index(indices: int | Sequence[int]) -> list[int]:
    return [int(i) for i in np.atleast_1d(indices)]


def weighted_sum(W: Array, sigmas: Array) -> Array:
    """Σₛ Wₛ sigmas[..., s, :] for sigmas: (..., S, n), W: (S,) → (..., n).

    Contracts through a matrix-vector product on the (n, ..., S) view, which BLAS takes
    without a copy for both C-ordered and component-major inputs.
    """
    if sigmas.ndim == 1:
        return np.asarray(np.dot(W, sigmas))
    return np.moveaxis(np.matmul(np.moveaxis(sigmas, -1, 0), W), 0, -1)


def _out_like(a: Array, b: Array) -> Array:
    """Output buffer of the broadcast shape, laid out like the larger operand.

    Keeps component-major views component-major, so the filters need no copy afterwards.
    """
    shape = np.broadcast_shapes(np.shape(a), np.shape(b))
    for arr in (a, b):
        if isinstance(arr, np.ndarray) and arr.shape == shape:
            return np.empty_like(arr, dtype=np.float64)
    return np.empty(shape)


def angle_residual(indices: int | Sequence[int]) -> BinaryFn:
    """Residual hook ``f(a: (..., n), b: (..., n)) -> a − b`` with ``indices`` wrapped to (−π, π].

    Usable as ``residual_x`` / ``residual_z`` here and in FilterPy.
    """
    idx = _index(indices)

    def residual(a: Array, b: Array) -> Array:
        d = np.subtract(a, b, out=_out_like(a, b))
        for i in idx:
            d[..., i] = wrap_angle(d[..., i])
        return d

    return residual


def angle_add(indices: int | Sequence[int]) -> BinaryFn:
    """``state_add`` hook ``f(x: (..., n), dx: (..., n)) -> x + dx`` with ``indices`` wrapped."""
    idx = _index(indices)

    def add(a: Array, b: Array) -> Array:
        s = np.add(a, b, out=_out_like(a, b))
        for i in idx:
            s[..., i] = wrap_angle(s[..., i])
        return s

    return add


def circular_mean(indices: int | Sequence[int]) -> MeanFn:
    """Mean hook ``f(sigmas: (..., S, n), W: (S,)) -> (..., n)``.

    Weighted arithmetic mean, except for ``indices`` which get the circular mean
    atan2(Σ Wₛ sin θₛ, Σ Wₛ cos θₛ) ∈ (−π, π], both computed centred on the first point (the
    same value in exact arithmetic, without the cancellation of a large negative W₀). Usable
    as ``x_mean_fn`` / ``z_mean_fn`` here and in FilterPy.
    """
    idx = _index(indices)

    def mean(sigmas: Array, W: Array) -> Array:
        # Centred on the first point (Σ W = 1): with α = 1e-3, W₀ ≈ −10⁶ and the plain sums
        # cancel six digits away. For angles, atan2(Σ W sin δ, 1 − Σ W (1 − cos δ)) with
        # δ = θ − θ₀ is the circular mean, rotated by θ₀, without that cancellation.
        sig = np.asarray(sigmas, dtype=np.float64)
        Wa = np.asarray(W, dtype=np.float64)
        if sig.ndim == 1:
            return np.asarray(np.dot(Wa, sig))
        s0 = sig[..., :1, :]
        m = s0[..., 0, :] + weighted_sum(Wa[1:], sig[..., 1:, :] - s0)
        for i in idx:
            d = sig[..., 1:, i] - s0[..., i]
            num = np.matmul(np.sin(d), Wa[1:])
            den = 1.0 - np.matmul(1.0 - np.cos(d), Wa[1:])
            m[..., i] = wrap_angle(s0[..., 0, i] + np.arctan2(num, den))
        return m

    return mean
