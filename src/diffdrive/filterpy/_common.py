"""Shared plumbing of the FilterPy drop-in: FilterPy's shapes and scalars, hook adapters.

Nothing here computes a filter step; the steps are the batched filters' cores, called on one
member (component-major arrays with N = 1: a state (n, 1), a covariance (n, n, 1)).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._base import loglik

Array = NDArray[np.float64]
Hook = Callable[..., Any]

#: FilterPy's values of the likelihood properties before any update.
LOG_MIN = math.log(sys.float_info.min)


def is_scalar(v: Any) -> bool:
    """FilterPy's test for "a scalar" (``np.isscalar``), also true of 0-d arrays."""
    return bool(np.isscalar(v)) or (isinstance(v, np.ndarray) and v.ndim == 0)


def flat(v: ArrayLike, n: int, name: str) -> Array:
    """A vector given as (n,), (n, 1), (1, n) or, for n = 1, a scalar → (n,) float."""
    a = np.asarray(v, dtype=np.float64)
    if a.size != n:
        raise ValueError(f"{name} must have {n} elements, got shape {a.shape}")
    return a.reshape(n)


def matrix(M: Any, rows: int, cols: int, name: str) -> Array:
    """A model matrix; a scalar f means f·I (numpy's ``dot`` with a scalar, as FilterPy)."""
    if is_scalar(M):
        if rows != cols:
            raise ValueError(f"a scalar {name} needs a square matrix ({rows} x {cols})")
        return float(M) * np.eye(rows)
    a = np.asarray(M, dtype=np.float64)
    if a.shape != (rows, cols):
        if a.size == rows * cols:
            return a.reshape(rows, cols)
        raise ValueError(f"{name} must have shape ({rows}, {cols}), got {a.shape}")
    return a


def added_cov(C: Any, dim: int, name: str) -> Array:
    """A covariance FilterPy *adds* to a matrix (``P + Q``): a scalar is added to every entry.

    This is the meaning of ``self.Q = q`` in FilterPy's KF, and of a scalar ``Q`` or ``R``
    given to its unscented transform.
    """
    if is_scalar(C):
        return np.full((dim, dim), float(C))
    return matrix(C, dim, dim, name)


def arg_cov(C: Any, dim: int, name: str) -> Array:
    """A covariance passed to a call (``predict(Q=q)``, ``update(R=r)``): a scalar means q·I."""
    if is_scalar(C):
        return float(C) * np.eye(dim)
    return matrix(C, dim, dim, name)


def sym_T(C: Array) -> Array:
    """(d, d) → the symmetrised (d, d, 1) the cores take."""
    return tc.sym(np.ascontiguousarray(C[:, :, None]))


def reshape_z(z: Any, dim_z: int, ndim: int) -> Any:
    """A measurement as FilterPy's filters take it: a column (dim_z, 1) for a column state
    (``ndim == 2``), (dim_z,) for a 1-D state, a scalar for a scalar state.

    Accepts a scalar (dim_z = 1), a list, (dim_z,), (dim_z, 1) or (1, dim_z).
    """
    a = np.asarray(z, dtype=np.float64)
    if a.size != dim_z:
        raise ValueError(f"z (shape {a.shape}) must be convertible to shape ({dim_z}, 1)")
    a = a.reshape(dim_z, 1)
    if ndim == 1:
        return a[:, 0]
    if ndim == 0:
        return a[0, 0]
    return a


def none_z(dim_z: int) -> NDArray[Any]:
    """FilterPy's ``z`` before any measurement or after ``update(None)``."""
    return np.array([[None] * dim_z]).T


# ----------------------------------------------------------------------------- hooks


def pointwise(fn: Hook | None, ufunc: Any) -> Hook | None:
    """A FilterPy-style binary hook (written for two (n,) vectors) → one for (..., n) stacks.

    ``None`` or the numpy ufunc FilterPy uses as the default (``np.subtract``, ``np.add``)
    gives None: the batched filters then do plain arithmetic. Otherwise the hook is called
    once per vector of the broadcast stacks, as FilterPy calls it.
    """
    if fn is None or fn is ufunc:
        return None

    def each(a: Array, b: Array) -> Array:
        A, B = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
        lead = A.shape[:-1]
        out = np.empty(A.shape)
        for i in np.ndindex(*lead):
            out[i] = np.asarray(fn(A[i].copy(), B[i].copy()), dtype=np.float64).reshape(-1)
        return out

    return each


