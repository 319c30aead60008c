"""Reference trajectories (model.md §2).

A reference is a planar curve (x_d(t), y_d(t)). From its first three time derivatives the
feed-forward signals follow analytically:

- θ_d = atan2(ẏ_d, ẋ_d), v_d = √(ẋ_d² + ẏ_d²) (the seed prints x_d² + y_d², a typo),
- ω_d = (ẋ ÿ − ẏ ẍ)/(ẋ² + ẏ²), v̇_d = (ẋ ẍ + ẏ ÿ)/v_d,
- ω̇_d = (ẋ y⃛ − ẏ x⃛)/v_d² − 2 ω_d v̇_d / v_d.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class RefState(NamedTuple):
    """Reference signals at a set of times; every field has the shape of ``t``."""

    x: Array
    y: Array
    theta: Array
    v: Array
    omega: Array
    v_dot: Array
    omega_dot: Array


class Reference(ABC):
    """A trajectory that gives (x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d) at any time."""

    @abstractmethod
    def derivatives(self, t: Array) -> tuple[Array, ...]:
        """Return (x, y, ẋ, ẏ, ẍ, ÿ, x⃛, y⃛), each shaped like ``t``."""

    def __call__(self, t: Array | float) -> RefState:
        """Evaluate the reference at times ``t`` (any shape)."""
        tt = np.asarray(t, dtype=float)
        x, y, xd, yd, xdd, ydd, xddd, yddd = self.derivatives(tt)
        v2 = xd * xd + yd * yd
        v = np.sqrt(v2)
        safe_v = np.where(v > 0.0, v, 1.0)
        safe_v2 = np.where(v2 > 0.0, v2, 1.0)
        omega = np.where(v2 > 0.0, (xd * ydd - yd * xdd) / safe_v2, 0.0)
        v_dot = np.where(v > 0.0, (xd * xdd + yd * ydd) / safe_v, 0.0)
        omega_dot = np.where(
            v2 > 0.0, (xd * yddd - yd * xddd) / safe_v2 - 2.0 * omega * v_dot / safe_v, 0.0
        )
        theta = self.heading(tt, xd, yd)
        return RefState(x, y, theta, v, omega, v_dot, omega_dot)

    def heading(self, t: Array, xd: Array, yd: Array) -> Array:
        """θ_d = atan2(ẏ_d, ẋ_d); subclasses with a known heading override it."""
        return np.arctan2(yd, xd)

    @property
    def min_speed(self) -> float:
        """A lower bound of v_d over the trajectory, used to validate v_d > 0."""
        return 0.0
