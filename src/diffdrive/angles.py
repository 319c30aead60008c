"""The one angle wrap of the package: (−π, π], as a scalar kernel and as a numpy ufunc."""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry

TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / TWO_PI


@entry
def wrap(a: float) -> float:
    """a + 2π ⌊(π − a)/2π⌋, in (−π, π]: wrap(π) = wrap(−π) = π.

    The two folds catch the last-bit roundings of the product that would land on −π or just
    above π.
    """
    w = a + np.floor((math.pi - a) * _INV_TWO_PI) * TWO_PI  # float floor: math.floor is int
    if w <= -math.pi:
        w += TWO_PI
    elif w > math.pi:
        w -= TWO_PI
    return w


@numba.vectorize(["float64(float64)"], cache=True)
def _wrap_ufunc(a: float) -> float:
    return wrap(a)


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (any shape) to the half-open interval (−π, π] (the kernel :func:`wrap`)."""
    return np.asarray(_wrap_ufunc(np.asarray(a, dtype=np.float64)), dtype=np.float64)