def per_member_mean(fn: Hook | None) -> Hook | None:
    """A FilterPy-style mean hook ``fn(sigmas: (S, n), Wm) -> (n,)`` → one for (N, S, n)."""
    if fn is None:
        return None

    def mean(sigmas: Array, Wm: Array) -> Array:
        s = np.asarray(sigmas, dtype=np.float64)
        return np.stack([np.asarray(fn(si.copy(), Wm), dtype=np.float64).reshape(-1) for si in s])

    return mean


def per_member_sqrt(fn: Hook | None) -> Hook | None:
    """A FilterPy-style ``sqrt(C: (n, n)) -> U`` (rows are offsets) → one for (N, n, n)."""
    if fn is None:
        return None

    def sqrt(C: Array) -> Array:
        return np.stack([np.asarray(fn(c), dtype=np.float64) for c in C])

    return sqrt


def as_tuple(args: Any) -> tuple[Any, ...]:
    """FilterPy's EKF: extra arguments of the hooks, a tuple or a single value."""
    return args if isinstance(args, tuple) else (args,)


def seq(v: Any, n: int) -> list[Any]:
    """A per-step list from None-or-list (FilterPy's ``Fs``, ``Qs``, ... arguments)."""
    if v is None:
        return [None] * n
    out = list(v)
    if len(out) != n:
        raise ValueError(f"expected {n} entries, got {len(out)}")
    return out


# ----------------------------------------------------------------------------- likelihood


class Likelihood:
    """FilterPy's ``log_likelihood``, ``likelihood`` and ``mahalanobis`` of the last update.

    Computed on access from ``y`` and ``S`` (as FilterPy does), with the batched filters'
    Gaussian log-density; before the first update, FilterPy's starting values.
    """

    y: Any
    S: Any
    SI: Any
    _updated: bool

    def _innovation(self) -> tuple[Array, Array, Array]:
        y = np.asarray(self.y, dtype=np.float64).reshape(-1, 1)
        S = np.asarray(self.S, dtype=np.float64)
        S = S.reshape(y.shape[0], y.shape[0], 1)
        SI = np.asarray(self.SI, dtype=np.float64).reshape(S.shape)
        return y, S, SI

    @property
    def log_likelihood(self) -> float:
        """log N(y; 0, S) of the last update."""
        if not self._updated:
            return LOG_MIN
        y, S, SI = self._innovation()
        if not tc.det(S)[0] > 0.0:  # e.g. S = 0 before any update: FilterPy's −inf
            return -math.inf
        return float(loglik(S, tc.quad(y, SI), np.ones(1, dtype=bool))[0])

    @property
    def likelihood(self) -> float:
        """exp(log_likelihood), floored at the smallest positive float (as FilterPy)."""
        if not self._updated:
            return sys.float_info.min
        lk = math.exp(self.log_likelihood)
        return lk if lk > 0.0 else sys.float_info.min

    @property
    def mahalanobis(self) -> float:
        """√(yᵀ S⁻¹ y) of the last update."""
        y, _, SI = self._innovation()
        return float(np.sqrt(tc.quad(y, SI)[0]))


class Owns:
    """Arrays assigned to the names in ``_owned`` are stored as float copies.

    So a filter owns its x, P, Q, R, F, H, ...: ``f.P *= 2`` and ``f.x[0] = 1`` edit the
    filter's arrays, and editing an array after assigning it does not change the filter
    (FilterPy stores the caller's array itself). Scalars and None are stored as given, so
    FilterPy's scalar semantics apply to them.
    """

    _owned: frozenset[str] = frozenset()

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._owned and value is not None and not is_scalar(value):
            value = np.array(value, dtype=np.float64)
        object.__setattr__(self, name, value)
