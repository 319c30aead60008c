"""Small helpers shared by the sensor models."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["wrap_angle"]

_TWO_PI = 2.0 * np.pi


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to the half-open interval (-pi, pi].

    Parameters
    ----------
    a : array_like, any shape
        Angles in radians.

    Returns
    -------
    ndarray, same shape as ``a``
        ``a`` shifted by a multiple of 2*pi into (-pi, pi]. +pi maps to +pi and -pi maps to +pi.
    """
    a = np.asarray(a, dtype=np.float64)
    # pi - mod(pi - a, 2pi) lands in (-pi, pi]; mod can round up to exactly 2pi for inputs just
    # below an odd multiple of pi, which would give -pi, so fold that one value back.
    w = np.pi - np.mod(np.pi - a, _TWO_PI)
    return np.where(w <= -np.pi, w + _TWO_PI, w)
