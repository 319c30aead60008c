"""FilterPy's ``FixedLagSmoother`` API on the batched fixed-lag smoother.

The estimates are those of :class:`diffdrive.estimation.smoothers.FixedLagSmoother`: the
exact fixed-lag estimates E[xₖ₋ₙ | z₀…zₖ] (the RTS recursion over the last N + 1 steps).
FilterPy's own smoother (after Wikipedia, 2014) gives other numbers: its newest estimate is
not even the filter's (docs/api.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation.smoothers import FixedLagSmoother as _Batched
from diffdrive.filterpy._common import Owns, flat, is_scalar, matrix

__all__ = ["FixedLagSmoother"]

Array = NDArray[np.float64]


class FixedLagSmoother(Owns):
    """FilterPy's ``FixedLagSmoother(dim_x, dim_z, N=None)``.

    Set x, P, F, H, Q, R (and B for controls) as in FilterPy, then ``smooth(z, u=None)`` per
    measurement (``xSmooth[k]`` is then the estimate of step k from the data so far, lag N)
    or ``smooth_batch(zs, N, us=None) -> (x_smooth, x_filtered)``.
    """

    _owned = frozenset({"x", "P", "Q", "R", "F", "H"})

    def __init__(self, dim_x: int, dim_z: int, N: int | None = None) -> None:
        self.dim_x, self.dim_z, self.N = dim_x, dim_z, N
        self.x = np.zeros((dim_x, 1))
        self.x_s = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.H = np.eye(dim_z, dim_x)
        self.R = np.eye(dim_z)
        self.K = np.zeros((dim_x, 1))
        self.y = np.zeros((dim_z, 1))
        self.B: Any = 0.0
        self.S = np.zeros((dim_z, dim_z))
        self.count = 0
        self._f: _Batched | None = None
        if N is not None:
            self.xSmooth: list[Any] = []

    def _make(self, N: int) -> _Batched:
        n, m = self.dim_x, self.dim_z
        f = _Batched(n, m, N, dim_u=0)
        f.x = flat(self.x, n, "x")
        f.P = matrix(self.P, n, n, "P")
        f.F = matrix(self.F, n, n, "F")
        f.H = matrix(self.H, m, n, "H")
        f.Q = matrix(self.Q, n, n, "Q")
        f.R = matrix(self.R, m, m, "R")
        return f

    def _step(self, f: _Batched, z: Any, u: Any) -> None:
        n = self.dim_x
        if u is not None and not (is_scalar(self.B) and float(self.B) == 0.0):
            B = np.asarray(self.B, dtype=np.float64).reshape(n, -1)
            f.B = B
            f.smooth(flat(z, self.dim_z, "z"), u=np.asarray(u, float).reshape(B.shape[1]))
        else:
            f.smooth(flat(z, self.dim_z, "z"))

    def smooth(self, z: Any, u: Any = None) -> None:
        """One step: filter z and re-smooth the last N estimates in ``xSmooth``."""
        if self.N is None:
            raise ValueError("N (the lag) must be given to the constructor to call smooth()")
        if self._f is None:
            self._f = self._make(self.N)
        f = self._f
        self._step(f, z, u)
        shape = np.shape(self.x)
        self.xSmooth.append(None)
        W = f.x_smooth.shape[0]
        for j in range(W):
            self.xSmooth[self.count - W + 1 + j] = f.x_smooth[j].reshape(shape)
        self.count += 1
        self.x = f.x.reshape(shape)
        self.P = f.P.copy()
        self.y = np.reshape(f.y, (self.dim_z, 1))
        self.S = f.S.copy()
        self.K = f.K.copy()

    def smooth_batch(self, zs: Any, N: int, us: Any = None) -> tuple[Array, Array]:
        """Smooth a whole sequence with lag N → (x_smooth, x_filtered), (T, dim_x[, 1])."""
        f = self._make(N)
        T = len(zs)
        lag = np.zeros((T, self.dim_x))
        filt = np.zeros((T, self.dim_x))
        for k in range(T):
            self._step(f, zs[k], None if us is None else us[k])
            filt[k] = f.x
            W = f.x_smooth.shape[0]
            lag[k - W + 1 : k + 1] = f.x_smooth
        if np.ndim(self.x) == 2:
            return lag[:, :, None], filt[:, :, None]
        return lag, filt
